"""Run a grid of (design x T_u x V) over a cohort and tabulate the results."""

from __future__ import annotations

import csv
import dataclasses
import logging
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from ..control.design import ControllerDesign, DesignBasis
from ..model import NOMINAL, Patient
from ..scenario import Scenario
from ..session import SessionPlan, Timing
from .chunks import (CHUNK_LANES, KEEP_PATIENTS, KERNEL_CHUNK_LANES, ChunkResult, GroupAssembler, LaneGrid,
                     available_memory, estimate_bytes, keep_patients, plan_chunks, run_chunk)
from .engine import Lane, LaneResults, default_engine, fused_metrics, has_kernel, needs_reference_engine, run_lanes
from . import surface as _surface
from .atomic import atomic_path
from .sessions_out import Block
from .plots import averaging_step

log = logging.getLogger(__name__)

SESSION_COLUMNS = ["controller", "rho", "KI", "Tu_s", "V", "patient", "inacc", "bias", "uavg",
                   "mdpe", "mdape", "wobble", "divergence", "time_in_band"]
TABLE_COLUMNS = ["controller", "rho", "KI", "Tu_s", "V", "inacc_med", "inacc_min", "inacc_max",
                 "bias_med", "bias_min", "bias_max", "uavg_med", "uavg_min", "uavg_max"]


@dataclasses.dataclass
class StudyResult:
    groups: list[LaneResults]  # one per T_u
    sim_seconds: float
    patient_steps: int
    sim_cpu_seconds: float = 0.0
    memory_estimate: int = 0  # bytes, check_memory's estimate of the peak
    sessions_path: Path | None = None  # where the sessions were written as the chunks finished (run_study sessions=)
    _rows: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)  # table_rows, made once

    def designs(self) -> list[ControllerDesign]:
        """The study's designs, each once, in grid order."""
        out: dict = {}
        for g in self.groups:
            for d in (g.lanes.designs if isinstance(g.lanes, LaneGrid) else (ln.design for ln in g.lanes)):
                out.setdefault(design_key(d), d)
        return list(out.values())

    def patient_models(self) -> list:
        """The patients' models (ModelSpec), each once."""
        out: dict = {}
        for g in self.groups:
            for p in (g.lanes.patients if isinstance(g.lanes, LaneGrid) else (ln.patient for ln in g.lanes)):
                out.setdefault(p.model, None)
        return list(out)

    def _model_column(self) -> bool:
        """A "model" column when a patient model other than the paper's is in the study (the paper's
        outputs stay byte-identical)."""
        return any(not m.is_paper for m in self.patient_models())

    def session_columns(self) -> list[str]:
        """SESSION_COLUMNS, and "design" (the design's label) when a design's parameters are not rho / KI,
        and "model" (the patient model's label) when it is not the paper's."""
        return session_columns(self.designs(), self.patient_models())

    def session_rows(self) -> Iterator[dict]:
        """One row per session (lazily: a 10^6-lane study is not held as dicts)."""
        mcol = self._model_column()
        for g in self.groups:
            cols = {k: np.asarray(g.metrics[k]) for k in SESSION_COLUMNS[6:]}
            for i, ln in enumerate(g.lanes):
                yield {**config_cells(ln.design, g.timing.Tu_s, ln.V), "patient": ln.patient.id,
                       **{k: float(v[i]) for k, v in cols.items()},
                       **({"model": ln.patient.model.label} if mcol else {})}

    def session_blocks(self) -> Iterator[list[Block]]:
        """session_rows as SessionWriter blocks, one list per T_u group (for a study run without a writer)."""
        mcol = self._model_column()
        for g in self.groups:
            if isinstance(g.lanes, LaneGrid):
                P = len(g.lanes.patients)
                yield config_blocks(g.lanes.configs, g.lanes.patients, g.timing.Tu_s,
                                    {k: np.asarray(v).reshape(-1, P) for k, v in g.metrics.items()}, mcol)
            else:
                yield [Block(config_cells(ln.design, g.timing.Tu_s, ln.V), [ln.patient.id],
                             [ln.patient.model.label] if mcol else None,
                             {k: np.asarray(g.metrics[k])[i:i + 1] for k in SESSION_COLUMNS[6:]})
                       for i, ln in enumerate(g.lanes)]

    def table_rows(self, include_nominal: bool = False) -> list[dict]:
        """Median (min, max) over the cohort per configuration (nominal excluded, as in the paper); computed once
        (0.6 s at 10^6 sessions), a fresh copy of each row every call."""
        if include_nominal not in self._rows:
            self._rows[include_nominal] = self._table_rows(include_nominal)
        return [dict(r) for r in self._rows[include_nominal]]

    def _table_rows(self, include_nominal: bool) -> list[dict]:
        sel: dict = {}
        for g in self.groups:
            if isinstance(g.lanes, LaneGrid):
                P = len(g.lanes.patients)
                coh = np.array([include_nominal or p.id != NOMINAL.id for p in g.lanes.patients])
                models = [p.model for p in g.lanes.patients]
                # one row per patient model (the paper's study: one); the patients of each, found once per group
                rows_of = {m: np.flatnonzero(coh & np.array([pm == m for pm in models])) for m in dict.fromkeys(models)}
                for c, (d, V) in enumerate(g.lanes.configs):
                    for m, own in rows_of.items():
                        idx = own + c * P
                        if idx.size:
                            sel.setdefault(_table_key(d, g.timing.Tu_s, V, m), []).append((g, d, idx))
            else:
                per: dict = {}
                for i, ln in enumerate(g.lanes):
                    if include_nominal or ln.patient.id != NOMINAL.id:
                        per.setdefault(_table_key(ln.design, g.timing.Tu_s, ln.V, ln.patient.model),
                                       (ln.design, []))[1].append(i)
                for key, (d, idx) in per.items():
                    sel.setdefault(key, []).append((g, d, np.array(idx)))
        out = []
        mcol = self._model_column()
        for (_, Tu_s, V, model), parts in sel.items():
            d = parts[0][1]
            row = {"controller": d.kind, "rho": d.rho if d.rho is not None else "", "KI": d.KI if d.KI else "",
                   "Tu_s": Tu_s, "V": V}
            for m in ("inacc", "bias", "uavg"):
                v = np.concatenate([np.asarray(g.metrics[m])[idx] for g, _, idx in parts])
                row[f"{m}_med"], row[f"{m}_min"], row[f"{m}_max"] = float(np.median(v)), float(v.min()), float(v.max())
            out.append(row | _design_cell(d) | ({"model": model.label} if mcol else {}))
        return out


