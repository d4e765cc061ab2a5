"""The constrained linear MPC (controller kind mpc): its QP, solvers, constraints, fall-back and both paths."""

import asyncio
import dataclasses

import numpy as np
import pytest

from claddaemon.app import run_session
from claddaemon.config import Config, ConfigError
from claddaemon.control.design import ControllerDesign, DesignBasis, build_controllers
from claddaemon.control.mpc_qp import QPShape, block_starts, condense
from claddaemon.control.mpc_solvers import DAQPSolver, OSQPSolver
from claddaemon.control.mpc_tune import default_tuning, time_constants
from claddaemon.model import NOMINAL, Plant, linearise, zoh
from claddaemon.scenario import PAPER, Scenario
from claddaemon.session import SessionPlan, Timing, control_step
from claddaemon.study.engine import Lane, run_lanes

BASIS = DesignBasis()
TU = 5.0 / 60.0


def _qp(**kw):
    lin = linearise(NOMINAL, float(BASIS.model.u_for_y(0.8)))
    shape = QPShape(Np=kw.pop("Np", 60), Nc=kw.pop("Nc", 6), Tu=TU, u_max=NOMINAL.u_max, **kw)
    return condense(BASIS.model, shape, float(lin.C[3]), float(lin.y_o), float(lin.x_o[3]))


def test_blocks_start_fine_and_cover_the_horizon():
    s = block_starts(120, 8)
    assert s[0] == 0 and s[1] == 1 and np.all(np.diff(s) >= 1) and s[-1] < 120
    assert np.all(np.diff(np.diff(s))[1:] >= 0)  # the blocks grow
    with pytest.raises(ValueError, match="moves"):
        block_starts(3, 5)


def test_condensed_prediction_is_the_discretised_model():
    qp = _qp()
    rng = np.random.default_rng(1)
    x0 = np.abs(rng.normal(size=4)) * np.array([5.0, 20.0, 50.0, 1e-4])
    v = rng.uniform(0, 20, qp.shape.Nc)
    u = np.repeat(v, qp.lengths)
    Ad, Bd = zoh(BASIS.model.A, BASIS.model.B, TU)
    x, y = x0.copy(), []
    for i in range(qp.shape.Np):
        x = Ad @ x + Bd * u[i]
        y.append(qp.y_r + qp.c * (x[3] - qp.x4_r) + 0.01)
    assert np.allclose(qp.predict_y(x0, 0.01, v), y, rtol=1e-12, atol=1e-14)
    # the cost 1/2 z'Hz + f'z equals J up to its constant: compare two points' differences
    y_sp, u_prev = 0.8, 3.0

    def J(vv):
        e = qp.predict_y(x0, 0.01, vv) - y_sp
        du = np.diff(np.concatenate([[u_prev], vv]))
        return np.sum(e ** 2) + qp.shape.r / qp.shape.u_max ** 2 * np.sum(du ** 2)

    f = qp.linear_term(x0[None], np.array([0.01]), y_sp, np.array([u_prev]))[0]
    Q = lambda vv: 0.5 * (vv / qp.scale) @ qp.H @ (vv / qp.scale) + f @ (vv / qp.scale)
    w = rng.uniform(0, 20, qp.shape.Nc)
    assert Q(v) - Q(w) == pytest.approx(J(v) - J(w), rel=1e-9)


def test_daqp_and_osqp_agree_on_a_constrained_tick():
    qp = _qp(du_max=2.0, dose_per_hour=300.0)
    x0 = BASIS.model.x_ss(2.0)
    f = qp.linear_term(x0[None], np.array([0.0]), 0.8, np.array([2.0]))[0]
    lo, hi = qp.bounds(x0[None], np.array([0.0]), 0.8, np.array([2.0]), np.full((1, qp.dose_ticks.size), 100.0),
                       np.array([NOMINAL.u_max]))
    a = DAQPSolver(qp.H, qp.A).solve(f, lo[0], hi[0])
    b = OSQPSolver(qp.H, qp.A).solve(f, lo[0], hi[0])
    assert a.ok and b.ok, (a.status, b.status)
    a.z, b.z = qp.unscale(a.z), qp.unscale(b.z)
    assert np.allclose(a.z, b.z, atol=1e-3)  # mg/min (OSQP's eps 1e-5 in units of u_max)
    assert a.active[qp.n:].any()  # the rate rows bind (the set point is far above the state)
    z = a.z
    rows = qp.A @ (z / qp.scale)  # the rows act on the solver units
    assert np.all(z[: qp.shape.Nc] >= -1e-9) and np.all(z[: qp.shape.Nc] <= NOMINAL.u_max + 1e-9)
    assert np.all(rows <= hi[0, qp.n:] + 1e-7) and np.all(rows >= lo[0, qp.n:] - 1e-7)


