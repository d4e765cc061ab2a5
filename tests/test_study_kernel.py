"""The compiled study kernel (engine "numba") against the numpy reference engine.

Both engines run the paper's full grid once per session (module fixtures; the kernel's
compilation is cached on disk by numba, so only a fresh checkout pays ~2 s for it).
"""

import numpy as np
import pytest

from claddaemon.cohort import load_cohort
from claddaemon.control.design import PAPER_DESIGNS, ControllerDesign, DesignBasis
from claddaemon.model import NOMINAL
from claddaemon.scenario import PAPER, Disturbance
from claddaemon.session import Timing
from claddaemon.study import kernel, kernel_check, kernel_metrics
from claddaemon.study.engine import Lane, run_lanes

pytestmark = pytest.mark.skipif(not kernel.AVAILABLE, reason="numba is not installed (it is a dependency: "
                                "this only happens in a hand-made environment)")
PATS = [NOMINAL] + load_cohort()
VS = (1e-6, 1e-4)
CHAOTIC = {d for d in PAPER_DESIGNS if d.rho == 1e13}


def _both(lanes, scenario=PAPER, timing=Timing(5.0, None, 1e-6), basis=None, traces=True):
    return (run_lanes(lanes, scenario, timing, 0, basis, traces=traces, engine="numba"),
            run_lanes(lanes, scenario, timing, 0, basis, traces=traces, engine="numpy"))


@pytest.fixture(scope="module", params=[5.0, 10.0], ids=["Tu5", "Tu10"])
def paper_group(request):
    lanes = [Lane(p, d, V) for d in PAPER_DESIGNS for V in VS for p in PATS]
    return lanes, _both(lanes, timing=Timing(request.param, None, 1e-6))


def _cells(lanes):
    cells: dict = {}
    for i, ln in enumerate(lanes):
        cells.setdefault((ln.design, ln.V), []).append(i)
    return cells


def test_kernel_equals_numpy_engine_on_every_regular_paper_configuration(paper_group):
    lanes, (k, r) = paper_group
    checked = 0
    for (d, V), idx in _cells(lanes).items():
        if d in CHAOTIC:
            continue
        np.testing.assert_allclose(k.y[:, idx], r.y[:, idx], rtol=1e-12, atol=1e-12, err_msg=f"y {d.label} V={V}")
        np.testing.assert_allclose(k.u[:, idx], r.u[:, idx], rtol=1e-12, atol=1e-12, err_msg=f"u {d.label} V={V}")
        for m in k.metrics:
            np.testing.assert_allclose(k.metrics[m][idx], r.metrics[m][idx], rtol=1e-10, atol=1e-10,
                                       err_msg=f"{m} {d.label} V={V}")
        checked += 1
    assert checked == 6


def _ulp_references(lanes, Tu, n=3):
    """The numpy engine against ITSELF: the chaotic lanes with V moved by j ulp (j = 1..n)."""
    return [run_lanes([Lane(ln.patient, ln.design, ln.V * (1 + j * 2.0**-52)) for ln in lanes], PAPER,
                      Timing(Tu, None, 1e-6), 0, traces=False, engine="numpy").metrics for j in range(1, n + 1)]


def chaotic_rows_disagree(k, r, refs, cells, alpha=1e-3):
    """The (cell, metric, test, p) whose per-patient differences kernel - reference are not like the
    reference's own differences under a 1-ulp change of V; [] when they all are.

    Per cell (design, V) and metric over the cohort (nominal excluded): d = k - r per patient,
    e = r_j - r pooled over the ulp references (|d|, |e| < 1e-9 count as 0: no divergence).
    Scale: Mann-Whitney U, one-sided, |d| stochastically larger than |e|.  Bias: Wilcoxon signed-rank
    on d (centre 0).  Bonferroni over all tests (family alpha).
    """
    from scipy import stats

    def z(x):
        return np.where(np.abs(x) < 1e-9, 0.0, x)

    tests = []
    for cell, idx in cells.items():
        for m in ("inacc", "bias", "uavg"):
            d = z(k[m][idx] - r[m][idx])
            e = np.concatenate([z(ref[m][idx] - r[m][idx]) for ref in refs])
            if not d.any():
                tests += [(cell, m, "scale", 1.0), (cell, m, "bias", 1.0)]
                continue
            tests.append((cell, m, "scale", stats.mannwhitneyu(np.abs(d), np.abs(e), alternative="greater").pvalue))
            tests.append((cell, m, "bias", stats.wilcoxon(d).pvalue if np.count_nonzero(d) >= 10 else 1.0))
    return [t for t in tests if t[3] < alpha / len(tests)]