def design_key(d: ControllerDesign) -> tuple:
    """A design's identity: its kind and its Params (a frozen dataclass), whatever the kind's parameters."""
    return (d.kind, d.params)


def needs_design_column(d: ControllerDesign) -> bool:
    """True if the rho / KI columns do not tell this design from another of its kind: a parameter other than
    rho / KI away from its default (a plug-in kind's Params, a PID with given gains).  A kind's default
    design has no design cell (blank when the column exists)."""
    return any(f.name not in ("rho", "KI") and getattr(d.params, f.name) != f.default
               for f in dataclasses.fields(d.params))


def table_columns(rows: list[dict]) -> list[str]:
    """TABLE_COLUMNS, and "design" (the design's label) when a row's design has parameters other than rho / KI,
    and "model" when a patient model other than the paper's is in the study."""
    return (TABLE_COLUMNS + (["design"] if any("design" in r for r in rows) else [])
            + (["model"] if any("model" in r for r in rows) else []))


def _design_cell(d: ControllerDesign) -> dict:
    return {"design": d.label} if needs_design_column(d) else {}


def session_columns(designs: list[ControllerDesign], models: list) -> list[str]:
    """The sessions' columns for a study of these designs and patient models (ModelSpec)."""
    return (SESSION_COLUMNS + (["design"] if any(needs_design_column(d) for d in designs) else [])
            + (["model"] if any(not m.is_paper for m in models) else []))


def config_cells(d: ControllerDesign, Tu_s: float, V: float) -> dict:
    """The cells a configuration's sessions share: controller, rho, KI ("" when the design has none),
    Tu_s, V and, when needed, design."""
    return {"controller": d.kind, "rho": d.rho if d.rho is not None else "", "KI": d.KI if d.KI else "",
            "Tu_s": Tu_s, "V": V, **_design_cell(d)}


