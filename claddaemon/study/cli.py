"""`claddaemon study ...`: batch studies."""

from __future__ import annotations

import argparse
import dataclasses
import contextlib
import math
import sys
import tempfile
import textwrap
from pathlib import Path

from ..cohort import CohortError, load_cohort
from ..config import ConfigError
from ..control.design import (PAPER_DESIGNS, ControllerDesign, DesignBasis, check_model_scenario, controller_kind,
                              controller_kinds, model_basis)
from ..model import NOMINAL, ModelSpec
from ..scenario import PAPER, ScenarioError, load_scenario
from .paper import PAPER_TUS, PAPER_VS, paper_findings, write_outputs
from .chunks import CHUNK_LANES, KERNEL_CHUNK_LANES
from .engine import ENGINES, default_engine, has_kernel
from .progress import Progress
from .runner import run_study, session_columns
from .sessions_out import AUTO_PARQUET_SESSIONS, EXTRA_HINT, FORMATS, FormatError, SessionWriter, choose_format


def _spellings() -> str:
    """'pid | lqg:RHO | ilqg:RHO:KI': every registered kind's command-line spelling."""
    return " | ".join(controller_kind(k).spelling for k in controller_kinds())


def _design(text: str) -> ControllerDesign:
    """'pid', 'lqg:1e13', 'ilqg:1e13:10': a registered kind and its values (ControllerKind.parse)."""
    name, *values = text.split(":")
    try:
        kind = controller_kind(name)
        d = ControllerDesign(kind.name, kind.parse(values))
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: {e}; use {_spellings()}") from None
    if values and dataclasses.is_dataclass(d.params):  # some values given, the rest defaulted: say which
        rest = [(f.name, getattr(d.params, f.name)) for f in dataclasses.fields(d.params)][len(values):]
        rest = [(n, v) for n, v in rest if isinstance(v, (int, float)) and v]  # (0: the kind has none, e.g. LQG's KI)
        if rest:
            print(f"claddaemon study: --design {text}: not given, the default "
                  + ", ".join(f"{n} = {v:g}" for n, v in rest) + f" ({d.label})", file=sys.stderr)
    return d


def _config_design(path: str, a) -> ControllerDesign:
    """The design of a config file ([session] controller, [controller] keys); its design basis must be the study's."""
    from ..build import design_from_config
    from ..config import load_config

    cfg = load_config(path)
    for key, flag in (("q_reading", "--q-reading"), ("kf_input", "--kf-input")):
        mine, theirs = getattr(a, key), getattr(cfg.controller, key)
        if mine != theirs:
            raise ConfigError(f"{path}: [controller] {key} = {theirs!r}, but the study runs {flag} {mine}; "
                              f"every design of a study shares one basis (give {flag} {theirs})")
    try:
        return design_from_config(cfg)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


class OutDirError(ValueError):
    pass


def check_out_dir(out: Path) -> None:
    """Create `out` (with parents) and check that files can be written in it, before any work."""
    if out.exists() and not out.is_dir():
        raise OutDirError(f"--out {out}: exists and is not a directory (give a directory; it is created if missing)")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):
            pass
    except OSError as e:
        raise OutDirError(f"--out {out}: cannot write there ({e.strerror or e})") from None


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive whole number")
    return v


def _number(text: str, lo: float = 0.0, lo_open: bool = False, what: str = "number") -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and (v > lo if lo_open else v >= lo)):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a finite {what} {'>' if lo_open else '>='} {lo:g}")
    return v


def _period_s(text: str) -> float:
    """A pump / monitor period (s): > 0, whole milliseconds (session.Timing)."""
    v = _number(text, 0.0, True, "period in s")
    if abs(v * 1000 - round(v * 1000)) > 1e-9:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a whole number of milliseconds (e.g. 5 or 2.5)")
    return v


