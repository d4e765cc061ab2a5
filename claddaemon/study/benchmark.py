"""The CLAD benchmark: registered designs x a virtual population through one stimulation profile.

`run_benchmark` simulates the lanes (design x patient) in chunks on the study engine
(engine.run_lanes, the daemon's controllers), keeps every lane's benchmark metrics
(metrics.benchmark_metrics, docs/benchmark.md) and the traces of the first `keep` patients for
the figures, and `write_benchmark` writes benchmark.csv (per design: mean, SD, median, IQR of
each metric), sessions.csv (per patient and design), benchmark.md (our rows beside the
third-party ones) and the figures (study/benchmark_plots.py).
"""

from __future__ import annotations

import csv
import dataclasses
import math
import time
from pathlib import Path

import numpy as np

from ..control.design import ControllerDesign, DesignBasis
from ..metrics import BENCH_METRICS, INDUCTION_WINDOW_MIN, benchmark_metrics
from ..model import Patient, pd_model
from ..scenario import Scenario
from ..session import SessionPlan, Timing
from .engine import LaneGrid, default_engine, needs_reference_engine, run_lanes

STAT_COLUMNS = ("mean", "sd", "median", "q25", "q75", "min", "max", "n_nan")

# Published third-party rows: TIVA_Drug_Control (Aubouin-Pairault et al.), induction with
# propofol-remifentanil on PAS (0.0.x) populations of n = 500, from Results_data/
# result_table_PID_n=500 and result_table_MPC_lin_n=500 (github:BobAubouin/TIVA_Drug_Control at
# 215d888 and 035e590): mean, SD, min, max.
THIRD_PARTY = {
    "TIVA_Drug_Control PID (n = 500)": {
        "TT_min": (1.58, 0.48, 0.55, 4.45), "BIS_NADIR": (46.01, 5.11, 24.11, 51.33),
        "ST10_min": (2.48, 1.79, 0.97, 9.77), "ST20_min": (1.72, 1.09, 0.77, 8.18), "US": (1.57, 3.69, 0.0, 20.89)},
    "TIVA_Drug_Control linear MPC (n = 500)": {
        "TT_min": (1.19, 0.40, 0.5, 2.77), "BIS_NADIR": (44.47, 3.43, 16.0, 50.04),
        "ST10_min": (2.22, 1.37, 0.73, 9.43), "ST20_min": (1.13, 0.52, 0.57, 5.5), "US": (1.47, 2.69, 0.0, 29.0)},
}


@dataclasses.dataclass
class BenchmarkResult:
    designs: list[ControllerDesign]
    patients: list[Patient]
    scenario: Scenario
    timing: Timing
    falling: bool
    metrics: dict[str, np.ndarray]  # name -> (designs, patients)
    t: np.ndarray  # tick times of the kept traces (min)
    y_sp: np.ndarray
    Y: np.ndarray  # (designs, kept, ticks) the metric signal of the first `keep` patients
    U: np.ndarray  # (designs, kept, ticks) applied rate (mg/min)
    sim_seconds: float
    wall_seconds: float
    engine: str
    sim_cpu_seconds: float = 0.0  # the simulation's CPU time on this thread (robust on a loaded machine)
    cpu_seconds: float = 0.0  # the whole run's (simulation + metrics) CPU time on this thread
    # the study's session metrics of the same lanes (metrics.METRICS over the plan's metric window) {name:
    # (designs, patients)}: what `claddaemon tune` pools with the benchmark's
    study_metrics: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)

    @property
    def patient_steps(self) -> int:
        return len(self.designs) * len(self.patients) * self.t.size

    def metric_names(self) -> list[str]:
        return [k for k in BENCH_METRICS if k in self.metrics] + sorted(k for k in self.metrics if k not in BENCH_METRICS)


#: lanes per chunk (design x patient): the traces of one chunk are in memory at a time (3 x 8 B x ticks per
#: lane).  10 000 patients x 3 designs x 60 min (BIS, surface kernel, taskset -c 1, load 15-16): 30 000 lanes
#: 5.95 s CPU, 1.03 GB max RSS; 12 000: 5.11 s, 0.66 GB; 6000: 4.95 s, 0.46 GB; 3000: 4.91 s, 0.34 GB
BENCH_CHUNK_LANES = 3000