def test_the_tuner_derives_the_horizon_from_the_time_constants():
    tau = time_constants(BASIS.model)
    assert tau[0] < tau[1] < tau[2] < tau[3]
    assert tau[1] == pytest.approx(1 / 0.456, rel=1e-2)  # the effect site, 1/k_e0
    p = ControllerDesign("mpc").params
    t = default_tuning(BASIS.model, TU, p, NOMINAL.u_max)
    assert t.horizon_min == pytest.approx(4 * (tau[0] + tau[1]), abs=TU)
    assert t.Nc == 8 and t.tau_d == pytest.approx(tau[0])
    t2 = default_tuning(BASIS.model, TU, dataclasses.replace(p, horizon_min=5.0, moves=4), NOMINAL.u_max)
    assert t2.Np == 60 and t2.Nc == 4


def test_params_are_validated_with_the_fields_name():
    for bad, msg in (({"y_max": -0.5}, "y_max"), ({"moves": 2.5}, "moves"), ({"du_max": -1}, "du_max"),
                     ({"solver": "cplex"}, "solver must be one of daqp, osqp"), ({"y_min": 0.9, "y_max": 0.8}, "y_min")):
        with pytest.raises(ValueError, match=msg):
            ControllerDesign("mpc", **bad)
    assert ControllerDesign("mpc", horizon_min=8, du_max=2).label == "mpc horizon_min=8 du_max=2"


def _loop(design, scenario, patient=NOMINAL, V=1e-6):
    """The study's numpy path by hand: returns (ctrl, t, y, u) of one lane."""
    timing = Timing(5.0, None, V)
    plan = SessionPlan(scenario, timing)
    [(ctrl, _)] = build_controllers([design], timing.Tu, timing.Ty, V, [patient.u_max], BASIS)
    plant = Plant([patient])
    rng = np.random.default_rng(3)
    sd = np.sqrt(V / timing.Ty)
    Y, U = [], []
    for k in range(plan.n_ticks):
        y = plant.output(plan.output_factor(plan.t[k])) + sd * rng.normal()
        _, u = control_step(ctrl, plan, k, y, True, patient.u_max, scenario.induction_frac * patient.u_max)
        Y.append(float(y[0]))
        U.append(float(u[0]))
        ctrl.propagate(u, timing.Tu)
        plant.advance(u, timing.Tu)
    return ctrl, plan, np.array(Y), np.array(U)


def test_rate_dose_and_output_bounds_hold_in_closed_loop():
    scen = PAPER.replace(duration_min=120.0, disturbances=())
    d = ControllerDesign("mpc", du_max=3.0, dose_per_hour=330.0, y_max=0.83)
    ctrl, plan, y, u = _loop(d, scen)
    closed = ~plan.induction
    du = np.diff(u)[closed[1:] & closed[:-1]]
    assert np.max(np.abs(du)) <= 3.0 * TU + 1e-6  # rate of change, mg/min per tick
    per_hour = int(round(60.0 / TU))  # the rates of ticks k-719..k are given over the hour ending at t_k + T_u
    hour = np.convolve(u * TU, np.ones(per_hour))[per_hour - 1: u.size]
    assert hour.max() <= 330.0 + 1e-6 and hour.max() > 329.0  # it binds
    assert ctrl.failures == 0
    free_ctrl, _, y_free, _ = _loop(ControllerDesign("mpc"), scen)
    assert y[closed].max() < y_free[closed].max()  # the soft output bound lowers the peak after induction
    assert np.all((u >= 0) & (u <= NOMINAL.u_max))


