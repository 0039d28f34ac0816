# `make demo` and `make test` set everything up on a fresh machine (virtual environment, installs) and run.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
# torch first, pinned: pip then takes the CPU build; a looser requirement can pull a multi-GB CUDA build.
TORCH  := torch==2.13.0
EXTRAS := train,ray,dev
PYTEST_WORKERS ?= 2

.PHONY: demo test proofs mutation mutation-sample plants lint install clean

install: $(STAMP)

$(STAMP): pyproject.toml setup.py shieldpis/models/_kernel.c
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet $(TORCH)
	$(BIN)/python -m pip install --quiet -e ".[$(EXTRAS)]"
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/shieldpis demo

test: $(STAMP)
	$(BIN)/python -m pytest -n $(PYTEST_WORKERS) proofs_tests

# the property tests with 10,000 examples each
proofs: $(STAMP)
	HYPOTHESIS_PROFILE=thorough $(BIN)/python -m pytest -n $(PYTEST_WORKERS) proofs_tests

# mutation testing of shields/, geometry/ and intent.py (config in setup.cfg). It resumes where it stopped
# only while the sources are those mutants/ was made from (their hash in .mutation-tree); otherwise afresh,
# since mutmut does not refresh the unmutated copies (models, tests) in mutants/
TREE_HASH = find shieldpis proofs_tests -type f \( -name '*.py' -o -name '*.c' \) | LC_ALL=C sort \
	| xargs cat setup.cfg | sha1sum | cut -d' ' -f1
mutation: $(STAMP)
	@h=$$($(TREE_HASH)); if [ -d mutants ] && [ "$$(cat .mutation-tree 2>/dev/null)" != "$$h" ]; then \
		echo "make mutation: the sources changed since mutants/ was made; starting afresh"; rm -rf mutants; fi; \
		echo $$h > .mutation-tree
	HYPOTHESIS_PROFILE=mutation $(BIN)/mutmut run --max-children $(PYTEST_WORKERS)
	$(BIN)/python scripts/mutation_report.py

# the same on a seeded random sample of mutants (about 9 minutes for 400): a score with its 95% band;
# pick a new SEED for a fresh estimate after tests were written against a sample's survivors
MUTANTS ?= 400
SEED    ?= 5
mutation-sample: $(STAMP)
	rm -rf mutants
	$(TREE_HASH) > .mutation-tree
	$(BIN)/python scripts/mutation_sample.py --n $(MUTANTS) --seed $(SEED) \
		--max-children $(PYTEST_WORKERS)

# plant known bugs in the shields one at a time (in a temporary copy) and show the suite catches each
plants: $(STAMP)
	$(BIN)/python scripts/planted_bugs.py --workers $(PYTEST_WORKERS)

lint: $(STAMP)
	$(BIN)/ruff check shieldpis trainers proofs_tests examples scripts

clean:
	rm -rf $(VENV) .pytest_cache .hypothesis .ruff_cache *.egg-info mutants .mutation-tree build shieldpis/models/_kernel*.so