def _chaotic_cells(lanes):
    return {c: [i for i in idx if lanes[i].patient.id != NOMINAL.id]
            for c, idx in _cells(lanes).items() if c[0] in CHAOTIC}


def test_kernel_matches_numpy_engine_on_the_chaotic_rho_1e13_rows(paper_group):
    # Why not 1e-12 here: the rho = 1e13 loops (LQG, ILQG) saturate bang-bang under noise, and a
    # difference in the last bit grows into a different trace within hours of session time.  The two
    # engines differ in the last bit by construction (np.power is numpy's own SIMD routine, the kernel
    # calls libm's pow; the reference's Kalman predict is a BLAS matmul whose FMA use depends on the
    # CPU), so how far a chaotic session ends up depends on the host: a fixed bound on the cohort
    # median (0.05 points) held on an AVX-512 host and failed on an AVX2 one (0.0526, issue 26).
    # What is host-independent: the kernel's sessions are as far from the reference as the
    # reference is from itself when V moves by one ulp, and not shifted to one side; tested per cell
    # and metric on the cohort's per-patient differences (chaotic_rows_disagree), at family alpha 1e-3.
    # Measured (issue 26 note): smallest Bonferroni-uncorrected p 0.009 over seeds 0-9, on numpy's
    # AVX2 and baseline SSE paths and numba with and without FMA; a 1 % change in the noise amplitude
    # or rho x 1.2 in place of the kernel is rejected (p < 1e-7).
    lanes, (k, r) = paper_group
    cells = _chaotic_cells(lanes)
    sub = sorted(i for idx in cells.values() for i in idx)
    pos = {i: j for j, i in enumerate(sub)}
    refs = _ulp_references([lanes[i] for i in sub], k.timing.Tu_s)
    local = {c: [pos[i] for i in idx] for c, idx in cells.items()}
    km = {m: k.metrics[m][sub] for m in k.metrics}
    rm = {m: r.metrics[m][sub] for m in r.metrics}
    assert chaotic_rows_disagree(km, rm, refs, local) == []
    # the comparison can fail: a reference with the noise amplitude 1 % larger is not the kernel
    louder = run_lanes([Lane(lanes[i].patient, lanes[i].design, lanes[i].V * 1.02) for i in sub], PAPER,
                       k.timing, 0, traces=False, engine="numba").metrics
    assert chaotic_rows_disagree(louder, rm, refs, local) != []
    # the traces do start equal: the first hour (before the divergence) agrees to 1e-9
    for (d, V), idx in _cells(lanes).items():
        if d in CHAOTIC:
            np.testing.assert_allclose(k.y[:100, idx], r.y[:100, idx], rtol=0, atol=1e-9)


