"""Study engine: many lanes (patient x design x noise) through one scenario at one timing.

Two engines, equal to 1e-12 on the regular rows; the chaotic (bang-bang) rho = 1e13 rows are
compared by distribution (tests/test_study_kernel.py, docs/reproduction.md):

* "numpy", the reference: lanes in lock-step; each step advances one nonlinear
  Plant for all lanes and calls the shared `control_step` once per controller
  family (the daemon's code path).
* "numba" (default when numba is importable): the fused compiled loops of
  study/kernel.py, fed with the parameters of the same controller objects: each
  controller kind's `kernel` (a control.kinds.StudyKernel) names its loop and reads
  the loop's arguments from the controller; a kind without one runs on "numpy".

Results hold per-lane metrics and (optionally) traces.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import logging
from typing import Iterator, Sequence
import time as _time

import numpy as np

from ..control.design import ControllerDesign, DesignBasis, build_controllers, controller_kind
from ..control.kinds import KernelSetting
from ..model import Patient, Plant, pd_model, pk_matrices, zoh
from ..noise import NoiseStream
from .normals import stream_draws
from ..noise import measurement_variance
from ..scenario import Scenario
from ..session import SessionPlan, Timing, control_step, saturate
from . import kernel as _kernel
from . import surface as _surface
from . import kernel_bench as _kbench
from ..metrics import METRICS, lane_metrics, session_metrics
from ..monitor import MonitorStream, monitor_model, shaped_noise

log = logging.getLogger(__name__)
ENGINES = ("numba", "numpy")


def has_kernel(model) -> bool:
    """True if a compiled kernel simulates this ModelSpec: the paper's model (study/kernel.py), or a model
    whose PD has a response-surface form without a marker delay (PDModel.surface: study/kernel_surface.py)."""
    return model.is_paper or _surface.supports(model)


def default_engine() -> str:
    """'numba' when it is importable, else 'numpy' (logged once)."""
    if _kernel.AVAILABLE:
        return "numba"
    if not getattr(default_engine, "_said", False):
        log.warning("numba is not importable: the study runs on the numpy reference engine (slower)")
        default_engine._said = True
    return "numpy"


@dataclasses.dataclass(frozen=True)
class Lane:
    patient: Patient
    design: ControllerDesign
    V: float


class LaneGrid(Sequence):
    """The lanes (design, V, patient) of a T_u group in configuration-major order, made on demand.

    lane i = config i // n_patients (design-major, then V), patient i % n_patients.  configs: the (design, V)
    pairs if not every design with every V (a study chunk's configurations, as given).
    """

    def __init__(self, designs: list[ControllerDesign], Vs: list[float], patients: list[Patient],
                 configs: list[tuple[ControllerDesign, float]] | None = None):
        self.designs, self.Vs, self.patients = list(designs), list(Vs), list(patients)
        self.configs = [(d, V) for d in self.designs for V in self.Vs] if configs is None else list(configs)

    def __len__(self) -> int:
        return len(self.configs) * len(self.patients)

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        d, V = self.configs[i // len(self.patients)]
        return Lane(self.patients[i % len(self.patients)], d, V)

    def __iter__(self) -> Iterator[Lane]:
        for d, V in self.configs:
            for p in self.patients:
                yield Lane(p, d, V)



def lane_column(lanes, name: str) -> list:
    """[getattr(ln, name) for ln in lanes], name "patient", "design" or "V"; a LaneGrid's without making its Lanes."""
    if isinstance(lanes, LaneGrid):
        if name == "patient":
            return lanes.patients * len(lanes.configs)
        i = 0 if name == "design" else 1
        P = len(lanes.patients)
        return list(itertools.chain.from_iterable(itertools.repeat(c[i], P) for c in lanes.configs))
    return [getattr(ln, name) for ln in lanes]


@dataclasses.dataclass
class LaneResults:
    lanes: "Sequence[Lane]"  # a list, or a LaneGrid
    timing: Timing
    plan: SessionPlan
    metrics: dict[str, np.ndarray]
    y: np.ndarray | None = None  # (ticks, n) measured marker at ticks (a view of (n, ticks) for numba)
    y_true: np.ndarray | None = None
    u: np.ndarray | None = None  # (ticks, n) applied rate
    u_c: np.ndarray | None = None
    sim_seconds: float = 0.0  # wall time of the simulation (no metrics, no noise generation)
    sim_cpu_seconds: float = 0.0  # the same as CPU time of this thread (robust on a loaded machine)
    summaries: dict = dataclasses.field(default_factory=dict)  # {(design, T_u s, V): plots.TraceSummary}
    stored: np.ndarray | None = None  # lanes whose traces y, u hold (their columns); None: every lane
    bench: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # run_lanes(bench=...): fused, (n,) each

    @property
    def patient_steps(self) -> int:
        return self.plan.n_ticks * len(self.lanes)


def lane_noise(lanes: list[Lane], plan: SessionPlan, seed: int) -> np.ndarray:
    """(n_samples, n_lanes) measurement noise; one stream per (seed, patient, T_y)."""
    streams: dict[str, np.ndarray] = {}
    out = np.empty((plan.n_samples, len(lanes)))
    for i, ln in enumerate(lanes):
        z = streams.get(ln.patient.id)
        if z is None:
            z = streams[ln.patient.id] = NoiseStream(seed, ln.patient.id, plan.timing.ty_s).draws(plan.n_samples)
        out[:, i] = np.sqrt(measurement_variance(ln.V, plan.timing.Ty, plan.scenario.noise_model)) * z
    return out


def patient_noise(patients: list[Patient], plan: SessionPlan, seed: int) -> np.ndarray:
    """(n_patients, n_samples) standard-normal monitor noise, one stream per (seed, patient, T_y)."""
    return stream_draws(seed, [p.id for p in patients], plan.timing.ty_s, plan.n_samples)  # NoiseStream's, bit for bit


def _distinct(objs) -> list:
    """The distinct objects of objs by identity, in first-seen order (a chunk's lanes share their patient,
    design and model objects: per-object work is then done once, not once per lane)."""
    return list({id(o): o for o in objs}.values())


def patient_rows(lanes) -> tuple[list[Patient], np.ndarray]:
    """(the lanes' distinct patients, each lane's row among them (n,) int64); patients are told apart by
    Patient.key (id, model): one cohort under two models is two sets of patients."""
    grid = isinstance(lanes, LaneGrid)
    per_lane = lanes.patients if grid else lane_column(lanes, "patient")
    rows: dict[tuple, int] = {}
    by_obj: dict[int, int] = {}  # id(patient object) -> row: the key is made once per object
    pats: list[Patient] = []
    pat = np.empty(len(per_lane), dtype=np.int64)
    for i, p in enumerate(per_lane):
        r = by_obj.get(id(p))
        if r is None:
            r = rows.setdefault(p.key, len(pats))
            if r == len(pats):
                pats.append(p)
            by_obj[id(p)] = r
        pat[i] = r
    return pats, (np.tile(pat, len(lanes.configs)) if grid else pat)


def lane_noise_sd(lanes, timing: Timing, scenario: Scenario) -> np.ndarray:
    """(n,) each lane's monitor noise sd, sqrt(measurement_variance(V, T_y)), once per distinct V."""
    sd: dict[float, float] = {}
    Vs = lane_column(lanes, "V")
    out = np.empty(len(Vs))
    for i, V in enumerate(Vs):
        v = sd.get(V)
        if v is None:
            v = sd[V] = float(np.sqrt(measurement_variance(V, timing.Ty, scenario.noise_model)))
        out[i] = v
    return out


def lane_u_max(scenario: Scenario, patient_u_max: np.ndarray) -> np.ndarray:
    """Each lane's propofol rate limit (mg/min): the scenario's u_max_mg_min, else the patient's 1 mg/kg/min."""
    if scenario.u_max_mg_min:
        return np.full(patient_u_max.shape, float(scenario.u_max_mg_min))
    return patient_u_max


def needs_reference_engine(scenario: Scenario, models=None) -> str:
    """Why this scenario runs on the numpy engine only ("" if a kernel can run it): with `models` (the
    lanes' ModelSpecs) all compiled (has_kernel), nothing (the surface loops run profiles and monitors);
    without, a stimulation profile or a monitor model other than "ideal" (the paper's kernel has neither)."""
    if models is not None and all(has_kernel(m) for m in models):
        return ""
    if scenario.disturbance_profile:
        return f"disturbance_profile {scenario.disturbance_profile!r}"
    if scenario.monitor != "ideal":
        return f"monitor {scenario.monitor!r}"
    return ""


def check_profile_marker(scenario: Scenario, patients) -> None:
    """A named profile and a shaped monitor noise are in BIS units: refuse them on the paper's 0-1
    marker (a 'custom' table is in the marker's own units and goes with any)."""
    p = scenario.disturbance_profile
    paper = any(pd_model(spec.pd).marker != "BIS" for spec in {pt.model for pt in patients})  # by name, once per model
    if p and p != "custom" and paper:
        raise ValueError(f"disturbance_profile {p!r} is a BIS profile (BIS units); the paper's marker is in 0-1: "
                         f"use a BIS PD, or disturbance_profile 'custom' with a table in the marker's units")
    if paper and monitor_model(scenario.monitor).noise != "white":
        raise ValueError(f"monitor {scenario.monitor!r} adds BIS-unit noise; the paper's marker is in 0-1: use a "
                         f"BIS PD, or monitor 'ideal'")


def _monitor_parts(lanes: list[Lane], plan: SessionPlan, seed: int):
    """(noise (n_samples, n_lanes), MonitorStream or None, profile offset (n_samples,)) for the numpy engine."""
    sc = plan.scenario
    model = monitor_model(sc.monitor)
    if model.noise == "white":
        noise = lane_noise(lanes, plan, seed)
    else:
        streams: dict[str, np.ndarray] = {}
        z = np.empty((len(lanes), plan.n_samples))
        for i, ln in enumerate(lanes):
            if ln.patient.id not in streams:
                streams[ln.patient.id] = NoiseStream(seed, ln.patient.id, plan.timing.ty_s).draws(plan.n_samples)
            z[i] = streams[ln.patient.id]
        noise = np.ascontiguousarray(shaped_noise(model, z, plan.timing.ty_s, 0.0).T)
    mon = None if model.delay_s == 0 and model.smoothing_s == 0 else MonitorStream(model, len(lanes), plan.timing.ty_s)
    ts = np.array([plan.step_time(j * plan.steps_per_sample) for j in range(plan.n_samples)])
    return noise, mon, sc.profile(ts)


def run_lanes(lanes: list[Lane], scenario: Scenario, timing: Timing, seed: int = 0,
              basis: DesignBasis | None = None, traces: bool = True, estimator: str = "steady",
              progress=None, engine: str | None = None, metrics: bool = True, bench: tuple | None = None) -> LaneResults:
    """Simulate all lanes (same timing) through the scenario.

    engine: "numba" | "numpy" | None (default_engine()).  metrics=False: no session metrics (either
    engine), the simulation alone (benchmarks/bench_study.py; study.benchmark computes its own).  bench: metrics.
    benchmark_metrics' (induction_end_min, falling, disturbances, closed_from_min): the compiled loops also compute
    the lanes' benchmark metrics from their block buffers (LaneResults.bench; the numpy engine ignores it: the
    caller computes them from the traces, metrics.benchmark_metrics).  progress(fraction) is
    called about 20 times during the run if given (numpy engine; the kernel
    reports once per family).
    """
    basis = basis or DesignBasis(q_reading="scalar", noise_model=scenario.noise_model)
    specs = {k: controller_kind(k) for k in {d.kind for d in _distinct(lane_column(lanes, "design"))}}
    no_kernel = sorted(k for k, spec in specs.items() if spec.kernel is None)
    if engine is None and no_kernel:
        engine = "numpy"  # a controller kind without a compiled kernel runs on the reference engine
    patients = _distinct(lane_column(lanes, "patient"))  # (the checks below per patient object, not per lane)
    model_set = set(_distinct(p.model for p in patients))
    models = sorted({m.label for m in model_set if not has_kernel(m)})
    if models and engine in (None, "numba"):
        # the compiled kernel is the paper's model's (Schnider, sigmoid-Emax on the effect amount)
        log.info("patient model %s has no compiled kernel: the study runs on the numpy engine", ", ".join(models))
        engine = "numpy"
    why = needs_reference_engine(scenario, model_set)
    if engine is None and why:
        engine = "numpy"
    if engine is None and estimator != "steady":
        engine = "numpy"  # the compiled kernel has the paper's fixed-gain filter only
    if engine is None and _surface.wanted(patients, scenario) and \
            any(s.kernel is not None and s.kernel.loop not in _surface.LOOP_NAMES for s in specs.values()):
        engine = "numpy"  # a compiled loop without a surface twin
    if engine is None and any(s.kernel is not None and s.kernel.loop == "lqg" for s in specs.values()) and \
            basis.lqg_model.A.shape != (4, 4):
        engine = "numpy"  # the compiled LQG loops hold a 4-state design model (not one with delay lags)
    engine = engine or default_engine()
    if engine == "numba" and no_kernel:
        raise ValueError(f"controller kind(s) {', '.join(no_kernel)} have no numba kernel; use engine 'numpy'")
    if engine == "numba" and why:
        raise ValueError(f"{why} runs on the numpy engine only (not in the compiled kernel yet); use engine 'numpy'")
    check_profile_marker(scenario, patients)
    unknown = sorted(f"{k} ({spec.kernel.loop!r})" for k, spec in specs.items()
                     if spec.kernel is not None and spec.kernel.loop not in _kernel.LOOPS)
    if engine == "numba" and unknown:
        raise ValueError(f"controller kind(s) {', '.join(unknown)}: no such compiled loop; "
                         f"study.kernel.LOOPS has {', '.join(_kernel.LOOPS)}")
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, not {engine!r}")
    if engine == "numba":
        if not _kernel.AVAILABLE:
            raise ValueError("engine 'numba' needs numba (pip install numba); use engine 'numpy'")
        if estimator != "steady":
            raise ValueError(f"--engine numba runs only the paper's steady-state estimator (--estimator steady), not "
                             f"{estimator!r}; use --engine numpy (the default for that estimator)")
        if _surface.wanted(patients, scenario):
            return _run_surface(lanes, scenario, timing, seed, basis, traces, progress, metrics, bench)
        return _run_kernel(lanes, scenario, timing, seed, basis, traces, progress, metrics, bench)
    plan = SessionPlan(scenario, timing)
    n = len(lanes)
    plant = Plant([ln.patient for ln in lanes])
    weights = np.array([ln.patient.weight for ln in lanes])
    u_max = lane_u_max(scenario, plant.u_max)
    ratio = scenario.remifentanil_ratio
    if ratio and not plant.remi:
        raise ValueError("remifentanil_ratio needs a remifentanil PK model (--remi-pk)")
    u_ind = scenario.induction_frac * u_max
    # one controller object per family (gains per lane: designs and V may differ)
    groups = build_controllers(lane_column(lanes, "design"), timing.Tu, timing.Ty, lane_column(lanes, "V"),
                               u_max, basis, estimator)
    remi_ctrl = _bind_lanes(groups, lanes, scenario, plant)
    noise, mon, prof = _monitor_parts(lanes, plan, seed)
    T = plan.n_ticks
    Y = np.empty((T, n))
    U = np.empty((T, n))
    UC = np.empty((T, n)) if traces else None
    YT = np.empty((T, n)) if (traces or scenario.metric_signal == "true") else None
    jumps = plan.state_jumps()
    spt, sps = plan.steps_per_tick, plan.steps_per_sample
    base = plan.base_ms / 60000.0
    Tu = timing.Tu
    u = u_ind.copy()
    u_c = np.zeros(n)
    y_meas = y_true = None
    fresh = False
    every = max(1, plan.n_steps // 20)
    dfac = [plan.output_factor(plan.step_time(j * sps)) for j in range(plan.n_samples)]
    t0, c0 = _time.perf_counter(), _time.thread_time()
    for step in range(plan.n_steps):
        if progress is not None and step % every == 0:
            progress(step / plan.n_steps)
        if jumps and step in jumps:
            plant.scale_x4(jumps[step])
        if step % sps == 0:
            j = step // sps
            y_true = plant.output(dfac[j])
            if prof[j] != 0.0:
                y_true = y_true + prof[j]  # the stimulus is in the true marker (as PAS adds it to BIS)
            y_meas = (y_true if mon is None else mon(y_true)) + noise[j]
            fresh = True
        if step % spt == 0:
            k = step // spt
            for ctrl, sl in groups:
                u_c[sl], u[sl] = control_step(ctrl, plan, k, y_meas[sl], fresh, u_max[sl], u_ind[sl], saturate)
            fresh = False
            Y[k] = y_meas
            U[k] = u
            if UC is not None:
                UC[k] = u_c
            if YT is not None:
                YT[k] = y_true
            for ctrl, sl in groups:
                ctrl.propagate(u[sl], Tu)
        if remi_ctrl:  # remifentanil commanded by the controllers (ug/min; mpc-tiva)
            plant.advance(u, base, _remi_commands(groups, n))
        elif ratio:  # remifentanil a multiple of the applied propofol rate (ug/min per mg/min)
            plant.advance(u, base, ratio * u)
        elif plant.remi:  # the scenario's remifentanil (ug/kg/min x weight), as the simulated bed gives it
            plant.advance(u, base, plan.scenario.remifentanil_rate(plan.step_time(step)) * weights)
        else:
            plant.advance(u, base)
    sim_s, sim_c = _time.perf_counter() - t0, _time.thread_time() - c0
    ysig = Y if scenario.metric_signal == "measured" else YT
    if ysig is None:
        raise ValueError("metric_signal 'true' needs traces=True")
    metrics = session_metrics(plan.t, ysig, plan.y_sp, U, ~plan.induction) if metrics else {}
    return LaneResults(lanes, timing, plan, metrics, Y if traces else None, YT, U if traces else None, UC, sim_s, sim_c)


def traced_lanes(traces, n: int) -> np.ndarray:
    """The lane indices whose traces a run keeps: traces True (all n), False/None (none) or the indices."""
    if traces is True:
        return np.arange(n)
    if traces is False or traces is None:
        return np.arange(0)
    return np.asarray(traces, dtype=np.int64)


def _bench_args(plan: SessionPlan, scenario: Scenario, bench, n: int) -> tuple:
    """(BM, kernel_bench.bench_plan) for run_lanes' bench (no rows if None) and the bench dict's names."""
    if bench is None:
        return _kbench.no_bench(), ()
    bp = _kbench.bench_plan(plan.t, plan.y_sp, *bench, mtrue=scenario.metric_signal == "true")
    names = _kbench.bench_names(len(bench[2]))
    return (np.empty((n, len(names))), bp), names


def _run_surface(lanes: list[Lane], scenario: Scenario, timing: Timing, seed: int, basis: DesignBasis,
                 traces, progress=None, want_metrics: bool = True, bench=None) -> LaneResults:
    """run_lanes on the surface loops (study/surface.py): the model library's BIS PDs, remifentanil,
    stimulation profiles and monitor models.  traces as _run_kernel; the session metrics (if wanted)
    from the traces (metrics.lane_metrics), all of them kept for it."""
    plan = SessionPlan(scenario, timing)
    n = len(lanes)
    pats, pat = patient_rows(lanes)
    u_max = lane_u_max(scenario, np.array([p.u_max for p in pats])[pat])
    groups = build_controllers(lane_column(lanes, "design"), timing.Tu, timing.Ty, lane_column(lanes, "V"),
                               u_max, basis, "steady")
    req = traced_lanes(traces, n)
    stored = np.arange(n) if want_metrics else req  # the metrics need every lane's trace
    want_yt = traces is True or scenario.metric_signal == "true"
    z = patient_noise(pats, plan, seed)
    nscale = lane_noise_sd(lanes, timing, scenario)
    bargs, bnames = _bench_args(plan, scenario, bench, n)
    Y, U, YT, sim_s, sim_c = _surface.simulate(
        plan, pats, pat, z, nscale, u_max, scenario.induction_frac * u_max, groups, lane_column(lanes, "design"),
        stored, want_yt, progress, bargs)
    bm = {k: bargs[0][:, i].copy() for i, k in enumerate(bnames)}
    metrics = {}
    if want_metrics:
        metrics = lane_metrics(plan.t, Y if scenario.metric_signal == "measured" else YT, plan.y_sp, U,
                               ~plan.induction)
    rows = req if stored.size == n else np.arange(req.size)  # the requested lanes' rows of Y, U
    if not rows.size:
        return LaneResults(lanes, timing, plan, metrics, None, None, None, None, sim_s, sim_c, stored=req, bench=bm)

    def sel(a):
        return a.T if rows.size == a.shape[0] else a[rows].T

    return LaneResults(lanes, timing, plan, metrics, sel(Y), sel(YT) if (want_yt and traces is True) else None,
                       sel(U), None, sim_s, sim_c, stored=None if traces is True else req, bench=bm)


def _bind_lanes(groups, lanes: list[Lane], scenario: Scenario, plant: Plant) -> bool:
    """Give each controller that asks for them (`bind_lanes`) its lanes' patients; True if a controller commands
    remifentanil (`remi_rate`, ug/min), then refused with a scenario remifentanil key or without a remifentanil PK."""
    remi = False
    for ctrl, sl in groups:
        if hasattr(ctrl, "bind_lanes"):
            idx = np.arange(len(lanes))[sl]
            ctrl.bind_lanes([lanes[int(i)].patient for i in idx])
        remi |= hasattr(ctrl, "remi_rate")
    if remi and (scenario.remifentanil_ratio or scenario.remifentanil):
        raise ValueError("a controller that commands remifentanil (mpc-tiva) runs with neither the scenario's "
                         "remifentanil nor remifentanil_ratio; remove them")
    if remi and not plant.remi:
        raise ValueError("a controller that commands remifentanil (mpc-tiva) needs a remifentanil PK model (--remi-pk)")
    return remi


def _remi_commands(groups, n: int) -> np.ndarray:
    """(n,) remifentanil rates (ug/min) the controllers commanded at their last update (0 for the others)."""
    out = np.zeros(n)
    for ctrl, sl in groups:
        r = getattr(ctrl, "remi_rate", None)
        if r is not None:
            out[sl] = r
    return out


_N_STEPS_ARG = 18  # position of n_steps in the kernels' arguments


@functools.lru_cache(maxsize=8)
def plan_parts(scenario: Scenario, timing: Timing) -> tuple[SessionPlan, np.ndarray]:
    """The SessionPlan of (scenario, timing) and its output factor at each monitor sample (n_samples,),
    made once per process: every chunk of a study's T_u group shares them (about 10 ms a chunk at
    T_u = 5 s, 600 min).  Neither is written to by the kernels."""
    plan = SessionPlan(scenario, timing)
    dfac = np.array([plan.output_factor(plan.step_time(j * plan.steps_per_sample)) for j in range(plan.n_samples)])
    return plan, dfac


def fused_metrics(plan: SessionPlan) -> bool:
    """True if the compiled kernel computes this plan's session metrics itself (no lane's trace kept for them):
    the metric window is the closed-loop suffix first_closed.. of the ticks (as every plan has)."""
    w, k0 = ~plan.induction, plan.first_closed
    return k0 < plan.n_ticks and bool(np.all(w[k0:])) and not np.any(w[:k0])


def _run_kernel(lanes: list[Lane], scenario: Scenario, timing: Timing, seed: int, basis: DesignBasis,
                traces, progress=None, want_metrics: bool = True, bench=None) -> LaneResults:
    """run_lanes on the compiled kernels: same controllers, noise, plan.

    traces: True (every lane's y, u, y_true), False (none) or an array of lane indices whose
    y and u are kept (LaneResults.stored); the metrics are computed in the kernel either way.
    """
    plan, dfac = plan_parts(scenario, timing)
    n = len(lanes)
    T = plan.n_ticks
    # patients: one plant discretisation and one noise stream per distinct patient
    pats, pat = patient_rows(lanes)
    mats = [pk_matrices(p) for p in pats]
    base = plan.base_ms / 60000.0
    Ad, Bd = zoh(np.stack([m[0] for m in mats]), np.stack([m[1] for m in mats]), base)
    Ad, Bd = np.ascontiguousarray(Ad), np.ascontiguousarray(Bd)
    x50 = np.array([p.x50 for p in pats])
    gam = np.array([p.gamma for p in pats])
    e0 = np.array([p.e0 for p in pats])
    emax = np.array([p.emax for p in pats])
    unit = bool(np.all(e0 == 0.0) and np.all(emax == 1.0))
    u_max = lane_u_max(scenario, np.array([p.u_max for p in pats])[pat])
    u_ind = scenario.induction_frac * u_max
    groups = build_controllers(lane_column(lanes, "design"), timing.Tu, timing.Ty, lane_column(lanes, "V"),
                               u_max, basis, "steady")
    z_noise = patient_noise(pats, plan, seed)
    nscale = lane_noise_sd(lanes, timing, scenario)
    jumps = sorted(plan.state_jumps().items())
    jstep = np.array([k for k, _ in jumps], dtype=np.int64)
    jfac = np.array([f for _, f in jumps], dtype=float)
    ysp = np.ascontiguousarray(plan.y_sp, dtype=float)
    induction = np.ascontiguousarray(plan.induction)
    # rows of the trace arrays: kept lanes get their own, the others none (rowmap -1)
    stored = traced_lanes(traces, n)
    rowmap = np.full(n, -1, dtype=np.int64)
    rowmap[stored] = np.arange(stored.size)
    want_yt = traces is True or scenario.metric_signal == "true"
    nrow = stored.size
    Y = np.empty((nrow, T))
    U = np.empty((nrow, T))
    YT = np.empty((nrow, T)) if want_yt else np.empty((0, T))
    # metrics in the kernel: the window must be the closed-loop suffix k0.. (as every plan has)
    w = ~plan.induction
    k0 = plan.first_closed
    fused = want_metrics and fused_metrics(plan)
    th = plan.t[k0:] / 60.0
    thc = th - th.mean() if fused else np.zeros(0)
    M = np.empty((n, len(METRICS)) if fused else (0, len(METRICS)))
    setting = KernelSetting(timing.Tu, ysp)
    (BM, bplan), bnames = _bench_args(plan, scenario, bench, n)
    common = (Ad, Bd, x50, gam, e0, emax, unit, z_noise)
    sim_s = sim_c = 0.0
    for gi, (ctrl, sl) in enumerate(groups):
        idx = np.arange(n)[sl]
        Mg = M[sl] if isinstance(sl, slice) or not fused else np.empty((idx.size, len(METRICS)))
        head = (pat[idx], *common, nscale[idx], dfac, jstep, jfac, ysp, induction, plan.first_closed,
                plan.steps_per_tick, plan.steps_per_sample, plan.n_steps, ctrl.u_max, u_ind[idx])
        kern = lanes[int(idx[0])].design.spec.kernel  # the family's StudyKernel (one per family)
        fam = kern.arguments(ctrl, setting)
        fn, name = _kernel.LOOPS[kern.loop], f"{kern.loop}_kernel"
        BMg = BM[sl] if isinstance(sl, slice) or not BM.shape[0] else np.empty((idx.size, BM.shape[1]))
        tail = (Y, U, YT, want_yt, rowmap[idx], Mg, k0, thc, scenario.metric_signal == "true", BMg, bplan)
        warm = list(head)
        warm[_N_STEPS_ARG] = 0  # same types, no steps: compile or load the cache outside the timing
        _kernel.timed_call(name, fn, *warm, *fam, *tail)
        t1, c1 = _time.perf_counter(), _time.thread_time()
        fn(*head, *fam, *tail)
        sim_s, sim_c = sim_s + _time.perf_counter() - t1, sim_c + _time.thread_time() - c1
        if fused and not isinstance(sl, slice):
            M[idx] = Mg
        if BM.shape[0] and not isinstance(sl, slice):
            BM[idx] = BMg
        if progress is not None:
            progress((gi + 1) / len(groups))
    if fused:
        metrics = {k: M[:, i].copy() for i, k in enumerate(METRICS)}
    elif not want_metrics:
        metrics = {}
    else:
        if stored.size < n:
            raise ValueError("this scenario's metric window is not the closed-loop suffix; keep all traces")
        ysig = Y if scenario.metric_signal == "measured" else YT
        metrics = lane_metrics(plan.t, ysig, plan.y_sp, U, w)
    S = slice(0, stored.size)
    return LaneResults(lanes, timing, plan, metrics, Y[S].T if stored.size else None,
                       YT[S].T if (want_yt and traces is True) else None, U[S].T if stored.size else None, None,
                       sim_s, sim_c, stored=None if traces is True else stored,
                       bench={k: BM[:, i].copy() for i, k in enumerate(bnames)})