def config_blocks(configs: list[tuple[ControllerDesign, float]], patients: list[Patient], Tu_s: float,
                  metrics: dict, model_column: bool) -> list[Block]:
    """The sessions of `patients` under each (design, V) of `configs` (metrics {name: (configs, patients)})."""
    ids = [p.id for p in patients]
    models = [p.model.label for p in patients] if model_column else None
    return [Block(config_cells(d, Tu_s, V), ids, models, {k: metrics[k][ci] for k in SESSION_COLUMNS[6:]})
            for ci, (d, V) in enumerate(configs)]


def _table_key(d: ControllerDesign, Tu_s: float, V: float, model=None) -> tuple:
    return (design_key(d), Tu_s, V, model)


def run_study(patients: list[Patient], designs: list[ControllerDesign], Tus_s: list[float], Vs: list[float],
              scenario: Scenario, seed: int = 0, basis: DesignBasis | None = None, Ty_s: float | None = None,
              traces: bool = False, progress=None, engine: str | None = None, chunk_lanes: int | None = None,
              keep: int = KEEP_PATIENTS, scheduler=None, memory_limit: int | None = None,
              estimator: str = "steady", sessions=None) -> StudyResult:
    """All (design, T_u, V, patient) sessions.

    traces=False (flat memory, study/chunks.py): patients run in chunks of about `chunk_lanes`
    lanes (default: KERNEL_CHUNK_LANES when the compiled kernel fuses the metrics, else CHUNK_LANES);
    only metrics and the figures' summaries (bands and sample over `keep` patients) are kept.  traces=True: each T_u group in one piece with every trace kept (LaneResults.y, .u).
    scheduler: a study.cluster scheduler (chunks as dask tasks), else this process.
    A run that would not fit in memory_limit bytes (default: 80 % of the available memory) is
    refused up front with ValueError.  progress(fraction_done, label) is called during the run.
    estimator: the LQG/ILQG estimator ("steady", the paper's, or "ekf" / "ukf" on the numpy engine).
    sessions: a sessions_out.SessionWriter (columns: session_columns) given each chunk's sessions as it
    finishes (StudyResult.sessions_path is then its file; the caller closes it).
    """
    if estimator != "steady":
        if engine == "numba":
            raise ValueError(f"--engine numba runs only the paper's steady-state estimator (--estimator steady), "
                             f"not {estimator!r}; use --engine numpy (the default for that estimator)")
        engine = "numpy"
    if engine is None and any(d.spec.kernel is None for d in designs):
        engine = "numpy"  # a controller kind without a compiled kernel runs on the reference engine
    if engine is None and needs_reference_engine(scenario, {p.model for p in patients}):
        engine = "numpy"  # a stimulation profile or a monitor model on a model without a compiled kernel
    no_kernel = sorted({p.model.label for p in patients if not has_kernel(p.model)})
    if no_kernel and engine != "numpy":
        log.info("patient model %s has no compiled kernel: the study runs on the numpy engine", ", ".join(no_kernel))
        engine = "numpy"
    engine = engine or default_engine()
    configs = [(d, V) for d in designs for V in Vs]
    timings = [Timing(Tu, Ty_s, Vs[0]) for Tu in Tus_s]
    plans = [SessionPlan(scenario, t) for t in timings]
    steps_dec = [averaging_step(p.n_ticks, t.Tu_s) for p, t in zip(plans, timings)]
    kept = keep_patients(patients, keep)
    # compact chunks: the paper's kernel with its fused metrics keeps no lane's trace but the kept patients'
    compact = (engine == "numba" and not traces and not _surface.wanted(patients, scenario)
               and all(fused_metrics(p) for p in plans))
    if chunk_lanes is None:
        chunk_lanes = KERNEL_CHUNK_LANES if compact else CHUNK_LANES
    need = check_memory(len(configs), len(patients), plans, steps_dec, kept.size, chunk_lanes, traces, memory_limit,
                        compact)
    sim = cpu = 0.0
    steps = sum(p.n_ticks for p in plans) * len(configs) * len(patients)
    mcol = any(not m.is_paper for m in dict.fromkeys(p.model for p in patients))
    groups = []
    if traces:
        total = len(Tus_s)
        for gi, (Tu, timing) in enumerate(zip(Tus_s, timings)):
            lanes = [Lane(p, d, V) for d, V in configs for p in patients]
            cb = None if progress is None else (lambda f, gi=gi, Tu=Tu: progress((gi + f) / total, f"T_u = {Tu:g} s"))
            r = run_lanes(lanes, scenario, timing, seed, basis, traces=True, progress=cb, engine=engine,
                          estimator=estimator)
            groups.append(r)
            sim += r.sim_seconds
            cpu += r.sim_cpu_seconds
            if sessions is not None:
                sessions.add(gi, config_blocks(configs, patients, timing.Tu_s,
                                               {k: np.asarray(v).reshape(len(configs), -1) for k, v in r.metrics.items()},
                                               mcol))
    else:
        tasks = []
        for gi, timing in enumerate(timings):
            for s, e in plan_chunks(len(configs), len(patients), chunk_lanes):
                tasks.append((gi, s, patients[s:e], configs, scenario, timing, seed, basis, engine, kept,
                              steps_dec[gi], estimator))
        grid = LaneGrid(designs, Vs, patients)
        done = [GroupAssembler(grid, timing, plan, kept, st) for timing, plan, st in zip(timings, plans, steps_dec)]
        order = {(t[0], t[1]): i for i, t in enumerate(tasks)}

        def collect(c: ChunkResult, n_done: int):
            done[c.gi].add(c)  # copied into the group's arrays: the chunk is not kept
            if sessions is not None:
                b = next(iter(c.metrics.values())).shape[1]
                sessions.add(order[c.gi, c.start], config_blocks(configs, patients[c.start:c.start + b],
                                                                  timings[c.gi].Tu_s, c.metrics, mcol))
            if progress is not None:
                progress(n_done / len(tasks), f"chunk {n_done}/{len(tasks)}")

        if scheduler is None:
            for i, t in enumerate(tasks):
                collect(run_chunk(*t), i + 1)
        else:
            scheduler.run(run_chunk, tasks, collect)
        for a in done:
            g = a.result()
            groups.append(g)
            sim += g.sim_seconds
            cpu += g.sim_cpu_seconds
    if progress is not None:
        progress(1.0, "done")
    return StudyResult(groups, sim, steps, cpu, need, None if sessions is None else sessions.path)


