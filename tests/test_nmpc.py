"""The nonlinear MPC (kind nmpc) and its observers (disturbance, EKF, MHE): constraints, tracking far from the
operating point, the MHE's state constraint, resume, daemon == study."""

import asyncio
import json

import numpy as np
import pytest

from claddaemon.app import run_session
from claddaemon.config import Config, ConfigError
from claddaemon.control.design import ControllerDesign, DesignBasis, build_controllers
from claddaemon.model import NOMINAL, Plant
from claddaemon.record import SessionRecord
from claddaemon.scenario import PAPER, Scenario
from claddaemon.session import SessionPlan, Timing, control_step
from claddaemon.study.engine import Lane, run_lanes

BASIS = DesignBasis()
TU = 5.0 / 60.0
OBSERVERS = ("disturbance", "ekf", "mhe")


def _loop(design, scenario, patient=NOMINAL, V=1e-6, record_x=False):
    """The study's numpy path by hand: (ctrl, plan, y, u[, x_hat per tick])."""
    timing = Timing(5.0, None, V)
    plan = SessionPlan(scenario, timing)
    [(ctrl, _)] = build_controllers([design], timing.Tu, timing.Ty, V, [patient.u_max], BASIS)
    plant = Plant([patient])
    rng = np.random.default_rng(3)
    sd = np.sqrt(V / timing.Ty)
    Y, U, X = [], [], []
    for k in range(plan.n_ticks):
        y = plant.output(plan.output_factor(plan.t[k])) + sd * rng.normal()
        _, u = control_step(ctrl, plan, k, y, True, patient.u_max, scenario.induction_frac * patient.u_max)
        Y.append(float(y[0]))
        U.append(float(u[0]))
        X.append(ctrl.xh[0].copy())
        ctrl.propagate(u, timing.Tu)
        plant.advance(u, timing.Tu)
    out = (ctrl, plan, np.array(Y), np.array(U))
    return out + (np.array(X),) if record_x else out


@pytest.mark.parametrize("observer", OBSERVERS)
def test_nmpc_tracks_better_than_mpc_far_from_the_operating_point(observer):
    """Closed loop from y = 0 (no induction) and a set-point step 0.8 -> 0.5: the linear MPC's output is
    linearised at 0.8; through the Hill output the nmpc's error is smaller over both transients."""
    scen = PAPER.replace(duration_min=60.0, induction_min=0.0, setpoints=((0.0, 0.8), (30.0, 0.5)), disturbances=())
    iae = {}
    for kind, d in (("mpc", ControllerDesign("mpc")), ("nmpc", ControllerDesign("nmpc", observer=observer))):
        ctrl, plan, y, u = _loop(d, scen)
        e = np.abs(y - plan.y_sp) * TU
        iae[kind] = (e[plan.t < 10].sum(), e[(plan.t >= 30) & (plan.t < 40)].sum())
        assert np.all((u >= 0) & (u <= NOMINAL.u_max)) and ctrl.failures == 0
    assert iae["nmpc"][0] < 0.95 * iae["mpc"][0]  # measured 0.746 against 0.856 (all three observers)
    assert iae["nmpc"][1] < iae["mpc"][1]  # 0.571 against 0.606
    assert ctrl.sqp_taken > 0


@pytest.mark.parametrize("observer", ("disturbance", "mhe"))
def test_rate_dose_and_output_bounds_hold_in_closed_loop(observer):
    scen = PAPER.replace(duration_min=120.0, disturbances=())
    d = ControllerDesign("nmpc", du_max=3.0, dose_per_hour=330.0, y_max=0.83, observer=observer)
    ctrl, plan, y, u = _loop(d, scen)
    closed = ~plan.induction
    du = np.diff(u)[closed[1:] & closed[:-1]]
    assert np.max(np.abs(du)) <= 3.0 * TU + 1e-6
    per_hour = int(round(60.0 / TU))
    hour = np.convolve(u * TU, np.ones(per_hour))[per_hour - 1: u.size]
    assert hour.max() <= 330.0 + 1e-6 and hour.max() > 329.0
    assert ctrl.failures == 0 and np.all((u >= 0) & (u <= NOMINAL.u_max))
    _, _, y_free, _ = _loop(ControllerDesign("nmpc", observer=observer), scen)
    assert y[closed].max() < y_free[closed].max()