@pytest.mark.parametrize("aw", ["clamp", "none", "conditional"])
@pytest.mark.parametrize("kf_input", ["applied", "applied-integral", "lqg"])
def test_kernel_equals_numpy_for_every_anti_windup_and_estimator_input(aw, kf_input):
    sc = PAPER.replace(duration_min=120.0, setpoints=((0.0, 0.8), (60.0, 0.6)),
                       disturbances=(Disturbance(30.0, 2.0), Disturbance(80.0, 0.5)))
    designs = [PAPER_DESIGNS[0], PAPER_DESIGNS[2], PAPER_DESIGNS[4], ControllerDesign("ilqg", 1e6, 5.0)]
    lanes = [Lane(p, d, 1e-4) for d in designs for p in PATS[:6]]
    k, r = _both(lanes, sc, Timing(5.0, None, 1e-4), DesignBasis(anti_windup=aw, kf_input=kf_input))
    np.testing.assert_allclose(k.y, r.y, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(k.u, r.u, rtol=1e-12, atol=1e-12)
    assert np.any(k.u == 0.0)  # saturation (and so the anti-windup) is exercised


def test_kernel_equals_numpy_with_state_disturbance_slow_monitor_feedthrough_and_true_metric():
    sc = PAPER.replace(duration_min=90.0, disturbance_mode="state", metric_signal="true",
                       disturbances=(Disturbance(20.0, 2.0), Disturbance(50.0, 0.5, duration_min=3.0)))
    lanes = [Lane(p, d, 1e-4) for d in (PAPER_DESIGNS[0], PAPER_DESIGNS[4]) for p in PATS[:4]]
    basis = DesignBasis(feedthrough=True)
    k, r = _both(lanes, sc, Timing(5.0, 10.0, 1e-4), basis)  # T_y = 2 T_u: held samples, fresh every other tick
    np.testing.assert_allclose(k.y, r.y, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(k.y_true, r.y_true, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(k.u, r.u, rtol=1e-12, atol=1e-12)
    for m in k.metrics:
        np.testing.assert_allclose(k.metrics[m], r.metrics[m], rtol=1e-10, atol=1e-10)


def test_a_lane_gives_the_same_bits_alone_or_in_any_batch():
    lanes = [Lane(p, d, 1e-4) for d in PAPER_DESIGNS for p in PATS[:5]]
    sc = PAPER.replace(duration_min=60.0)
    batch = run_lanes(lanes, sc, Timing(5.0, None, 1e-4), 3, engine="numba")
    for i in (0, 7, 13, 24):
        alone = run_lanes([lanes[i]], sc, Timing(5.0, None, 1e-4), 3, engine="numba")
        assert np.array_equal(alone.y[:, 0], batch.y[:, i]) and np.array_equal(alone.u[:, 0], batch.u[:, i])


def test_engine_choice_is_checked():
    with pytest.raises(ValueError, match="engine must be one of"):
        run_lanes([Lane(NOMINAL, PAPER_DESIGNS[0], 1e-6)], PAPER, Timing(), engine="fortran")
    with pytest.raises(ValueError, match="steady-state estimator"):
        run_lanes([Lane(NOMINAL, PAPER_DESIGNS[1], 1e-6)], PAPER, Timing(), engine="numba", estimator="filterpy")


def test_compile_report_says_how_the_kernels_were_loaded():
    run_lanes([Lane(NOMINAL, d, 1e-6) for d in PAPER_DESIGNS[:2]], PAPER.replace(duration_min=10.0), Timing(),
              engine="numba")
    rep = kernel.compile_report()
    assert "pid_kernel" in rep and "lqg_kernel" in rep and ("cache" in rep or "compiled" in rep)


def test_an_unwritable_install_caches_the_kernels_in_the_user_cache(tmp_path, monkeypatch):
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("")
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    kernel._cache_dir_fallback(blocker / "site-packages" / "claddaemon" / "study")  # __pycache__ cannot be made
    import os

    assert os.environ["NUMBA_CACHE_DIR"] == str(tmp_path / "xdg" / "claddaemon" / "numba")
    assert (tmp_path / "xdg" / "claddaemon" / "numba").is_dir()


@pytest.mark.slow
def test_the_kernel_cache_is_written_where_numba_cache_dir_says(tmp_path):
    import os
    import subprocess
    import sys

    code = ("from claddaemon.model import NOMINAL; from claddaemon.control.design import PAPER_DESIGNS;"
            "from claddaemon.scenario import PAPER; from claddaemon.session import Timing;"
            "from claddaemon.study.engine import Lane, run_lanes; from claddaemon.study import kernel;"
            "run_lanes([Lane(NOMINAL, PAPER_DESIGNS[0], 1e-6)], PAPER.replace(duration_min=8.0), Timing(), engine='numba');"
            "print(kernel.compile_report())")
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "nc"))
    first = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=240)
    assert first.returncode == 0, first.stderr
    assert "pid_kernel" in first.stdout and str(tmp_path / "nc") in first.stdout
    assert any(p.suffix == ".nbi" for p in (tmp_path / "nc").rglob("*"))
    second = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=240)
    assert "pid_kernel" in second.stdout and "(cache)" in second.stdout, second.stdout
    (stamp,) = (tmp_path / "nc").rglob("claddaemon-kernels.sha256")  # study/kernel_support.drop_stale_kernels
    stamp.write_text("0" * 64 + "\n")  # as if a shared law (kernel_laws.py) had changed since the cache was written
    third = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=240)
    assert "pid_kernel" in third.stdout and "(compiled)" in third.stdout, third.stdout