def marker_falls(p: Patient) -> bool:
    """True if the patient's marker falls as the drug acts (BIS), from its PD's direction when the
    model library gives one, else from the sigmoid's sign (emax < 0 falls; the paper's 0-1 marker rises)."""
    try:  # the model library (issue 21) names each PD's direction (by the model's name: no per-patient model)
        return pd_model(p.model.pd).direction < 0
    except Exception:  # noqa: BLE001 - no library, or a Patient without a model: the sigmoid's sign
        return float(p.emax) < 0


def run_benchmark(patients: list[Patient], designs: list[ControllerDesign], scenario: Scenario, timing: Timing,
                  seed: int = 0, basis: DesignBasis | None = None, engine: str | None = None,
                  chunk_lanes: int = BENCH_CHUNK_LANES, keep: int = 200, induction_end_min: float = INDUCTION_WINDOW_MIN,
                  progress=None, study_metrics: bool = False, bench_metrics: str = "auto") -> BenchmarkResult:
    """Every (design, patient) session; metrics of every lane, traces of the first `keep` patients.

    The metric signal is scenario.metric_signal ("measured": what the controller saw, through the
    monitor model; "true": the patient's marker with the stimulus).  progress(fraction, label).
    study_metrics: also the study's session metrics (metrics.METRICS) of every lane (`claddaemon tune`).
    bench_metrics: "auto" (on the numba engine fused in the compiled loops, study/kernel_bench.py, else from the
    traces), "numpy" (from the traces by metrics.benchmark_metrics, the reference) or "none" (no benchmark metrics:
    the simulation alone, benchmarks/bench_benchmark.py).
    """
    if bench_metrics not in ("auto", "numpy", "none"):
        raise ValueError(f"bench_metrics must be auto, numpy or none, not {bench_metrics!r}")
    if not designs or not patients:
        raise ValueError("a benchmark needs at least one design and one patient")
    falls = {marker_falls(p) for p in patients}
    if len(falls) != 1:
        raise ValueError("the population mixes rising and falling markers (different PD models)")
    falling = falls.pop()
    plan = SessionPlan(scenario, timing)
    T = plan.n_ticks
    windows = scenario.stimulus_windows()
    D, P = len(designs), len(patients)
    per = max(1, chunk_lanes // D)
    nk = min(keep, P)
    Y = np.empty((D, nk, T))
    U = np.empty((D, nk, T))
    metrics: dict[str, np.ndarray] = {}
    paper_metrics: dict[str, np.ndarray] = {}
    sim = sim_cpu = 0.0
    t0, c0 = time.perf_counter(), time.thread_time()
    used = engine or ("numpy" if needs_reference_engine(scenario, {p.model for p in patients})
                      or any(not d.spec.kernel for d in designs)
                      else default_engine())
    fused = bench_metrics == "auto" and used == "numba"
    lean = used == "numba" and bench_metrics != "numpy" and not study_metrics  # no metrics from the traces
    spec = (induction_end_min, falling, windows, scenario.induction_min)  # benchmark_metrics' windows
    for s in range(0, P, per):
        chunk = patients[s:s + per]
        n = len(chunk)
        lanes = LaneGrid(designs, [timing.V], chunk)  # design-major, as the metrics' reshape (D, n) reads them
        kept = max(0, min(nk, s + n) - s)  # the chunk's patients whose traces are kept, first in it
        traces = True  # the numpy metrics need every lane's trace; else only the kept lanes' are copied out
        if lean and (scenario.metric_signal == "measured" or not kept):
            traces = np.array([i * n + j for i in range(D) for j in range(kept)], dtype=np.int64)
        # the session metrics of the paper are not the benchmark's: computed only when asked (tune pools them)
        r = run_lanes(lanes, scenario, timing, seed, basis, traces=traces, engine=used, metrics=study_metrics,
                      bench=spec if fused else None)
        sim += r.sim_seconds
        sim_cpu += r.sim_cpu_seconds
        m = r.bench if fused else {}
        if kept or traces is True:
            ysig = r.y if scenario.metric_signal == "measured" else r.y_true
            yl = np.ascontiguousarray(ysig.T)  # (lanes, ticks): every lane's, or (traces) the kept ones'
            ul = np.ascontiguousarray(r.u.T)
            if not fused and bench_metrics != "none":
                m = benchmark_metrics(plan.t, yl, plan.y_sp, ul, *spec)
            nl = yl.shape[0] // D
            Y[:, s:s + kept] = yl.reshape(D, nl, T)[:, :kept]
            U[:, s:s + kept] = ul.reshape(D, nl, T)[:, :kept]
        for k, v in m.items():
            metrics.setdefault(k, np.empty((D, P)))[:, s:s + n] = v.reshape(D, n)
        for k, v in r.metrics.items():
            paper_metrics.setdefault(k, np.empty((D, P)))[:, s:s + n] = np.asarray(v).reshape(D, n)
        if progress is not None:
            progress(min(P, s + per) / P, f"patients {min(P, s + per)}/{P}")
    return BenchmarkResult(list(designs), list(patients), scenario, timing, falling, metrics, plan.t.copy(),
                           plan.y_sp.copy(), Y, U, sim, time.perf_counter() - t0, used, sim_cpu,
                           time.thread_time() - c0, paper_metrics)


def design_names(designs: list[ControllerDesign]) -> list[str]:
    """A unique name per design: its label, with its position when two labels coincide."""
    labels = [d.label for d in designs]
    return [lab if labels.count(lab) == 1 else f"{lab} #{i + 1}" for i, lab in enumerate(labels)]


def stats(v: np.ndarray) -> dict[str, float]:
    """mean, SD (population, as numpy/PAS tables), median, IQR, min, max over the finite values; n_nan."""
    f = v[np.isfinite(v)]
    n_nan = int(v.size - f.size)
    if not f.size:
        return {k: math.nan for k in STAT_COLUMNS[:-1]} | {"n_nan": n_nan}
    q25, med, q75 = np.percentile(f, [25, 50, 75])
    return {"mean": float(f.mean()), "sd": float(f.std()), "median": float(med), "q25": float(q25),
            "q75": float(q75), "min": float(f.min()), "max": float(f.max()), "n_nan": n_nan}


def benchmark_rows(res: BenchmarkResult) -> list[dict]:
    """benchmark.csv: one row per design, `<metric>_<stat>` columns."""
    out = []
    for i, (d, name) in enumerate(zip(res.designs, design_names(res.designs))):
        row = {"design": name, "controller": d.kind, "n": len(res.patients)}
        for k in res.metric_names():
            for sk, sv in stats(res.metrics[k][i]).items():
                row[f"{k}_{sk}"] = sv
        out.append(row)
    return out


def _fmt(v) -> str:
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return str(v)


def write_benchmark(res: BenchmarkResult, out: Path, figures: bool = True, extra_rows: dict | None = None,
                    setup: str = "", progress=None) -> dict[str, Path]:
    """Write benchmark.csv, sessions.csv, benchmark.md and (figures) fig_bands, fig_metrics."""
    out = Path(out)
    paths = {}
    if progress is not None:
        progress.stage("writing outputs", 3 + (2 if figures else 0))

    def done(name):
        if progress is not None:
            progress.step(name)

    rows = benchmark_rows(res)
    paths["benchmark.csv"] = _write_csv(out / "benchmark.csv", rows, list(rows[0]))
    done("benchmark.csv")
    names = design_names(res.designs)
    mcols = res.metric_names()

    def sess():
        for i, name in enumerate(names):
            for j, p in enumerate(res.patients):
                yield {"design": name, "patient": p.id, **{k: float(res.metrics[k][i, j]) for k in mcols}}

    paths["sessions.csv"] = _write_csv(out / "sessions.csv", sess(), ["design", "patient", *mcols])
    done("sessions.csv")
    md = out / "benchmark.md"
    tmp = md.with_name(md.name + ".tmp")
    tmp.write_text(benchmark_md(res, rows, extra_rows or {}, setup))
    tmp.replace(md)
    paths["benchmark.md"] = md
    done("benchmark.md")
    if figures:
        from .benchmark_plots import band_figure, metric_figure

        paths |= band_figure(res, out)
        done("fig_bands")
        paths |= metric_figure(res, out)
        done("fig_metrics")
    if progress is not None:
        progress.close()
    return paths


def _write_csv(path: Path, rows, cols) -> Path:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(v) for k, v in r.items()})
    tmp.replace(path)
    return path