def _lags(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if not 0 <= v <= 8:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a whole number 0-8")
    return v


def _seed(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if not 0 <= v < 2**63:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a whole number >= 0")
    return v


#: what `claddaemon study` exits with (listed in --help; tests/test_newcomer3.py checks them against the code)
STUDY_EXIT_CODES = {
    0: "the study ran and every output was written (the paper's findings that do not hold are said, not an error)",
    1: "unexpected error (a bug); outputs already written are complete files, none is truncated",
    2: "bad flag, design, cohort, scenario or output directory, or a run refused (e.g. over --max-memory); "
       "no output is written (a --out this run created is removed if still empty)",
    130: "interrupted by Ctrl-C: the outputs written so far are complete, the one being written is removed; "
         "sessions.csv.partial (or the sessions.parquet.partial/ directory) keeps the sessions of the chunks "
         "finished so far",
    143: "stopped by SIGTERM: as for Ctrl-C",
}
#: examples shown by --help (each one is parsed by the test; `...` stands for nothing)
STUDY_EXAMPLES = (
    "claddaemon study paper --out results/paper",
    "claddaemon study run --out results/mine --design pid --design ilqg:1e13:10 --Tu 5 --V 1e-4",
    "claddaemon study run --out results/col --design lqg:1e6 --Tu 10 --figure-style column",
    "claddaemon study run --out results/big --cohort big.csv --workers 2 --no-figures",
    "claddaemon study benchmark --out results/bench --design pid --design mpc",
)
STUDY_EPILOG = ("exit codes:\n" + "\n".join(textwrap.fill(t, 100, break_on_hyphens=False, initial_indent=f"  {c}  ", subsequent_indent="     ")
                                              for c, t in STUDY_EXIT_CODES.items())
                + "\n\nexamples:\n" + "\n".join(f"  {e}" for e in STUDY_EXAMPLES)
                + "\n\nmore: docs/reproduction.md (the paper), docs/scaling.md (large studies), docs/benchmark.md")


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="claddaemon study", description="Batch closed-loop studies over a cohort.",
                                epilog=STUDY_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    for name, helptext in (("paper", "reproduce the paper's Table 1 and Figs. 2-4"),
                           ("run", "your own grid: designs x T_u x V over a cohort and scenario")):
        q = sub.add_parser(name, help=helptext, description=helptext, epilog=STUDY_EPILOG,
                           formatter_class=argparse.RawDescriptionHelpFormatter)
        q.add_argument("--out", required=True, type=Path, metavar="DIR", help="output directory")
        q.add_argument("--cohort", metavar="CSV", help="cohort file (default: packaged cohort44.csv)")
        q.add_argument("--seed", type=_seed, default=0, help="noise seed, a whole number >= 0 (default 0)")
        q.add_argument("--scenario", metavar="TOML", help="scenario file (default: the paper's)")
        q.add_argument("--no-figures", action="store_true", help="skip the figures (PNG + SVG)")
        q.add_argument("--figure-style", choices=["screen", "column"], default="screen",
                       help="screen: every (T_u, V) condition side by side in one figure (default); column: one "
                            "figure per condition at a paper's column width (3.3 in), fonts >= 6.5 pt")
        q.add_argument("--q-reading", choices=["scalar", "component"], default="scalar", help="diag(Q) reading: scalar x_1,o in every entry (default, reproduces Table 1) or per component (docs/reproduction.md, ambiguity 3)")
        q.add_argument("--kf-input", choices=["applied", "applied-integral", "lqg"], default="applied-integral",
                       help="estimator input for LQG/ILQG (docs/reproduction.md)")
        q.add_argument("--anti-windup", choices=["clamp", "none", "conditional"], default="clamp",
                       help="integrator anti-windup of PID and ILQG: clamp = the paper's (default); "
                            "none, conditional: to study its effect (docs/reproduction.md)")
        q.add_argument("--lqr-design", choices=["continuous", "discrete"], default="continuous",
                       help="LQR of LQG/ILQG: continuous = the paper's (default), applied through the hold; "
                            "discrete = dlqr at each T_u (issue #20)")
        q.add_argument("--delay-lags", type=_lags, default=0, metavar="M",
                       help="LQG/ILQG: a marker delay (--pd bis-eleveld) as M first-order lags in the design model "
                            "and estimator, 0-8 (default 0: ignored)")
        q.add_argument("--estimator", choices=["steady", "ekf", "ukf"], default="steady",
                       help="LQG/ILQG state estimator: steady = the paper's linear filter (default; the compiled "
                            "kernel); ekf, ukf: the Hill output (issue #20; the numpy engine)")
        q.add_argument("--engine", choices=list(ENGINES), default=None,
                       help="numba: the compiled kernel (default when numba is installed); "
                            "numpy: the reference engine (the daemon's code path)")
        q.add_argument("--chunk-lanes", type=_positive_int, default=None, metavar="N",
                       help=f"lanes simulated at once, one task each (default {KERNEL_CHUNK_LANES} on the compiled "
                            f"kernel, whose chunks keep only their metrics; else {CHUNK_LANES}, memory about N x "
                            f"ticks x 48 bytes)")
        q.add_argument("--max-memory", type=lambda t: _number(t, 0.0, True, "number of GiB"), metavar="GIB",
                       help="refuse a run whose estimated peak memory exceeds this (default: 80 %% of the "
                            "memory available now)")
        q.add_argument("--sessions-format", choices=list(FORMATS), default="auto",
                       help=f"sessions file: csv (sessions.csv) | parquet (a sessions.parquet/ directory; needs "
                            f"{EXTRA_HINT}) | auto (default): csv up to {AUTO_PARQUET_SESSIONS} sessions, parquet "
                            "above when pyarrow is installed. Written as the chunks finish (docs/scaling.md)")
        where = q.add_mutually_exclusive_group()
        where.add_argument("--scheduler", metavar="ADDRESS",
                           help="run the chunks as tasks on this dask.distributed scheduler (e.g. tcp://10.0.0.5:8786; "
                                "docs/scaling.md); results are identical to a single-process run")
        where.add_argument("--workers", type=_positive_int, metavar="N",
                           help="run the chunks on a local dask cluster of N worker processes (127.0.0.1 only)")
        if name == "run":
            q.add_argument("--design", type=_design, action="append", metavar="SPEC",
                           help="a registered kind and its design values, e.g. pid | lqg:RHO | ilqg:RHO:KI "
                                "(repeatable; default: the paper's five)")
            q.add_argument("--design-config", action="append", metavar="TOML", default=[],
                           help="one more design from a claddaemon config file: its [session] controller and "
                                "[controller] design keys, e.g. the DIR/tuned.toml of `claddaemon tune` (repeatable)")
            q.add_argument("--Tu", type=_period_s, action="append", metavar="S", help="pump period in s (repeatable; default 5 10)")
            q.add_argument("--Ty", type=_period_s, metavar="S", help="monitor period in s (default = T_u)")
            q.add_argument("--V", type=lambda t: _number(t, 0.0, False, "noise intensity"), action="append", help="noise intensity (repeatable; default 1e-6 1e-4)")
            q.add_argument("--pk", default="schnider", metavar="NAME", help="propofol PK model (default schnider; "
                           "docs/models.md); models other than the paper's run on the numpy engine")
            q.add_argument("--remi-pk", default="", metavar="NAME", help="remifentanil PK model: minto | eleveld "
                           "(default none; the scenario's remifentanil)")
            q.add_argument("--pd", default="paper", metavar="NAME", help="PD model: paper (default) | bis-bouillon | bis-eleveld")
            q.add_argument("--no-opioid", action="store_true", help="Eleveld propofol PK without opioids")
            q.add_argument("--sampling", choices=("arterial", "venous"), default="arterial",
                           help="Eleveld / Schuttler sampling site (default arterial)")
    from .benchmark_cli import add_parser as _add_benchmark

    _add_benchmark(sub, _design, _positive_int, check_out_dir)
    return p


def main(argv=None) -> int:
    """`claddaemon study ...`: exit codes STUDY_EXIT_CODES."""
    a = parser().parse_args(argv)
    from .atomic import sigterm_exits

    with sigterm_exits():
        try:
            return _main(a)
        except KeyboardInterrupt:
            print("claddaemon study: interrupted (Ctrl-C); the outputs written so far are complete", file=sys.stderr)
            return 130


def _main(a) -> int:
    if a.cmd == "benchmark":
        from .benchmark_cli import main as _benchmark

        return _benchmark(a)
    if not a.workers:
        return _study(a, None)
    # the local cluster first: its workers import the engine and load the compiled kernels (chunks.warm_up) while
    # this process reads the cohort and checks the designs, so that the first chunk starts at once
    sched = _scheduler(a)
    if sched is None:
        return 2
    local = sched.local_processes  # its workers may write into --out (the figures)
    try:
        if a.engine != "numpy" and a.estimator == "steady":
            from .chunks import warm_up

            sched.warm(warm_up)
        return _study(a, sched)
    finally:
        sched.close()
        if local and a.out.is_dir():  # a worker killed mid-write (it cannot unwind) left its temporary
            from .atomic import remove_orphans

            remove_orphans(a.out)


def _scheduler(a):
    """The DaskScheduler of --scheduler / --workers (its line printed), or None after printing why not."""
    from .cluster import ClusterError, DaskScheduler

    try:
        sched = DaskScheduler(address=a.scheduler, workers=a.workers)
    except ClusterError as e:
        print(f"claddaemon study: {e}", file=sys.stderr)
        return None
    print(f"dask scheduler {sched.address}, {sched.n_workers()} worker(s)", file=sys.stderr)
    return sched


def _study(a, sched) -> int:
    """The study of `a` (on `sched`, a DaskScheduler, if given; with --scheduler one is made here)."""
    try:
        spec = ModelSpec(getattr(a, "pk", "schnider"), getattr(a, "remi_pk", ""), getattr(a, "pd", "paper"),
                         not getattr(a, "no_opioid", False), getattr(a, "sampling", "arterial"))
        cohort = load_cohort(a.cohort, spec)
        scenario = load_scenario(a.scenario) if a.scenario else PAPER
        check_model_scenario(spec, scenario)
        created = not a.out.exists()
        check_out_dir(a.out)
    except (CohortError, ScenarioError, OutDirError, ValueError) as e:
        print(f"claddaemon study: {e}", file=sys.stderr)
        return 2
    setup = None if not (a.cohort or a.scenario) else ", ".join(
        ([f"cohort {a.cohort}"] if a.cohort else []) + ([f"scenario {a.scenario}"] if a.scenario else []))
    designs = list(PAPER_DESIGNS)
    Tus, Vs, Ty = list(PAPER_TUS), list(PAPER_VS), None
    if a.cmd == "run":
        designs = a.design or designs
        try:
            designs = list(dict.fromkeys(designs + [_config_design(f, a) for f in a.design_config]))
        except ConfigError as e:
            print(f"claddaemon study: --design-config {e}", file=sys.stderr)
            return 2
        Tus = a.Tu or Tus
        Vs = a.V or Vs
        Ty = a.Ty
    basis = model_basis(spec, scenario, q_reading=a.q_reading, noise_model=scenario.noise_model, kf_input=a.kf_input,
                        anti_windup=a.anti_windup, lqr_design=a.lqr_design, delay_lags=a.delay_lags)
    from . import stability

    from ..session import SessionPlan, Timing

    plan0 = SessionPlan(scenario, Timing(float(Tus[0]), None, 1e-6))
    sps = tuple(sorted({float(v) for v in plan0.y_sp[~plan0.induction]}))
    checks = {(d.label, T): stability.design_check(d, float(T), basis, estimator=a.estimator,
                                                   Ty_s=None if Ty is None or Ty == T else float(Ty), setpoints=sps)
              for d in designs for T in Tus}
    for w in stability.warn(checks):
        print(f"claddaemon study: {w}", file=sys.stderr)
    engine = a.engine or default_engine()
    if a.estimator != "steady":
        if a.engine == "numba":
            print(f"claddaemon study: --engine numba runs only the paper's steady-state estimator (--estimator "
                  f"steady), not --estimator {a.estimator}; use --engine numpy (the default for it)", file=sys.stderr)
            return 2
        if engine == "numba":
            print(f"claddaemon study: --estimator {a.estimator} has no compiled kernel: the study runs on the numpy "
                  "engine", file=sys.stderr)
        engine = "numpy"
        setup = ", ".join(([setup] if setup else []) + [f"estimator {a.estimator}"])
    no_kernel = sorted({d.kind for d in designs if not d.spec.kernel})
    if engine == "numba" and no_kernel and a.engine is None:
        print(f"claddaemon study: controller kind(s) {', '.join(no_kernel)} have no compiled kernel: the study "
              "runs on the numpy engine", file=sys.stderr)
        engine = "numpy"
    if engine == "numba" and not has_kernel(spec):
        print(f"claddaemon study: patient model {spec.label} has no compiled kernel (the kernels run the paper's "
              f"model and PDs with a surface form, model/pd.py): the study runs on the numpy engine", file=sys.stderr)
        engine = "numpy"
    if engine == "numba":
        from . import kernel

        if not kernel.AVAILABLE:
            print("claddaemon study: --engine numba needs numba (pip install numba); use --engine numpy",
                  file=sys.stderr)
            return 2
    patients = [NOMINAL.with_model(spec)] + cohort
    n = len(designs) * len(Tus) * len(Vs) * len(patients)
    try:
        fmt, note = choose_format(a.sessions_format, n)
    except FormatError as e:
        print(f"claddaemon study: {e}", file=sys.stderr)
        return 2
    print(f"{n} sessions: {len(designs)} designs x T_u {Tus} s x V {Vs} x {len(patients)} patients "
          f"(nominal + {len(cohort)}), scenario {scenario.name!r}, seed {a.seed}, engine {engine}", file=sys.stderr)
    if note:
        print(f"claddaemon study: {note}", file=sys.stderr)
    writer = SessionWriter(a.out, fmt, session_columns(designs, [p.model for p in patients]))
    try:
        return _run(a, writer, patients, designs, Tus, Vs, scenario, basis, Ty, engine, setup, created, sched)
    except BaseException:  # Ctrl-C, SIGTERM, an error: the sessions of the chunks finished so far stay readable
        _abort(writer)
        raise


def _abort(writer: SessionWriter) -> None:
    """Close the partial sessions output and say what it keeps."""
    kept = writer.abort()
    if writer.rows:
        print(f"claddaemon study: {kept} keeps the {writer.rows} sessions of the chunks finished so far",
              file=sys.stderr)


def _run(a, writer, patients, designs, Tus, Vs, scenario, basis, Ty, engine, setup, created, sched=None) -> int:
    """Run the study (its sessions to `writer` as the chunks finish) and write the other outputs; a local
    cluster's workers draw the figures; the scheduler is closed when the outputs are written."""
    progress = Progress()
    try:
        if sched is None and a.scheduler:
            sched = _scheduler(a)
            if sched is None:
                return 2
        try:
            res = run_study(patients, designs, Tus, Vs, scenario, a.seed, basis, Ty_s=Ty, progress=progress,
                            engine=engine, chunk_lanes=a.chunk_lanes, scheduler=sched,
                            memory_limit=None if a.max_memory is None else int(a.max_memory * (1 << 30)),
                            estimator=a.estimator, sessions=writer)
            writer.close()
        except ValueError as e:  # found late (e.g. the memory estimate against --max-memory): no empty --out left
            _abort(writer)
            if created:
                with contextlib.suppress(OSError):
                    a.out.rmdir()  # only if still empty
            print(f"claddaemon study: {e}", file=sys.stderr)
            return 2
        pool = sched if sched is not None and sched.local_processes and not a.no_figures else None
        if sched is not None and pool is None:
            sched.close()
        paths = write_outputs(res, a.out, basis, figures=not a.no_figures, setup=setup, estimator=a.estimator,
                              progress=progress, figure_style=a.figure_style, pool=pool)
    finally:
        if sched is not None:
            sched.close()
    found = paper_findings(res.table_rows())
    if found:
        failed = [f"{name} ({detail})" for name, ok, detail in found if not ok]
        print(f"paper's findings: {len(found) - len(failed)} of {len(found)} hold (table1.md)"
              + "".join(f"\n  does not hold: {f}" for f in failed), file=sys.stderr)
    if engine == "numba":
        from . import kernel

        if kernel.compile_report():  # (empty when the kernels ran in dask workers)
            print(kernel.compile_report(), file=sys.stderr)
    print(f"simulated {res.patient_steps} patient-steps in {res.sim_seconds:.2f} s "
          f"({1e6 * res.sim_seconds / res.patient_steps:.3f} us per patient-step)", file=sys.stderr)
    for name, p in paths.items():
        print(f"wrote {p}")
    return 0