def check_memory(n_configs: int, n_patients: int, plans: list[SessionPlan], steps_dec: list[int], n_kept: int,
                 chunk_lanes: int, traces: bool, memory_limit: int | None = None, compact: bool = False) -> int:
    """Estimated peak bytes of a study; ValueError (with the estimate) if it exceeds the limit.  compact: the
    chunks keep no lane's trace but the kept patients' (estimate_bytes)."""
    chunk_patients = max(1, chunk_lanes // max(1, n_configs))
    parts = [estimate_bytes(n_configs, n_patients, p.n_ticks, p.n_samples, chunk_patients, n_kept,
                            p.n_ticks // s, traces, compact) for p, s in zip(plans, steps_dec)]
    need = max(p["chunk"] for p in parts) + sum(p["metrics"] + p["kept"] for p in parts) + (200 << 20)
    limit = memory_limit if memory_limit is not None else int(0.8 * available_memory())
    if need > limit:
        gib = 1 << 30
        how = ("keep fewer traces (no --traces) or fewer patients" if traces else
               "fewer patients or configurations per run (the metric arrays grow with the lanes)")
        layout = "all traces kept" if traces else f"chunks of {n_configs * chunk_patients} lanes"
        raise ValueError(f"this study needs about {need / gib:.1f} GiB of memory ({n_configs} configurations x "
                         f"{n_patients} patients x {len(plans)} T_u; {layout}), {limit / gib:.1f} GiB may be "
                         f"used (--max-memory; default 80 % of the memory available now): {how}")
    return need


def write_csv(path: Path, rows: Iterable[dict], columns: list[str]) -> None:
    """rows as CSV, written atomically (claddaemon.study.atomic)."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