def test_mhe_keeps_the_state_non_negative_and_removes_an_unknown_offset():
    """An hour without drug then the closed loop, noisy marker (V 1e-4) on a patient whose PD the model does
    not know: every MHE estimate is >= 0 (its constraint) and the marker reaches the set point."""
    import dataclasses

    other = dataclasses.replace(NOMINAL, id="other-pd", x50=1.3 * NOMINAL.x50, gamma=2.5)
    scen = Scenario(duration_min=120.0, induction_min=0.0, setpoints=((0.0, 0.7),), disturbances=())
    ctrl, plan, y, u, x = _loop(ControllerDesign("nmpc", observer="mhe"), scen, patient=other, V=1e-4, record_x=True)
    assert x.min() >= 0.0
    late = plan.t > 90
    assert abs(np.mean(y[late]) - 0.7) < 0.01 and abs(ctrl.d[0]) > 0.05  # the offset is in d_hat
    assert ctrl.obs.solves > 0


@pytest.mark.parametrize("observer", OBSERVERS)
def test_state_round_trip_continues_identically(observer):
    d = ControllerDesign("nmpc", dose_per_hour=400.0, observer=observer)
    a = build_controllers([d], TU, TU, 1e-6, [NOMINAL.u_max], BASIS)[0][0]
    b = build_controllers([d], TU, TU, 1e-6, [NOMINAL.u_max], BASIS)[0][0]
    a.engage()
    for k in range(80):  # past the MHE's 60-sample window
        a.update(np.array([0.5 + 0.003 * k]), 0.8 if k < 40 else 0.64)
        a.propagate(np.array([a.u_c[0]]), TU)
    b.load_state(json.loads(json.dumps(a.state_dict())))
    for k in range(5):
        ua, ub = a.update(np.array([0.7]), 0.64), b.update(np.array([0.7]), 0.64)
        assert ua[0] == pytest.approx(ub[0], abs=1e-9)
        a.propagate(ua, TU)
        b.propagate(ub, TU)


def test_config_keys_and_bad_values_name_the_key():
    cfg = Config()
    cfg.set("session", "controller", "nmpc")
    cfg.set("controller", "observer", "mhe")
    cfg.set("controller", "mhe_window_min", 3.0)
    from claddaemon.build import design_from_config

    d = design_from_config(cfg)
    assert d.params.observer == "mhe" and d.params.mhe_window_min == 3.0 and d.params.sqp_iters == 2
    with pytest.raises(ConfigError, match=r"\[controller\] observer = 'kalman'; allowed: disturbance, ekf, mhe"):
        cfg.set("controller", "observer", "kalman")
    cfg.set("controller", "solver", "osqp")
    with pytest.raises(ConfigError, match=r"\[controller\]: nmpc's solver is daqp"):
        design_from_config(cfg)
    with pytest.raises(ValueError, match="sqp_iters must be a whole number in 0..10"):
        ControllerDesign("nmpc", sqp_iters=1.5)


def _cfg(duration, **controller):
    cfg = Config()
    for k, v in (("controller", "nmpc"), ("speed", "max"), ("duration_min", duration)):
        cfg.set("session", k, v)
    for k, v in controller.items():
        cfg.set("controller", k, v)
    return cfg


@pytest.mark.parametrize("observer", ("disturbance", "mhe"))
def test_daemon_session_equals_the_study_to_the_solver_tolerance(observer):
    # budget_ms 1e3 on both sides: this compares the daemon's trajectory with the study's; with the default 10 ms a
    # tick whose solve a loaded machine (or a first call) makes cost more CPU stops early on one side only (the
    # clean-clone CI at 01eea17 saw nmpc's bias differ by 5e-6 relative); tests/test_mpc.py tests the budget itself
    code, s = asyncio.run(run_session(_cfg(90.0, observer=observer, budget_ms=1e3), sim=True, quiet=True))
    assert code == 0 and s["ticks"] == 1080 and s["controller"] == "nmpc" and not s["alarms"]
    ref = run_lanes([Lane(NOMINAL, ControllerDesign("nmpc", observer=observer, budget_ms=1e3), 1e-6)],
                    PAPER.replace(duration_min=90.0), Timing(5.0, None, 1e-6), seed=0)
    for k in ("inacc", "bias", "uavg"):
        assert s[k] == pytest.approx(float(ref.metrics[k][0]), rel=1e-6, abs=1e-9), k


