"""Host side of the surface loops (study/kernel_surface.py): the model library's patients, the
scenario's remifentanil, stimulation profile and monitor model as the loops' arrays, read from the
same definitions the numpy engine's Plant reads (model.patient_model: A, B, Ar, Br, the effect
state, PDModel.surface of pd_params; Scenario.profile, remifentanil_rate; monitor.MonitorModel,
shaped_noise).  engine._run_surface calls `simulate`.
"""

from __future__ import annotations

import time

import numpy as np

from ..control.kinds import KernelSetting
from ..model import patient_model, zoh
from ..model.library import pd_model
from ..model.pd import PDModel
from ..monitor import monitor_model, shaped_noise
from . import kernel as _kernel
from . import kernel_surface as _ks
from .kernel_bench import no_bench


LOOP_NAMES = frozenset(_ks.LOOPS)


def supports(spec) -> bool:
    """A ModelSpec the surface loops simulate: its PD has PDModel.surface (a marker delay too: bis-eleveld)."""
    return type(pd_model(spec.pd)).surface is not PDModel.surface


def wanted(patients, scenario) -> bool:
    """The surface loops, not the paper's kernel: a library model, a stimulation profile or a monitor model."""
    return (any(not p.model.is_paper for p in patients) or bool(scenario.disturbance_profile)
            or scenario.monitor != "ideal")


def _plant_arrays(pats, base: float):
    """(ADp, BDp, ADr, BDr, effect, SP, weights) of the distinct patients; ZOH over the base step (min)."""
    models = [patient_model(p) for p in pats]
    m0 = models[0]
    for m in models[1:]:
        if (m.n_states, m.remi is None, m.effect, m.pd.name) != (m0.n_states, m0.remi is None, m0.effect, m0.pd.name):
            raise ValueError(f"one study's lanes share one model structure: {m0.spec.label} and {m.spec.label}")
    sp = []
    for m in models:
        s = m.pd.surface(m.pd_params)
        if s is None:
            raise ValueError(f"PD {m.pd.name} has no compiled surface form (engine 'numpy')")
        sp.append([float(v) for v in s])
    ADp, BDp = zoh(np.stack([m.A for m in models]), np.stack([m.B for m in models]), base)
    if m0.remi is not None:
        ADr, BDr = zoh(np.stack([m.Ar for m in models]), np.stack([m.Br for m in models]), base)
    else:
        ADr, BDr = np.zeros((len(pats), 0, 0)), np.zeros((len(pats), 0))
    c = np.ascontiguousarray
    return (c(ADp), c(BDp), c(ADr), c(BDr), int(m0.effect), np.array(sp), np.array([float(p.weight) for p in pats]),
            m0.remi is not None, _delay_arrays(models, base))


def _delay_arrays(models, dt: float):
    """(DA1, DB1, DA2, DB2, m, delayed) for a delayed marker (model.Plant._advance_delayed): tau = m dt + delta,
    the ZOH over delta and over dt - delta per patient; empty arrays without a delay."""
    delay = np.array([m.delay for m in models])
    if not np.any(delay > 0):
        z2, z3 = np.zeros((len(models), 0)), np.zeros((len(models), 0, 0))
        return z3, z2, z3, z2, np.zeros(len(models), dtype=np.int64), False
    if models[0].pd.uses_remi or models[0].n_states != 4:
        raise ValueError(f"PD {models[0].pd.name}: the surface loops delay a 4-state propofol PK without remifentanil "
                         f"effect only (engine 'numpy')")
    mm = np.floor(delay / dt + 1e-12).astype(np.int64)
    delta = delay - mm * dt
    pa = [zoh(m.A, m.B, float(d)) for m, d in zip(models, delta)]
    pb = [zoh(m.A, m.B, float(dt - d)) for m, d in zip(models, delta)]
    c = np.ascontiguousarray
    return (c(np.stack([x[0] for x in pa])), c(np.stack([x[1] for x in pa])), c(np.stack([x[0] for x in pb])),
            c(np.stack([x[1] for x in pb])), mm, True)


