"""The benchmark metrics (claddaemon.metrics, docs/benchmark.md) on hand-made traces with known answers."""

import math

import numpy as np
import pytest

from claddaemon.metrics import (band_metrics, benchmark_metrics, disturbance_metrics, induction_metrics,
                                settling_time)

T = np.arange(0, 601) / 60.0  # 10 min at 1 s


def _ramp(points):
    """A piecewise-linear BIS trace through (t_min, BIS) points, on T."""
    a = np.array(points, dtype=float)
    return np.interp(T, a[:, 0], a[:, 1])


def test_induction_known_answers():
    # 98 -> 40 in 2 min, back to 50 at 3 min, then flat: crosses 55 at t = 2 * 43/58 min
    y = _ramp([(0, 98), (2, 40), (3, 50), (10, 50)])
    m = induction_metrics(T, y, 50.0)
    tt = T[np.argmax(y < 55)]
    assert m["TT_min"][0] == pytest.approx(tt) and abs(tt - 2 * 43 / 58) < 1 / 60
    assert m["BIS_NADIR"][0] == pytest.approx(40.0)
    assert m["US"][0] == pytest.approx(5.0)
    # strictly inside (45, 55) from the first tick above 45 after the nadir: 45 at t = 2.5 min
    assert m["ST10_min"][0] == pytest.approx(T[np.flatnonzero(y <= 45)[-1] + 1])
    assert 2.5 < m["ST10_min"][0] <= 2.5 + 1 / 60
    # inside (40, 60) from the first tick below 60 (40 at the nadir is on the edge: outside)
    assert m["ST20_min"][0] == pytest.approx(T[np.flatnonzero(T <= 2)[-1] + 1])


def test_induction_never_reaching_and_ending_outside():
    y = np.vstack([np.full(T.size, 80.0), _ramp([(0, 98), (1, 50), (9, 50), (10, 70)])])
    m = induction_metrics(T, y, 50.0)
    assert math.isnan(m["TT_min"][0]) and math.isnan(m["ST10_min"][0]) and math.isnan(m["ST20_min"][0])
    assert m["US"][0] == 0.0 and m["BIS_NADIR"][0] == 80.0
    assert not math.isnan(m["TT_min"][1])
    assert math.isnan(m["ST10_min"][1]) and math.isnan(m["ST20_min"][1])  # last tick at 70: not settled


def test_rising_marker_is_the_mirror_image():
    """The paper's 0-1 marker rises with depth: its metrics mirror a falling marker's."""
    yb = _ramp([(0, 98), (2, 40), (3, 50), (10, 50)])
    yr = 1.0 - yb / 100.0  # set point 0.5, near edge 0.45, far edge 0.55
    mb = induction_metrics(T, yb, 50.0)
    mr = induction_metrics(T, yr, 0.5, falling=False)
    assert mr["TT_min"][0] == pytest.approx(mb["TT_min"][0])
    assert mr["BIS_NADIR"][0] == pytest.approx(0.6)
    assert mr["US"][0] == pytest.approx(0.05)
    assert mr["ST10_min"][0] == pytest.approx(mb["ST10_min"][0])
    assert mr["ST20_min"][0] == pytest.approx(mb["ST20_min"][0])


def test_settling_time_always_inside_is_the_first_tick():
    assert settling_time(T, np.full((1, T.size), 50.0), 45, 55)[0] == 0.0


def test_band_metrics_and_global_score():
    # 50 for 3/4 of the window, 65 for the last 1/4: PE 0 or +30 %
    y = np.full(400, 50.0)
    y[300:] = 65.0
    t = np.arange(400) / 60.0
    m = band_metrics(t, y, 50.0, np.ones(400), np.ones(400, bool))
    assert m["MDPE"][0] == 0.0 and m["MDAPE"][0] == 0.0 and m["wobble"][0] == 0.0
    assert m["time_in_band_pct"][0] == pytest.approx(75.0)
    assert m["GS"][0] == 0.0
    y2 = 50.0 + np.where(np.arange(400) % 2, 4.0, -6.0)  # PE +8 / -12 %, all inside 40-60
    m2 = band_metrics(t, y2, 50.0, np.ones(400), np.ones(400, bool))
    assert m2["MDAPE"][0] == pytest.approx(10.0)  # median of 200 x 8 and 200 x 12
    assert m2["MDPE"][0] == pytest.approx(-2.0)
    assert m2["wobble"][0] == pytest.approx(10.0)  # |PE - MDPE| = 10 everywhere
    assert m2["time_in_band_pct"][0] == 100.0
    assert m2["GS"][0] == pytest.approx(0.2)
    edge = band_metrics(t, np.full(400, 60.0), 50.0, np.ones(400), np.ones(400, bool))
    assert edge["time_in_band_pct"][0] == 100.0  # 40 and 60 are in the band


