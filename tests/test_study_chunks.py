"""Flat-memory studies: chunks give the same numbers as one piece, memory does not grow with the cohort."""

import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

from claddaemon.cohort import load_cohort
from claddaemon.control.design import PAPER_DESIGNS
from claddaemon.model import NOMINAL
from claddaemon.scenario import PAPER
from claddaemon.study.chunks import LaneGrid, keep_patients
from claddaemon.study.runner import run_study

SC = PAPER.replace(duration_min=30.0)
PATS = [NOMINAL] + load_cohort()[:9]


def test_chunked_study_equals_the_one_piece_study_bit_for_bit():
    one = run_study(PATS, list(PAPER_DESIGNS), [5.0, 10.0], [1e-6, 1e-4], SC, seed=2, traces=True)
    for chunk in (10, 37, 1000):  # 1 patient, 3 patients (uneven last chunk), all patients per chunk
        ch = run_study(PATS, list(PAPER_DESIGNS), [5.0, 10.0], [1e-6, 1e-4], SC, seed=2, chunk_lanes=chunk)
        for g1, g2 in zip(one.groups, ch.groups):
            assert [(ln.patient.id, ln.design, ln.V) for ln in g1.lanes] == [(ln.patient.id, ln.design, ln.V) for ln in g2.lanes]
            for m in g1.metrics:
                assert np.array_equal(g1.metrics[m], g2.metrics[m]), (chunk, m)
        assert ch.table_rows() == one.table_rows()
        assert list(ch.session_rows()) == list(one.session_rows())
    # the figures' summaries: the same bands from kept (averaged) traces as from full traces
    from claddaemon.study.plots import cell_summaries

    full, kept = cell_summaries(one), cell_summaries(ch)
    assert full.keys() == kept.keys()
    for key in full:
        a, b = full[key], kept[key]
        assert a.step == b.step and np.array_equal(a.t, b.t)
        for p in a.y_pct:
            np.testing.assert_allclose(a.y_pct[p], b.y_pct[p], atol=1e-6)  # float32 storage of the kept traces
            np.testing.assert_allclose(a.u_pct[p], b.u_pct[p], rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(a.y_nom, b.y_nom, atol=1e-6)


def test_kept_patients_are_bounded_spread_and_include_the_nominal():
    pats = [NOMINAL] + load_cohort() * 1  # 45
    k = keep_patients(pats, 10)
    assert k[0] == 0 and len(k) == 11 and k[-1] == 44 and np.all(np.diff(k) > 0)
    assert len(keep_patients(pats, 1000)) == 45
    grid = LaneGrid(list(PAPER_DESIGNS[:2]), [1e-6, 1e-4], pats)
    assert len(grid) == 180 and grid[46].patient.id == pats[1].id and grid[46].V == 1e-4
    assert [ln.patient.id for ln in grid][:3] == [p.id for p in pats[:3]] and grid[-1].design == PAPER_DESIGNS[1]


def _peak(n_patients: int) -> int:
    from claddaemon.model import Patient

    base = load_cohort()
    pats = [Patient(f"p{i}", base[i % 44].age, base[i % 44].height, base[i % 44].weight, base[i % 44].sex)
            for i in range(n_patients)]
    tracemalloc.start()
    run_study(pats, list(PAPER_DESIGNS), [5.0], [1e-4], SC, chunk_lanes=40, keep=4)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak


def test_peak_memory_does_not_grow_with_the_cohort():
    _peak(4)  # warm-up: kernel compilation/cache load and first-use allocations are not the study's
    small, big = _peak(16), _peak(160)  # 10x the lanes
    extra_lanes = 5 * (160 - 16)
    # what grows is the per-lane results only (8 metrics, a few copies while assembling): < 320 B a lane,
    # against 360 ticks x 8 B x 2 traces = 5.8 kB a lane if traces were kept (measured: 111 B a lane, 16 -> 160)
    assert big - small < 320 * extra_lanes, ("the peak grows with the cohort", small, big)
    # the fixed part (the kernels' scratch, the plans, one chunk): 370 kB measured at 16 patients (09ec32d); the cap
    # catches a new buffer per kernel call such as 13b04ba's unasked benchmark scratch (+234 kB), not a few kB
    assert small < 512_000, ("the fixed working set grew", small)


def test_a_study_that_would_not_fit_is_refused_up_front_with_the_estimate(tmp_path):
    with pytest.raises(ValueError, match=r"needs about \d+\.\d GiB of memory .* 0\.0 GiB may be used"):
        run_study(PATS, list(PAPER_DESIGNS), [5.0], [1e-4], SC, memory_limit=1000)
    r = subprocess.run([sys.executable, "-m", "claddaemon.cli", "study", "run", "--out", str(tmp_path / "o"),
                        "--max-memory", "0.01", "--no-figures"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "needs about" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "o" / "table1.csv").exists()


@pytest.mark.parametrize("m", [1, 2, 7, 10, 7140])
def test_row_medians_equal_numpys(m):
    from claddaemon.metrics import _median_rows

    rng = np.random.default_rng(m)
    a = rng.standard_normal((6, m)).round(1)  # ties included
    a[3, m // 2] = np.nan
    ref = np.median(a, axis=1)
    got = _median_rows(a.copy())
    assert np.array_equal(np.isnan(ref), np.isnan(got)) and np.array_equal(ref[~np.isnan(ref)], got[~np.isnan(got)])


@pytest.mark.parametrize("m", [1, 2, 7, 10, 7140])
def test_kernel_median_equals_numpys(m):
    from claddaemon.study import kernel, kernel_check, kernel_metrics

    if not kernel.AVAILABLE:
        pytest.skip("numba is not installed")
    rng = np.random.default_rng(m)
    a = rng.standard_normal(m).round(1)
    rs, hist = np.empty((2, m), np.uint64), np.empty(kernel_metrics._RADIX, np.int64)
    assert kernel_check.median(a, rs, hist) == np.median(a)
    a[m // 2] = np.nan
    assert np.isnan(kernel_check.median(a, rs, hist))


def test_the_chunks_of_a_T_u_group_share_one_plan_and_its_output_factors():
    """engine.plan_parts: made once per (scenario, timing) in a process, not once per chunk (about 10 ms a
    chunk at T_u 5 s); the factors are the plan's own, with an output disturbance too."""
    from claddaemon.session import SessionPlan, Timing
    from claddaemon.study.engine import Lane, plan_parts, run_lanes

    sc = PAPER.replace(disturbance_mode="output")  # (600 min: the paper's disturbances)
    t = Timing(5.0, None, 1e-6)
    a = run_lanes([Lane(PATS[1], PAPER_DESIGNS[0], 1e-4)], sc, t, traces=False, engine="numba")
    b = run_lanes([Lane(PATS[2], PAPER_DESIGNS[0], 1e-4)], sc, t, traces=False, engine="numba")
    assert a.plan is b.plan
    fresh = SessionPlan(sc, t)
    plan, dfac = plan_parts(sc, t)
    assert plan is a.plan and np.array_equal(plan.y_sp, fresh.y_sp) and plan.n_samples == fresh.n_samples
    want = [fresh.output_factor(fresh.step_time(j * fresh.steps_per_sample)) for j in range(fresh.n_samples)]
    assert dfac.tolist() == want and any(w != 1.0 for w in want)  # the output disturbance is in the factors
