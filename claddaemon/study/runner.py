"""Run a grid of (design x T_u x V) over a cohort and tabulate the results."""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path

import numpy as np

from ..control.design import ControllerDesign, DesignBasis
from ..model import NOMINAL, Patient
from ..scenario import Scenario
from ..session import Timing
from .engine import Lane, LaneResults, run_lanes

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

    def session_rows(self) -> list[dict]:
        rows = []
        for g in self.groups:
            for i, ln in enumerate(g.lanes):
                d = ln.design
                rows.append({
                    "controller": d.kind, "rho": d.rho if d.rho is not None else "", "KI": d.KI if d.kind == "ilqg" else "",
                    "Tu_s": g.timing.Tu_s, "V": ln.V, "patient": ln.patient.id,
                    **{k: float(g.metrics[k][i]) for k in SESSION_COLUMNS[6:]},
                })
        return rows

    def table_rows(self, include_nominal: bool = False) -> list[dict]:
        """Median (min, max) over the cohort per configuration (nominal excluded, as in the paper)."""
        rows = self.session_rows()
        out = []
        keys = []
        for r in rows:
            key = (r["controller"], r["rho"], r["KI"], r["Tu_s"], r["V"])
            if key not in keys:
                keys.append(key)
        for key in keys:
            sel = [r for r in rows if (r["controller"], r["rho"], r["KI"], r["Tu_s"], r["V"]) == key
                   and (include_nominal or r["patient"] != NOMINAL.id)]
            row = dict(zip(TABLE_COLUMNS[:5], key))
            for m in ("inacc", "bias", "uavg"):
                v = np.array([r[m] for r in sel])
                row[f"{m}_med"], row[f"{m}_min"], row[f"{m}_max"] = float(np.median(v)), float(v.min()), float(v.max())
            out.append(row)
        return out


def run_study(patients: list[Patient], designs: list[ControllerDesign], Tus_s: list[float], Vs: list[float],
              scenario: Scenario, seed: int = 0, basis: DesignBasis | None = None, Ty_s: float | None = None,
              traces: bool = True, progress=None, engine: str | None = None) -> StudyResult:
    """All (design, T_u, V, patient) sessions; lanes of one T_u run together.

    progress(fraction_done, label) is called during the run; engine: see engine.run_lanes.
    """
    groups = []
    sim = cpu = 0.0
    steps = 0
    total = len(Tus_s)
    for gi, Tu in enumerate(Tus_s):
        lanes = [Lane(p, d, V) for d in designs for V in Vs for p in patients]
        cb = None if progress is None else (lambda f, gi=gi, Tu=Tu: progress((gi + f) / total, f"T_u = {Tu:g} s"))
        r = run_lanes(lanes, scenario, Timing(Tu, Ty_s, Vs[0]), seed, basis, traces=traces, progress=cb, engine=engine)
        groups.append(r)
        sim += r.sim_seconds
        cpu += r.sim_cpu_seconds
        steps += r.patient_steps
    if progress is not None:
        progress(1.0, "done")
    return StudyResult(groups, sim, steps, cpu)


def write_csv(path: Path, rows: list[dict], columns: list[str]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