def test_the_fused_metrics_equal_the_numpy_metrics_on_the_same_traces(paper_group):
    from claddaemon.metrics import lane_metrics

    lanes, (k, _) = paper_group
    ref = lane_metrics(k.plan.t, np.ascontiguousarray(k.y.T), k.plan.y_sp, np.ascontiguousarray(k.u.T),
                       ~k.plan.induction)
    for m in ref:
        np.testing.assert_allclose(k.metrics[m], ref[m], rtol=1e-12, atol=1e-13, err_msg=m)


def test_simulation_alone_gives_the_same_traces_without_metrics():
    lanes = [Lane(p, d, 1e-4) for d in PAPER_DESIGNS[:3] for p in PATS[:3]]
    sc = PAPER.replace(duration_min=30.0)
    a = run_lanes(lanes, sc, Timing(5.0, None, 1e-4), 1, engine="numba")
    b = run_lanes(lanes, sc, Timing(5.0, None, 1e-4), 1, engine="numba", metrics=False)
    assert b.metrics == {} and np.array_equal(a.y, b.y) and np.array_equal(a.u, b.u)


def test_kept_lanes_across_blocks_get_the_same_traces_and_every_lane_the_same_metrics():
    # the kernel simulates lanes in blocks of kernel.LB; kept lanes in different blocks and positions
    lanes = [Lane(p, d, 1e-4) for d in PAPER_DESIGNS[:2] for p in PATS[:20]]
    sc = PAPER.replace(duration_min=40.0)
    full = run_lanes(lanes, sc, Timing(5.0, None, 1e-4), 2, engine="numba")
    keep = np.array([0, kernel.LB - 1, kernel.LB, 27, 39])
    part = run_lanes(lanes, sc, Timing(5.0, None, 1e-4), 2, engine="numba", traces=keep)
    assert part.y.shape == (full.y.shape[0], keep.size)
    assert np.array_equal(part.y, full.y[:, keep]) and np.array_equal(part.u, full.u[:, keep])
    for m in full.metrics:
        assert np.array_equal(part.metrics[m], full.metrics[m]), m


def test_the_kernels_median_is_numpys_exactly_with_ties_signs_and_any_length():
    rng = np.random.default_rng(5)
    rs, hist = np.empty((2, 5000), np.uint64), np.empty(kernel_metrics._RADIX, np.int64)
    cases = [np.array([3.0]), np.array([2.0, -1.0]), np.full(4000, 0.25), np.array([0.0, -0.0, 0.0, -0.0]),
             np.array([-np.inf, 1.0, np.inf, 2.0]), np.array([1.0, np.nan, 2.0])]
    for n in (2, 3, 63, 64, 65, 66, 1000, 4999, 5000):
        cases += [rng.standard_normal(n) * 10.0 ** rng.integers(-8, 8),
                  rng.integers(-3, 4, n).astype(float),  # many ties
                  np.abs(rng.standard_normal(n)) + 1.0]  # one binade: the exponent pass does not split it
    for a in cases:
        got = kernel_check.median(a, rs[:, :a.size], hist)
        want = np.median(a)
        assert (np.isnan(got) and np.isnan(want)) or got == want, (a.size, got, want)
