"""Hypothesis profiles: ``ci`` (fast, derandomized, the default, used by ``make test``) and ``thorough``
(``make proofs``: 10,000 random examples per property).

Select with ``HYPOTHESIS_PROFILE=thorough``. On failure Hypothesis prints the falsifying example and a
``@reproduce_failure`` blob; the example database lives in ``.hypothesis/`` so a rerun replays it first.
"""

import os

from hypothesis import HealthCheck, Verbosity, settings

# ci: the same examples on every run (derived from each test's source), so that `make test` on a clean clone
# gives what it gave here; new examples are `thorough`'s job
settings.register_profile(
    "ci", max_examples=60, deadline=None, print_blob=True, derandomize=True,
    suppress_health_check=[HealthCheck.too_slow]
)
settings.register_profile(
    "thorough", max_examples=10_000, deadline=None, print_blob=True, verbosity=Verbosity.normal,
    suppress_health_check=[HealthCheck.too_slow],
)
# mutation testing (`make mutation`): few examples, the same ones every run, so that a mutant's verdict is
# reproducible and thousands of mutants can be run
settings.register_profile(
    "mutation", max_examples=6, deadline=None, derandomize=True, database=None,
    suppress_health_check=list(HealthCheck),
)
PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")
settings.load_profile(PROFILE)


def at_least(n: int) -> int:
    """Examples for a property: ``n`` under the ``ci`` profile, the profile's count when that is larger
    (``thorough``: 10,000); the ``mutation`` profile's own small count."""
    if PROFILE == "mutation":
        return settings().max_examples
    return max(n, settings().max_examples)


def scale(ci: int, thorough: int, mutation: int) -> int:
    """A size (episodes, steps) for the running profile."""
    return {"thorough": thorough, "mutation": mutation}.get(PROFILE, ci)