def simulate(plan, pats, pat, z, nscale, u_max, u_ind, groups, designs, stored, want_yt, progress=None, bench=None):
    """Run every controller family's lanes; returns Y, U, YT (rows of `stored` lanes, ticks), wall and CPU s.
    bench: (BM (n, columns), kernel_bench.bench_plan): the lanes' benchmark metrics into BM (None: none).

    pat (n,) each lane's row of pats; z (patients, samples) standard-normal draws (engine.patient_noise);
    nscale (n,) the white noise's sd; u_max, u_ind (n,) mg/min; groups: control.design.build_controllers."""
    sc, tm = plan.scenario, plan.timing
    n, T = pat.size, plan.n_ticks
    base = plan.base_ms / 60000.0
    ADp, BDp, ADr, BDr, eff, SP, wgt, has_remi, delay = _plant_arrays(pats, base)
    ratio = float(sc.remifentanil_ratio)
    if ratio and not has_remi:
        raise ValueError("remifentanil_ratio needs a remifentanil PK model (--remi-pk)")
    remi_mode = 1 if ratio else (2 if has_remi else 0)
    rr = (np.array([sc.remifentanil_rate(plan.step_time(s)) for s in range(plan.n_steps)]) if remi_mode == 2
          else np.zeros(0))
    mon = monitor_model(sc.monitor)
    if mon.noise != "white":  # shaped noise: per patient, in the marker's units (nscale unused)
        z = np.ascontiguousarray(shaped_noise(mon, z, tm.ty_s, 0.0))
        nscale = np.ones(n)
    dly, win = mon.delay_samples(tm.ty_s), mon.window_samples(tm.ty_s)
    if dly + win <= 1:
        dly, win = 0, 1
    ts = np.array([plan.step_time(j * plan.steps_per_sample) for j in range(plan.n_samples)])
    dfac = np.array([plan.output_factor(t) for t in ts])
    prof = np.ascontiguousarray(sc.profile(ts), dtype=float)
    jumps = sorted(plan.state_jumps().items())
    jstep = np.array([k for k, _ in jumps], dtype=np.int64)
    jfac = np.array([f for _, f in jumps], dtype=float)
    ysp = np.ascontiguousarray(plan.y_sp, dtype=float)
    induction = np.ascontiguousarray(plan.induction)
    rowmap = np.full(n, -1, dtype=np.int64)
    rowmap[stored] = np.arange(stored.size)
    Y, U = np.empty((stored.size, T)), np.empty((stored.size, T))
    YT = np.empty((stored.size if want_yt else 0, T))
    setting = KernelSetting(tm.Tu, ysp)
    BM, bplan = bench if bench is not None else no_bench()
    sim_s = sim_c = 0.0
    for gi, (ctrl, sl) in enumerate(groups):
        idx = np.arange(n)[sl]
        kern = designs[int(idx[0])].spec.kernel
        fam = kern.arguments(ctrl, setting)
        if kern.loop == "lqg" and np.shape(fam[6]) != (4, 4):
            raise ValueError(f"the compiled LQG loop has a 4-state nominal model, not {np.shape(fam[6])[0]} (engine 'numpy')")
        fn = _ks.LOOPS.get(kern.loop)
        if fn is None:
            raise ValueError(f"controller kind {designs[int(idx[0])].kind}: its loop {kern.loop!r} has no surface "
                             f"twin (study.kernel_surface.LOOPS has {', '.join(_ks.LOOPS)}); use engine 'numpy'")
        head = [pat[idx], ADp, BDp, ADr, BDr, eff, eff, SP, *delay, remi_mode, ratio, rr, wgt, z, nscale[idx], dfac, prof,
                dly, win, jstep, jfac, ysp, induction, plan.first_closed, plan.steps_per_tick, plan.steps_per_sample,
                plan.n_steps, ctrl.u_max, u_ind[idx]]
        BMg = BM[sl] if isinstance(sl, slice) or not BM.shape[0] else np.empty((idx.size, BM.shape[1]))
        tail = (Y, U, YT, want_yt, rowmap[idx], BMg, bplan)
        warm = list(head)
        warm[_ks.N_STEPS_ARG] = 0  # same types, no steps: compile or load the cache outside the timing
        _kernel.timed_call(f"{kern.loop}_surface_kernel", fn, *warm, *fam, *tail)
        t1, c1 = time.perf_counter(), time.thread_time()
        fn(*head, *fam, *tail)
        sim_s, sim_c = sim_s + time.perf_counter() - t1, sim_c + time.thread_time() - c1
        if BM.shape[0] and not isinstance(sl, slice):
            BM[idx] = BMg
        if progress is not None:
            progress((gi + 1) / len(groups))
    return Y, U, YT, sim_s, sim_c