def test_offset_free_on_a_patient_the_model_does_not_know():
    """Another PD (x50 +30 %, gamma 2.5) than the model's: the disturbance estimate removes the offset.
    With another PK too (a cohort patient) the error still falls to the drift of its 400-min mode."""
    from claddaemon.cohort import load_cohort

    scen = Scenario(duration_min=90.0, setpoints=((0.0, 0.7),), disturbances=())
    other_pd = dataclasses.replace(NOMINAL, id="other-pd", x50=1.3 * NOMINAL.x50, gamma=2.5)
    ctrl, plan, y, u = _loop(ControllerDesign("mpc"), scen, patient=other_pd, V=0.0)
    assert abs(y[-1] - 0.7) < 1e-5 and abs(ctrl.d[0]) > 0.1  # a sizeable offset, absorbed by d_hat
    ctrl, plan, y, u = _loop(ControllerDesign("mpc"), scen, patient=load_cohort()[7], V=0.0)
    assert abs(y[-1] - 0.7) < 1e-3


def test_infeasible_qp_falls_back_to_the_last_plan_with_an_alarm():
    """A used-up hourly dose with a rate bound that forbids stopping at once: the QP has no solution."""
    d = ControllerDesign("mpc", du_max=0.5, dose_per_hour=50.0)
    [(ctrl, _)] = build_controllers([d], TU, TU, 1e-6, [NOMINAL.u_max], BASIS)
    ctrl.engage()
    x = BASIS.model.x_ss(5.0)
    ctrl.xh[:] = x
    ctrl.u_prev[:] = 5.0
    u0 = ctrl.update(np.array([0.75]), 0.8)  # feasible: the hour is still empty
    assert ctrl.failures == 0 and not ctrl.take_events()
    plan = ctrl.plan[0].copy()
    for _ in range(3):
        ctrl.propagate(np.array([20.0]), TU)  # the pump gave far more than planned: the hour is used up
    ctrl.u_prev[:] = 20.0
    u1 = ctrl.update(np.array([0.75]), 0.8)
    assert ctrl.failures == 1
    [(level, kind, msg)] = ctrl.take_events()
    assert level == "ALARM_MEDIUM" and kind == "mpc_fallback" and "last feasible plan" in msg
    j = int(np.searchsorted(ctrl._qp.starts, 3, side="right")) - 1
    assert u1[0] == pytest.approx(plan[j]) and 0 <= u1[0] <= NOMINAL.u_max and np.isfinite(u0[0])
    assert ctrl.telemetry()["active"]["fallback"] is True


def test_state_round_trip_continues_identically():
    d = ControllerDesign("mpc", dose_per_hour=400.0)
    a = build_controllers([d], TU, TU, 1e-6, [NOMINAL.u_max], BASIS)[0][0]
    b = build_controllers([d], TU, TU, 1e-6, [NOMINAL.u_max], BASIS)[0][0]
    a.engage()
    for k in range(40):
        a.update(np.array([0.5 + 0.005 * k]), 0.8 if k < 20 else 0.64)
        a.propagate(np.array([a.u_c[0]]), TU)
    import json

    b.load_state(json.loads(json.dumps(a.state_dict())))
    for k in range(5):
        ua, ub = a.update(np.array([0.7]), 0.64), b.update(np.array([0.7]), 0.64)
        assert ua[0] == pytest.approx(ub[0], abs=1e-9)
        a.propagate(ua, TU)
        b.propagate(ub, TU)


def test_config_keys_and_bad_values_name_the_key():
    cfg = Config()
    cfg.set("session", "controller", "mpc")
    cfg.set("controller", "horizon_min", 8.0)
    cfg.set("controller", "y_max", 0.95)
    cfg.set("controller", "solver", "osqp")
    from claddaemon.build import design_from_config

    d = design_from_config(cfg)
    assert d.params.horizon_min == 8.0 and d.params.y_max == 0.95 and d.params.solver == "osqp"
    with pytest.raises(ConfigError, match=r"\[controller\] solver = 'cplex'; allowed: daqp, osqp"):
        cfg.set("controller", "solver", "cplex")
    with pytest.raises(ConfigError, match=r"\[controller\] du_max = -1.0; must be >= 0"):
        cfg.set("controller", "du_max", -1.0)
    cfg.set("controller", "solver", "daqp")
    cfg.set("controller", "y_max", 1.2)
    from claddaemon.build import build_session

    with pytest.raises(ConfigError, match=r"\[controller\] mpc .*y_max and y_min must be in \(0, 1\) on this marker"):
        build_session(cfg)  # the range is the model's marker: (0, 100) on BIS (tests/test_nmpc.py)


