# `make demo` and `make test` set everything up on a fresh machine (virtual environment, installs) and run.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
# torch first, pinned: pip then takes the CPU build; a looser requirement can pull a multi-GB CUDA build.
TORCH  := torch==2.13.0
EXTRAS := train,ray,dev,sb3
PYTEST_WORKERS ?= 2

.PHONY: demo test test-latest lock reproduce proofs mutation mutation-sample plants fuzz lint install clean

install: $(STAMP)

# every package from the lock (exact versions, what the suite was run against), then the project itself
$(STAMP): requirements.lock pyproject.toml setup.py shieldpis/models/_kernel.c
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet $(TORCH)
	$(BIN)/python -m pip install --quiet -r requirements.lock
	$(BIN)/python -m pip install --quiet --no-deps -e .
	touch $(STAMP)

# regenerate the lock: a fresh environment with the newest versions the package metadata allows
LOCK_VENV := .venv-lock
lock:
	rm -rf $(LOCK_VENV)
	$(PYTHON) -m venv $(LOCK_VENV)
	$(LOCK_VENV)/bin/python -m pip install --quiet $(TORCH)
	$(LOCK_VENV)/bin/python -m pip install --quiet -e ".[$(EXTRAS)]"
	$(LOCK_VENV)/bin/python scripts/write_lock.py $(LOCK_VENV)/bin/python requirements.lock $(EXTRAS)
	rm -rf $(LOCK_VENV)

# the suite against the newest versions the metadata allows (the lock ignored), in its own environment, so
# that a new release of a dependency shows up as a named failure here
LATEST_VENV := .venv-latest
test-latest:
	rm -rf $(LATEST_VENV)
	$(PYTHON) -m venv $(LATEST_VENV)
	$(LATEST_VENV)/bin/python -m pip install --quiet $(TORCH)
	$(LATEST_VENV)/bin/python -m pip install --quiet --upgrade -e ".[$(EXTRAS)]"
	$(LATEST_VENV)/bin/python -m pip freeze --exclude-editable | grep -iE '^(numpy|hypothesis|highway|gymnasium|cvxpy|osqp|python-fcl|scipy)=' || true
	$(LATEST_VENV)/bin/shieldpis doctor || true
	$(LATEST_VENV)/bin/python -m pytest -n $(PYTEST_WORKERS) proofs_tests

demo: $(STAMP)
	$(BIN)/shieldpis demo --out demo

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

# hostile input against the CLI and the API for FUZZ_SECONDS (counts of inputs and outcomes: docs/guarantees.md)
FUZZ_SECONDS ?= 600
fuzz: $(STAMP)
	$(BIN)/python scripts/fuzz.py --seconds $(FUZZ_SECONDS)

# the paper's experiment grid, resumable, each finished run committed (hours; see docs/reproduction.md)
reproduce: $(STAMP)
	nice $(BIN)/python -m trainers.reproduce --commit
	$(BIN)/python -m trainers.report

lint: $(STAMP)
	$(BIN)/ruff check shieldpis trainers proofs_tests examples scripts

clean:
	rm -rf $(VENV) $(LATEST_VENV) $(LOCK_VENV) .pytest_cache .hypothesis .ruff_cache *.egg-info mutants .mutation-tree build shieldpis/models/_kernel*.so