def test_after_a_manual_interlude_nmpc_returns_faster_than_mpc(tmp_path):
    """20 min of manual rate 0 in the daemon, then auto: the marker is far below the operating point;
    the nmpc's error over the 15 min after the return is smaller (measured 0.652 against 0.986)."""
    iae = {}
    for kind in ("mpc", "nmpc"):
        cfg = _cfg(70.0)
        cfg.set("session", "controller", kind)
        cfg.set("sim", "commands", [{"t": 30.0, "kind": "mode", "value": "manual"},
                                    {"t": 30.0, "kind": "manual_rate", "value": 0.0},
                                    {"t": 50.0, "kind": "mode", "value": "auto"}])
        cfg.set("output", "record", str(tmp_path / f"{kind}.db"))
        code, s = asyncio.run(run_session(cfg, sim=True, quiet=True))
        assert code == 0 and not s["alarms"]
        with SessionRecord(tmp_path / f"{kind}.db", readonly=True) as r:
            [info] = r.sessions()
            a = r.tick_arrays(info.id)
        w = (a["t_min"] >= 50) & (a["t_min"] < 65)
        assert a["y"][w].min() < 0.1  # far from the operating point when auto resumes
        assert np.all((a["u"] >= 0) & (a["u"] <= NOMINAL.u_max))
        iae[kind] = float(np.abs(a["y"][w] - a["y_sp"][w]).sum() * TU)
    assert iae["nmpc"] < 0.8 * iae["mpc"]


BIS_SCENARIO = """[scenario]
marker = "bis"
duration_min = 60.0
induction_min = 5.0
setpoints = [[0.0, 50.0], [30.0, 45.0]]
disturbances = []
remifentanil = [[0.0, 0.25], [20.0, 0.1]]
"""


def _bis_cfg(tmp_path, kind, **controller):
    f = tmp_path / "bis.toml"
    f.write_text(BIS_SCENARIO)
    cfg = Config()
    for sec, k, v in (("session", "controller", kind), ("session", "speed", "max"), ("session", "duration_min", 60.0),
                      ("session", "V", 1e-2), ("session", "scenario", str(f)), ("patient", "pk", "eleveld"),
                      ("patient", "remi_pk", "minto"), ("patient", "pd", "bis-bouillon")):
        cfg.set(sec, k, v)
    for k, v in controller.items():
        cfg.set("controller", k, v)
    cfg.set("output", "record", str(tmp_path / f"{kind}{len(controller)}.db"))
    return cfg


def _ticks(cfg):
    with SessionRecord(cfg.output.record, readonly=True) as r:
        [info] = r.sessions()
        return r.tick_arrays(info.id)


@pytest.mark.parametrize("kind", ("mpc", "nmpc"))
def test_bis_marker_falling_with_the_drug(tmp_path, kind):
    """BIS 0-100 (Eleveld + Minto + Bouillon, remifentanil): the marker falls with propofol.  The MPCs track
    it better than PID, daemon == study, and a soft lower bound on BIS (y_min, in BIS units) lifts its dip."""
    from claddaemon.control.design import model_basis
    from claddaemon.model import ModelSpec
    from claddaemon.scenario import load_scenario

    # budget_ms 1e3 on both sides: this compares the daemon's trajectory with the study's; with the default 10 ms a
    # tick whose solve a loaded machine (or a first call) makes cost more CPU stops early on one side only (the
    # clean-clone CI at 01eea17 saw nmpc's bias differ by 5e-6 relative); tests/test_mpc.py tests the budget itself
    code, s = asyncio.run(run_session(_bis_cfg(tmp_path, kind, budget_ms=1e3), sim=True, quiet=True))
    assert code == 0 and not s["alarms"]
    _, pid = asyncio.run(run_session(_bis_cfg(tmp_path, "pid"), sim=True, quiet=True))
    assert s["inacc"] < pid["inacc"] and abs(s["bias"]) < 2.0  # measured mpc 1.47 / nmpc 1.15 against PID 2.71 %
    a = _ticks(_bis_cfg(tmp_path, kind, budget_ms=1e3))
    assert np.all((a["u"] >= 0) & (a["u"] <= 79.5 + 1e-9))
    spec = ModelSpec("eleveld", "minto", "bis-bouillon")
    sc = load_scenario(tmp_path / "bis.toml")
    ref = run_lanes([Lane(NOMINAL.with_model(spec), ControllerDesign(kind, budget_ms=1e3), 1e-2)], sc, Timing(5.0, None, 1e-2),
                    seed=0, basis=model_basis(spec, sc, noise_model=sc.noise_model), engine="numpy")
    for k in ("inacc", "bias", "uavg"):
        assert s[k] == pytest.approx(float(ref.metrics[k][0]), rel=1e-6, abs=1e-9), k
    cfg_b = _bis_cfg(tmp_path, kind, budget_ms=1e3, y_min=47.0)
    code, sb = asyncio.run(run_session(cfg_b, sim=True, quiet=True))
    b = _ticks(cfg_b)
    after = a["t_min"] > 30  # set point 45: the bound (47, soft) keeps the marker above the free run's
    assert code == 0 and b["y"][after].min() > a["y"][after].min() + 1.0
