"""Test-wide settings.

Hypothesis explores new random examples on every local run; under CI (CI set in the
environment) it is derandomised, so that a run from a clean clone is reproducible and a
new counterexample shows up on a developer's machine rather than as a flaky CI failure.
"""

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True)
if os.environ.get("CI"):
    settings.load_profile("ci")