def _cfg(duration, **controller):
    cfg = Config()
    for k, v in (("controller", "mpc"), ("speed", "max"), ("duration_min", duration)):
        cfg.set("session", k, v)
    for k, v in controller.items():
        cfg.set("controller", k, v)
    return cfg


def test_daemon_session_equals_the_study_to_the_solver_tolerance():
    # budget_ms 1e3 on both sides: this compares the daemon's trajectory with the study's; with the default 10 ms a
    # tick whose solve a loaded machine (or a first call) makes cost more CPU stops early on one side only (the
    # clean-clone CI at 01eea17 saw nmpc's bias differ by 5e-6 relative); tests/test_mpc.py tests the budget itself
    code, s = asyncio.run(run_session(_cfg(150.0, budget_ms=1e3), sim=True, quiet=True))
    assert code == 0 and s["ticks"] == 1800 and s["controller"] == "mpc" and not s["alarms"]
    ref = run_lanes([Lane(NOMINAL, ControllerDesign("mpc", budget_ms=1e3), 1e-6)], PAPER.replace(duration_min=150.0),
                    Timing(5.0, None, 1e-6), seed=0)
    for k in ("inacc", "bias", "uavg"):
        assert s[k] == pytest.approx(float(ref.metrics[k][0]), rel=1e-6, abs=1e-9), k
    cfg = _cfg(150.0)
    cfg.session.controller = "pid"
    _, pid = asyncio.run(run_session(cfg, sim=True, quiet=True))
    assert s["inacc"] <= pid["inacc"]


def test_a_time_out_in_the_daemon_falls_back_with_one_alarm_per_run():
    """budget_ms below any solve's CPU time: every tick times out; the rate holds, one alarm, no fault."""
    code, s = asyncio.run(run_session(_cfg(15.0, budget_ms=1e-6), sim=True, quiet=True))
    assert code == 0 and s["ticks"] == 180
    kinds = [a["kind"] for a in s["alarms"]]
    assert kinds == ["mpc_fallback"] and "time-out" in s["alarms"][0]["message"]
    assert s["uavg"] == pytest.approx(0.1 * NOMINAL.u_max, rel=1e-9)  # the induction rate, held
    # the same controller recovers once the budget allows a solve, with an INFO event
    [(ctrl, _)] = build_controllers([ControllerDesign("mpc", budget_ms=1e-6)], TU, TU, 1e-6, [NOMINAL.u_max], BASIS)
    for _ in range(3):
        ctrl.update(np.array([0.5]), 0.8)
        ctrl.propagate(np.array([5.0]), TU)
    ctrl.budget_s = 1.0
    ctrl.update(np.array([0.5]), 0.8)
    assert [e[1] for e in ctrl.take_events()] == ["mpc_fallback", "mpc_recovered"] and ctrl.failures == 3


def test_rerun_telemetry_carries_the_prediction_and_active_constraints(tmp_path):
    import rerun as rr

    rrd = tmp_path / "run.rrd"
    cfg = _cfg(10.0, du_max=2.0)
    cfg.set("output", "rerun", "save")
    cfg.set("output", "rerun_target", str(rrd))
    code, s = asyncio.run(run_session(cfg, sim=True, quiet=True))
    assert code == 0 and s["ticks"] == 120
    rows: dict = {"/bed1/mpc/prediction": [], "/bed1/mpc/active": []}
    for ch in rr.chunk.RrdReader(rrd).stream().to_chunks():
        if not ch.is_static and ch.entity_path in rows:
            rows[ch.entity_path] += ch.to_record_batch().column("Scalars:scalars").to_pylist()
    pred, act = np.array(rows["/bed1/mpc/prediction"]), np.array(rows["/bed1/mpc/active"])
    assert pred.shape == (120, 3) and act.shape == (120, 6)
    assert np.all(np.abs(pred[-30:, 1:] - 0.8) < 0.02)  # mid-horizon and horizon end: the plan reaches y_sp
    assert act[:, 2].any() and not act[:, 5].any()  # the rate bound binds at times; no fall-back