MD_METRICS = ("TT_min", "BIS_NADIR", "ST10_min", "ST20_min", "US", "MDAPE", "wobble", "GS", "time_in_band_pct")


def benchmark_md(res: BenchmarkResult, rows: list[dict], extra: dict, setup: str = "") -> str:
    """Our rows (mean +/- SD, [min, max]) beside the third-party rows, and how ours were made."""
    sc, tm = res.scenario, res.timing
    head = ["row"] + list(MD_METRICS)
    lines = [f"# CLAD benchmark: {len(res.designs)} design(s) x {len(res.patients)} patients", "",
             f"Scenario {sc.name!r}: {sc.duration_min:g} min, profile {sc.disturbance_profile or 'none'!r}, "
             f"monitor {sc.monitor!r}, metric signal {sc.metric_signal!r}; T_u {tm.Tu_s:g} s, T_y {tm.ty_s:g} s, "
             f"V {tm.V:g}; marker {'falling (BIS)' if res.falling else 'rising (the paper 0-1 marker)'}; "
             f"engine {res.engine}; {res.patient_steps} patient-steps simulated in {res.sim_seconds:.2f} s wall, "
             f"{res.sim_cpu_seconds:.2f} s CPU ({1e9 * res.sim_cpu_seconds / max(1, res.patient_steps):.1f} ns CPU "
             f"per patient-step; with the metrics {res.cpu_seconds:.2f} s CPU)."
             + (f" {setup}." if setup else ""), "",
             "Cells: mean +/- SD [min, max] over the patients (NaN-free values; a metric never reached, e.g. "
             "TT of a patient who never crosses the band, is left out and counted in benchmark.csv's n_nan). "
             "Induction metrics over the first 10 min, the others after them (docs/benchmark.md).", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [f"ours: {r['design']}"]
        for k in MD_METRICS:
            if f"{k}_mean" not in r or math.isnan(r[f"{k}_mean"]):
                cells.append("")
            else:
                cells.append(f"{r[f'{k}_mean']:.2f} +/- {r[f'{k}_sd']:.2f} [{r[f'{k}_min']:.2f}, {r[f'{k}_max']:.2f}]")
        lines.append("| " + " | ".join(cells) + " |")
    for name, m in {**THIRD_PARTY, **extra}.items():
        cells = [name]
        for k in MD_METRICS:
            v = m.get(k)
            cells.append("" if v is None else f"{v[0]:.2f} +/- {v[1]:.2f} [{v[2]:.2f}, {v[3]:.2f}]")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Third-party rows: TIVA_Drug_Control's published tables (Results_data/, PAS 0.0.x patients, "
              "Schnider + Minto + Bouillon, 10-min induction, no noise; PID at T_s 1 s, linear MPC at T_s 2 s); "
              "other rows as named. How far ours can be compared with them: docs/benchmark.md.", ""]
    if _tiva_protocol(res):
        lines += _z_lines(rows)
    return "\n".join(lines)


