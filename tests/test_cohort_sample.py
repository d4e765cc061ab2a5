"""`claddaemon cohort sample`: virtual populations like a cohort, within the Schnider model's ranges."""

import subprocess
import sys

import numpy as np
import pytest

from claddaemon.cohort import (JAMES_BMI_MAX, SCHNIDER_RANGES, CohortError, load_cohort, sample_cohort,
                               schnider_rates)


@pytest.fixture(scope="module")
def big():
    return sample_cohort(load_cohort(), 20000, seed=7)


def _cols(ps, sex):
    return np.array([[p.age, np.log(p.height), np.log(p.weight)] for p in ps if p.sex == sex])


def test_samples_stay_in_the_schnider_ranges_and_give_valid_models(big):
    for name, attr in (("age_yr", "age"), ("height_cm", "height"), ("weight_kg", "weight")):
        v = np.array([getattr(p, attr) for p in big])
        lo, hi = SCHNIDER_RANGES[name]
        assert v.min() >= lo and v.max() <= hi, name
    for p in big[:500]:
        assert p.weight / (p.height / 100) ** 2 < JAMES_BMI_MAX[p.sex]
        schnider_rates(p)
    assert len({p.id for p in big}) == len(big)


def test_moments_are_close_to_the_source_cohort_per_sex(big):
    src = load_cohort()
    frac = np.mean([p.sex == "M" for p in big])
    assert frac == pytest.approx(np.mean([p.sex == "M" for p in src]), abs=0.015)
    # Truncation to the Schnider ranges moves the sample off the source where the source reaches past
    # them: cohort44's women go down to 151 cm and up to BMI 41 (the box: >= 154.9 cm, BMI < 36), so their
    # sample is narrower (measured: sd ratios 0.78-0.85, weight mean -0.20 sd); the men barely touch it.
    tol = {"M": (0.1, 0.15), "F": (0.25, 0.3)}  # (mean shift in source sd, sd ratio - 1)
    for sex in ("M", "F"):
        a, b = _cols(big, sex), _cols(src, sex)
        m_tol, s_tol = tol[sex]
        assert np.all(np.abs(a.mean(axis=0) - b.mean(axis=0)) < m_tol * b.std(axis=0, ddof=1)), sex
        assert np.all(np.abs(a.std(axis=0) / b.std(axis=0, ddof=1) - 1) < s_tol), sex
        ca, cb = np.corrcoef(a, rowvar=False), np.corrcoef(b, rowvar=False)
        assert np.all(np.abs(ca - cb) < 0.15), sex  # the joint structure (e.g. height-weight) is kept


def test_reproducible_by_seed_and_different_across_seeds():
    src = load_cohort()
    a, b, c = sample_cohort(src, 50, 3), sample_cohort(src, 50, 3), sample_cohort(src, 50, 4)
    assert a == b
    assert [p.age for p in a] != [p.age for p in c] and a[0].id != c[0].id


def test_cli_writes_a_cohort_file_that_loads_and_refuses_bad_input(tmp_path):
    out = tmp_path / "c.csv"
    r = subprocess.run([sys.executable, "-m", "claddaemon.cli", "cohort", "sample", "--n", "30", "--seed", "5",
                        "--out", str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    pats = load_cohort(out)
    assert len(pats) == 30 and pats == sample_cohort(load_cohort(), 30, 5)
    r = subprocess.run([sys.executable, "-m", "claddaemon.cli", "cohort", "sample", "--n", "0"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--n 0: must be at least 1" in r.stderr
    bad = tmp_path / "men.csv"
    bad.write_text("id,age_yr,height_cm,weight_kg,sex\nA,40,170,70,M\nB,41,171,71,M\n")
    r = subprocess.run([sys.executable, "-m", "claddaemon.cli", "cohort", "sample", "--n", "5", "--like", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "at least 4 patients" in r.stderr
    with pytest.raises(CohortError):
        sample_cohort(load_cohort(), -1)