def test_study_cli_runs_mpc_beside_pid_on_the_numpy_engine(tmp_path):
    """A grid with a kernel-less kind (mpc) and pid: without --engine the study picks the numpy engine."""
    import subprocess
    import sys

    (tmp_path / "c.csv").write_text("id,age_yr,height_cm,weight_kg,sex\n1,74,151,65,F\n2,56,154,59,F\n")
    (tmp_path / "s.toml").write_text("[scenario]\nduration_min = 20.0\n")
    r = subprocess.run([sys.executable, "-m", "claddaemon.cli", "study", "run", "--out", str(tmp_path / "o"),
                        "--design", "mpc", "--design", "pid", "--Tu", "5", "--V", "1e-4", "--cohort",
                        str(tmp_path / "c.csv"), "--scenario", str(tmp_path / "s.toml")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "mpc have no compiled kernel: the study runs on the numpy engine" in r.stderr
    rows = (tmp_path / "o" / "table1.csv").read_text().splitlines()
    assert rows[1].startswith("mpc,") or rows[2].startswith("mpc,")


def test_vectorised_unconstrained_step_equals_daqp_on_every_lane():
    """The study's batched step (lanes whose unconstrained optimum is feasible take z = -H^-1 f at once) gives
    the rates DAQP gives lane by lane, on 6 cohort patients over induction, set-point changes and bounds."""
    from claddaemon.cohort import load_cohort

    pats = load_cohort()[:6]
    scen = PAPER.replace(duration_min=200.0)
    timing = Timing(5.0, None, 1e-4)
    plan = SessionPlan(scen, timing)
    runs = []
    for vector in (True, False):
        [(ctrl, _)] = build_controllers([ControllerDesign("mpc")] * 6, timing.Tu, timing.Ty, np.full(6, 1e-4),
                                        np.array([p.u_max for p in pats]), BASIS)
        ctrl.free_step = vector
        plant = Plant(pats)
        rng = np.random.default_rng(5)
        U, status = [], []
        for k in range(plan.n_ticks):
            y = plant.output(plan.output_factor(plan.t[k])) + 0.01 * rng.normal(size=6)
            _, u = control_step(ctrl, plan, k, y, True, np.array([p.u_max for p in pats]),
                                scen.induction_frac * np.array([p.u_max for p in pats]))
            U.append(u.copy())
            status.append(ctrl.last.status)
            ctrl.propagate(u, timing.Tu)
            plant.advance(u, timing.Tu)
        runs.append((np.array(U), ctrl, status))
    (Uv, cv, sv), (Ud, cd, sd) = runs
    assert np.max(np.abs(Uv - Ud)) < 1e-7
    assert cv.failures == cd.failures == 0 and cv.solves == cd.solves
    # lane 0 took both paths in the batched run (most ticks unconstrained; the saturated ones through DAQP),
    # and only DAQP in the other
    free = sum(s == "unconstrained optimum is feasible" for s in sv)
    assert plan.n_ticks // 2 < free < plan.n_ticks and not any(s == "unconstrained optimum is feasible" for s in sd)


def _origins(container):
    out = []
    for c in getattr(container, "contents", ()):
        out += [str(c.origin)] if hasattr(c, "origin") else _origins(c)  # a view, or a container
    return out


def test_the_dashboard_has_the_mpc_row_for_the_mpc_kinds_only():
    from claddaemon.telemetry import default_blueprint

    for kind in ("mpc", "nmpc"):
        views = _origins(default_blueprint("bed7", kind).root_container)
        assert "/bed7/mpc/prediction" in views and "/bed7/mpc/active" in views and "/bed7/marker" in views
    assert not any("mpc" in v for v in _origins(default_blueprint("bed7", "pid").root_container))