def _tiva_protocol(res: BenchmarkResult) -> bool:
    """The run has the TIVA induction protocol's shape (10 min, closed loop from t = 0, set point 50, no stimulus,
    no noise, the ideal monitor): only then is a z against the published TIVA rows meaningful."""
    sc = res.scenario
    return (abs(sc.duration_min - 10.0) < 1e-9 and sc.induction_min == 0.0 and not sc.disturbance_profile
            and not sc.disturbances and sc.monitor == "ideal" and res.timing.V == 0.0
            and all(abs(y - 50.0) < 1e-9 for _, y in sc.setpoints))


# our kinds written from TIVA_Drug_Control's controllers, and the published row each reproduces
TIVA_ROWS = {"pid-discrete": "TIVA_Drug_Control PID (n = 500)", "mpc-tiva": "TIVA_Drug_Control linear MPC (n = 500)"}
TIVA_N = 500


def _z_lines(rows: list[dict]) -> list[str]:
    """For our rows of a TIVA kind: z = |ours - published| / sqrt(SE_pub^2 + SE_ours^2) per induction metric,
    SE = SD / sqrt(n) (n = 500 published; ours the NaN-free count)."""
    out = []
    for r in rows:
        pub = THIRD_PARTY.get(TIVA_ROWS.get(str(r.get("controller", ""))), None)
        if pub is None:
            continue
        cells = []
        for k in ("TT_min", "BIS_NADIR", "ST10_min", "ST20_min", "US"):
            n = int(r.get("n", 0)) - int(r.get(f"{k}_n_nan", 0))
            if n < 2 or math.isnan(r.get(f"{k}_mean", math.nan)):
                cells.append(f"{k} -")
                continue
            se = math.hypot(pub[k][1] / math.sqrt(TIVA_N), r[f"{k}_sd"] / math.sqrt(n))
            cells.append(f"{k} {abs(r[f'{k}_mean'] - pub[k][0]) / se:.1f}")
        out.append(f"z of ours: {r['design']} against {TIVA_ROWS[r['controller']]}: " + ", ".join(cells) + ".")
    return out + ([""] if out else [])
