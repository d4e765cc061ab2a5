"""Test-wide settings.

Hypothesis explores new random examples on every local run; under CI (CI set in the
environment) it is derandomised, so that a run from a clean clone is reproducible and a
new counterexample shows up on a developer's machine rather than as a flaky CI failure.
"""

import os

# One BLAS thread (before numpy is imported; inherited by the daemons the tests start): the models
# are 4x4, and on a loaded 2-core machine a threaded OpenBLAS made each expm take 15-20 ms instead of
# 0.03 ms, enough to turn a paced test's first tick into a cascade of overruns.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from hypothesis import settings  # noqa: E402

settings.register_profile("ci", derandomize=True)
if os.environ.get("CI"):
    settings.load_profile("ci")