def test_disturbance_step_response():
    # a +10 step at 10 min ending at 20 min: BIS 60 at onset, back below 55 at 11 min, nadir 47,
    # after the end 40, back above 45 at 21.5 min, then up to 52
    t = np.arange(0, 30 * 60 + 1) / 60.0
    a = np.array([(0, 50), (10, 60), (11, 54.9), (15, 47), (20 - 1e-9, 50), (20, 40), (21.5, 45.1),
                  (25, 52), (30, 50)])
    y = np.interp(t, a[:, 0], a[:, 1])
    m = disturbance_metrics(t, y, 50.0, 10.0, 20.0)
    assert m["TTp_min"][0] == pytest.approx(t[np.flatnonzero((t >= 10) & (y < 55))[0]] - 10)
    assert 0.9 < m["TTp_min"][0] <= 1.0
    assert m["NADIRp"][0] == pytest.approx(47.0)
    assert 1.4 < m["TTn_min"][0] <= 1.5
    assert m["NADIRn"][0] == pytest.approx(52.0)


def test_benchmark_metrics_splits_induction_and_maintenance():
    t = np.arange(0, 20 * 60) / 60.0
    y = np.interp(t, [0, 2, 3, 20], [98, 44, 50, 50])
    m = benchmark_metrics(t, y, 50.0, np.ones_like(t), induction_end_min=10.0, disturbances=((12.0, 15.0),))
    assert m["US"][0] == pytest.approx(1.0)
    assert m["time_in_band_pct"][0] == 100.0  # maintenance only: 10-20 min at 50
    assert m["MDAPE"][0] == 0.0
    assert m["d0_TTp_min"][0] == 0.0 and m["d0_NADIRp"][0] == 50.0


def test_an_induction_only_protocol_has_nan_maintenance_metrics_and_no_numpy_warnings():
    """No tick after the induction window (the TIVA protocol): the induction metrics are numbers, the
    maintenance ones NaN (GS too, not inf), and numpy's empty-slice warnings do not reach the user."""
    import warnings

    t = np.arange(0, 10 * 60) / 60.0
    y = np.interp(t, [0, 2, 3, 10], [98, 44, 50, 50])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        m = benchmark_metrics(t, np.vstack([y, y]), 50.0, np.ones((2, t.size)), induction_end_min=10.0)
    assert m["US"] == pytest.approx([1.0, 1.0]) and np.isfinite(m["TT_min"]).all()
    for k in ("MDPE", "MDAPE", "wobble", "divergence", "GS", "time_in_band_pct"):
        assert np.isnan(m[k]).all(), (k, m[k])
    with warnings.catch_warnings():  # one tick after the window: numbers, and divergence (a slope) NaN
        warnings.simplefilter("error")
        m = benchmark_metrics(t, y, 50.0, np.ones(t.size), induction_end_min=t[-1])
    assert m["MDAPE"][0] == 0.0 and m["time_in_band_pct"][0] == 100.0 and np.isnan(m["divergence"][0])


def test_an_empty_induction_window_gives_nan_induction_metrics_without_warnings():
    """induction_end_min at or before the first tick: TT, the nadir, ST10, ST20 and US are NaN (no ticks to
    measure; the compiled loops give the same, test_kernel_bench), the band metrics numbers."""
    import warnings

    t = np.arange(0, 20 * 60) / 60.0
    y = np.interp(t, [0, 2, 3, 20], [98, 44, 50, 50])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for falling in (True, False):
            m = benchmark_metrics(t, np.vstack([y, y]), 50.0, np.ones((2, t.size)), induction_end_min=0.0,
                                  falling=falling)
            for k in ("TT_min", "BIS_NADIR", "ST10_min", "ST20_min", "US"):
                assert m[k].shape == (2,) and np.isnan(m[k]).all(), (k, m[k])
            assert np.isfinite(m["MDAPE"]).all()
        m = induction_metrics(t[:0], y[:0], 50.0)
    assert all(v.shape == (1,) and np.isnan(v).all() for v in m.values())


def test_daemon_summary_benchmark_equals_the_metrics_of_the_study_traces():
    """The daemon's summary['benchmark'] is the metric set of the session's trace: a lock-step
    session equals a study lane (test_daemon), so its benchmark block equals benchmark_metrics on
    the study's trace of that lane, recomputed here directly."""
    import asyncio

    from claddaemon.app import run_session
    from claddaemon.cohort import find_patient, load_cohort
    from claddaemon.config import Config
    from claddaemon.control.design import DEFAULT_DESIGNS
    from claddaemon.metrics import BENCH_METRICS
    from claddaemon.scenario import PAPER
    from claddaemon.session import Timing
    from claddaemon.study.engine import Lane, run_lanes

    cfg = Config()
    for k, v in (("controller", "pid"), ("patient", "7"), ("seed", 3), ("speed", "max"), ("duration_min", 60.0)):
        cfg.set("session", k, v)
    code, summary = asyncio.run(run_session(cfg, sim=True, quiet=True))
    assert code == 0
    sc = PAPER.replace(duration_min=60.0)
    ref = run_lanes([Lane(find_patient("7", load_cohort()), DEFAULT_DESIGNS["pid"], 1e-6)], sc,
                    Timing(5.0, None, 1e-6), seed=3, engine="numpy")
    t, y, u = ref.plan.t, ref.y[:, 0], ref.u[:, 0]
    m = benchmark_metrics(t, y, ref.plan.y_sp, u, 10.0, falling=False)  # the paper's marker rises
    b = summary["benchmark"]
    assert set(b) == set(BENCH_METRICS)
    for k in BENCH_METRICS:
        v = float(m[k][0])
        if math.isnan(v):
            assert b[k] is None, k
        else:
            assert b[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
    assert b["TT_min"] is not None and b["time_in_band_pct"] > 0
