"""The benchmark metrics fused into the compiled loops (study/kernel_bench.py) equal metrics.benchmark_metrics (the
reference): bitwise, except the two sums taken in another order (divergence: tick order against numpy's einsum and
pairwise mean; dose_over_band_mg: tick order against pairwise), within 1e-12 relative.  On synthetic traces with NaN,
constant and all-NaN lanes, on the paper model's kernels and on a BIS setup's surface loops with stimulus windows,
with and without the loops' own session metrics, and on the TIVA induction-only protocol (no band window: NaN)."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from claddaemon.control.design import DEFAULT_DESIGNS
from claddaemon import metrics
from claddaemon.metrics import benchmark_metrics
from claddaemon.study import kernel, kernel_bench, kernel_check
from claddaemon.study.benchmark import run_benchmark

pytestmark = pytest.mark.skipif(not kernel.AVAILABLE, reason="numba is not installed (a core dependency; the fused "
                                                            "benchmark metrics exist only in its compiled loops)")

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_benchmark import setup  # noqa: E402

SUMS = ("divergence", "dose_over_band_mg")  # sums in tick order in the kernels


def assert_same(got: dict, want: dict, where: str = "") -> None:
    assert set(got) == set(want), set(got) ^ set(want)
    for k, w in want.items():
        g = np.asarray(got[k])
        w = np.asarray(w)
        assert np.array_equal(np.isnan(g), np.isnan(w)), (where, k)
        if k in SUMS:
            np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12, err_msg=f"{where} {k}")
        else:
            assert np.array_equal(g, w, equal_nan=True), (where, k, np.flatnonzero(g != w)[:5])


def _fused(t, y, y_sp, u, *spec):
    plan = kernel_bench.bench_plan(t, y_sp, *spec)
    BM = kernel_check.bench_metrics(np.ascontiguousarray(y.T), np.ascontiguousarray(u.T), plan)
    return {k: BM[:, i] for i, k in enumerate(kernel_bench.bench_names(len(spec[2])))}


@pytest.mark.parametrize("falling", [True, False])
def test_fused_equals_benchmark_metrics_on_traces_with_nan_constant_and_empty_windows(falling):
    rng = np.random.default_rng(7)
    T, n = 720, 37  # 5-s ticks over 60 min; 37 lanes: two full blocks and a part
    t = np.arange(T) * 5.0 / 60.0
    sp0 = 50.0 if falling else 0.8
    sp = np.full(T, sp0)
    sp[400:] = 1.1 * sp0  # a set-point step in the band window
    if falling:
        y = 97.0 - 50.0 * (1.0 - np.exp(-t / 2.0)) + 3.0 * rng.standard_normal((n, T))
    else:
        y = 0.8 * (1.0 - np.exp(-t / 2.0)) + 0.05 * rng.standard_normal((n, T))
    y[3, 200] = np.nan  # a NaN in the band window: NaN medians
    y[4, 5] = np.nan  # in the induction window: skipped by the nadir, outside the band for ST
    y[5] = np.nan  # all NaN
    y[6, 300:] = sp0  # constant in the band
    y[7] = sp0  # constant everywhere: TT at 0, ST at 0
    y[8] = sp + 0.1 * sp  # on the +10 % edge (strict tests: outside)
    y[9, 150:] = (sp * 0.8)[150:]  # on the overdose's edge, 0.2 y_sp off the set point (in band)
    y[10, :300] = (sp * 1.1)[:300]  # the stimulus windows' thresholds
    bw = 0.2 * sp + 1e-12 * np.abs(sp)
    y[11] = sp + 0.2 * sp * (1.0 + 1e-13)  # in the band by its 1e-12 |y_sp| only
    assert ((np.abs(y[11] - sp) > 0.2 * sp) & (np.abs(y[11] - sp) <= bw)).all()
    y[12, :6] = np.inf  # the whole of the 0.5-min induction window below: no finite value, a NaN nadir
    u = rng.uniform(0.0, 10.0, (n, T))
    stimuli = ((12.0, 18.0), (30.0, 35.0), (59.0, 70.0), (80.0, 90.0))  # the last two: past the end
    for spec in ((10.0, falling, stimuli, 3.0), (10.0, falling, (), 0.0), (0.5, falling, stimuli[:1], 59.99),
                 (0.0, falling, stimuli[:1], 0.0)):  # the last: no induction window, NaN on both paths
        assert_same(_fused(t, y, sp, u, *spec), benchmark_metrics(t, y, sp, u, *spec), str(spec))
    with warnings.catch_warnings():  # the band window empty (TIVA's 10-min induction): NaN, no numpy warnings
        warnings.simplefilter("error")
        spec = (100.0, falling, stimuli[:1], 0.0)
        got = _fused(t, y, sp, u, *spec)
        assert_same(got, benchmark_metrics(t, y, sp, u, *spec), "no band window")
    for k in ("MDPE", "MDAPE", "wobble", "divergence", "GS", "time_in_band_pct"):
        assert np.isnan(got[k]).all(), k


def _both(model, n, sc=None, **kw):
    pats, sc0, tm, basis = setup(model, n)
    designs = [DEFAULT_DESIGNS[k] for k in ("pid", "lqg", "ilqg")]
    sc = sc or sc0
    ref = run_benchmark(pats, designs, sc, tm, basis=basis, keep=2, engine="numba", bench_metrics="numpy", **kw)
    got = run_benchmark(pats, designs, sc, tm, basis=basis, keep=2, engine="numba", **kw)
    assert got.engine == ref.engine == "numba"
    # fused, only the kept patients' traces leave the loops: the same traces
    assert np.array_equal(got.Y, ref.Y) and np.array_equal(got.U, ref.U) and got.Y.shape[1] == min(n, 2)
    return got, ref, sc


def test_the_thresholds_are_stated_once_a_changed_band_reaches_both_paths(monkeypatch):
    """metrics.band_edges is the one statement of the thresholds: with every band widened by half (and the 1e-12 of
    time in band made 1e-3), the fused metrics still equal the numpy ones, and both have moved."""
    rng = np.random.default_rng(3)
    T, n = 360, 20
    t = np.arange(T) * 5.0 / 60.0
    sp = np.full(T, 50.0)
    y = 97.0 - 50.0 * (1.0 - np.exp(-t / 2.0)) + 4.0 * rng.standard_normal((n, T))
    u = rng.uniform(0.0, 10.0, (n, T))
    spec = (10.0, True, ((12.0, 18.0),), 2.0)
    before = benchmark_metrics(t, y, sp, u, *spec)
    band_edges = metrics.band_edges

    def wider(y_sp, falling=True):
        e, s = band_edges(y_sp, falling), np.asarray(y_sp, dtype=float)
        return {k: s + 1.5 * (v - s) if k != "band20" else 1.5 * v + 1e-3 * np.abs(s) for k, v in e.items()}

    monkeypatch.setattr(metrics, "band_edges", wider)
    want = benchmark_metrics(t, y, sp, u, *spec)
    assert_same(_fused(t, y, sp, u, *spec), want, "wider bands")
    for k in ("TT_min", "ST10_min", "time_in_band_pct", "time_over_band_pct", "d0_TTp_min"):
        assert not np.array_equal(want[k], before[k], equal_nan=True), k


@pytest.mark.parametrize("study_metrics, signal", [(False, "measured"), (True, "measured"), (False, "true")])
def test_the_paper_kernels_fused_benchmark_metrics_equal_the_numpy_path(study_metrics, signal):
    """Paper model (pid_kernel, lqg_kernel), an open-loop induction of 2 min (overdose window from 2 min), in chunks
    of 3 patients (the later ones keep no trace); with the loops' own session metrics too (their buffers copied
    before the band medians overwrite them); and on the true marker (Scenario.metric_signal "true")."""
    pats, sc, tm, basis = setup("paper", 1)
    sc = sc.replace(induction_min=2.0, metric_signal=signal)
    got, ref, _ = _both("paper", 20, sc, study_metrics=study_metrics, chunk_lanes=9)
    assert_same(got.metrics, ref.metrics, "paper")
    assert np.isfinite(got.metrics["MDAPE"]).all() and np.isfinite(got.metrics["TT_min"]).any()
    if study_metrics:
        for k, v in ref.study_metrics.items():
            assert np.array_equal(got.study_metrics[k], v), k


def test_the_surface_loops_fused_benchmark_metrics_equal_the_numpy_path_under_struys2004():
    """BIS setup (eleveld + minto + bis-bouillon, struys2004: stimulus windows) on the surface loops; 45 lanes: blocks
    of 16 and a part."""
    got, ref, sc = _both("bis", 15)
    assert len(sc.stimulus_windows()) >= 2 and "d1_NADIRn" in got.metrics
    assert_same(got.metrics, ref.metrics, "bis")


def test_tiva_induction_only_protocol_gives_nan_band_metrics_without_warnings():
    """10 min from t = 0, no stimulus: the band window (t >= 10 min) is empty."""
    pats, sc, tm, basis = setup("bis", 1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got, ref, _ = _both("bis", 5, sc.replace(duration_min=10.0, disturbance_profile=""))
    assert_same(got.metrics, ref.metrics, "tiva")
    assert np.isnan(got.metrics["MDAPE"]).all() and np.isnan(got.metrics["GS"]).all()
    assert np.isfinite(got.metrics["TT_min"]).all()
