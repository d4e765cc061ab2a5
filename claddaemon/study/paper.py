"""The paper's experiment: 5 designs x T_u in {5, 10} s x V in {1e-6, 1e-4} over the cohort."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .atomic import write_text
from ..control.design import PAPER_DESIGNS, DesignBasis, design_report
from ..model import NOMINAL
from .chunks import LaneGrid
from . import plots
from .runner import StudyResult, table_columns, write_csv
from .sessions_out import SessionWriter

PAPER_TUS = (5.0, 10.0)
PAPER_VS = (1e-6, 1e-4)

# Table 1 of the paper: (controller, rho, KI, Tu_s, V) -> (inacc, bias, uavg) as "med(min,max)"
PAPER_TABLE1 = {
    ("pid", None, None, 5.0, 1e-6): ("0.4(0.4,0.4)", "0.1(0.1,0.1)", "5.6(4.0,7.3)"),
    ("pid", None, None, 5.0, 1e-4): ("3.2(3.2,3.3)", "0.2(0.1,0.2)", "5.6(4.0,7.3)"),
    ("pid", None, None, 10.0, 1e-6): ("0.3(0.3,0.4)", "0.1(0.1,0.1)", "5.7(4.1,7.3)"),
    ("pid", None, None, 10.0, 1e-4): ("2.4(2.3,2.4)", "0.2(0.2,0.3)", "5.6(4.0,7.3)"),
    ("lqg", 1e13, None, 5.0, 1e-6): ("2.6(1.2,6.7)", "-2.5(-6.6,1.6)", "5.4(4.2,6.6)"),
    ("lqg", 1e13, None, 5.0, 1e-4): ("4.2(3.7,7.0)", "-2.7(-6.8,1.7)", "5.4(4.2,6.6)"),
    ("lqg", 1e13, None, 10.0, 1e-6): ("2.6(1.5,6.5)", "-2.4(-6.4,1.4)", "5.4(4.2,6.6)"),
    ("lqg", 1e13, None, 10.0, 1e-4): ("3.6(3.0,6.8)", "-2.6(-6.6,1.9)", "5.4(4.2,6.6)"),
    ("lqg", 1e6, None, 5.0, 1e-6): ("16.9(3.4,47.2)", "-16.9(-47.2,4.7)", "4.6(4.6,4.6)"),
    ("lqg", 1e6, None, 5.0, 1e-4): ("14.8(5.5,42.8)", "-14.8(-42.8,7.0)", "4.6(4.6,4.6)"),
    ("lqg", 1e6, None, 10.0, 1e-6): ("17.2(3.4,47.5)", "-17.0(-47.5,4.3)", "4.6(4.6,4.6)"),
    ("lqg", 1e6, None, 10.0, 1e-4): ("15.2(4.7,44.7)", "-15.2(-44.7,7.0)", "4.6(4.6,4.6)"),
    ("ilqg", 1e13, 10.0, 5.0, 1e-6): ("1.0(0.9,1.2)", "0.5(0.2,0.9)", "5.6(4.1,7.2)"),
    ("ilqg", 1e13, 10.0, 5.0, 1e-4): ("3.6(3.5,3.7)", "0.3(-0.3,1.2)", "5.6(4.1,7.2)"),
    ("ilqg", 1e13, 10.0, 10.0, 1e-6): ("1.0(1.0,1.2)", "0.5(0.1,1.0)", "5.7(4.1,7.2)"),
    ("ilqg", 1e13, 10.0, 10.0, 1e-4): ("2.9(2.8,3.0)", "0.5(-0.1,1.3)", "5.7(4.1,7.2)"),
    ("ilqg", 1e6, 1.0, 5.0, 1e-6): ("1.2(0.9,1.6)", "0.7(0.5,0.9)", "5.6(4.1,7.3)"),
    ("ilqg", 1e6, 1.0, 5.0, 1e-4): ("3.7(3.5,3.9)", "0.6(0.3,0.9)", "5.6(4.1,7.3)"),
    ("ilqg", 1e6, 1.0, 10.0, 1e-6): ("1.5(1.0,1.9)", "0.8(0.6,1.0)", "5.7(4.1,7.3)"),
    ("ilqg", 1e6, 1.0, 10.0, 1e-4): ("2.8(2.6,3.1)", "0.8(0.5,1.1)", "5.7(4.1,7.3)"),
}


def paper_medians() -> dict:
    """{(controller, rho, KI, Tu_s, V): (inacc median, bias median)} from PAPER_TABLE1."""
    return {k: (float(v[0].split("(")[0]), float(v[1].split("(")[0])) for k, v in PAPER_TABLE1.items()}


def _key(row) -> tuple:
    return (row["controller"], row["rho"] or None, row["KI"] or None, float(row["Tu_s"]), float(row["V"]))


def num(v) -> str:
    """1e13 -> '1e13', 1e-06 -> '1e-6', 10.0 -> '10', '' / None -> ''."""
    if v in ("", None):
        return ""
    m, _, e = f"{float(v):g}".partition("e")
    return f"{m}e{int(e)}" if e else m


def _cell(text) -> str:
    """A Markdown table cell: a pipe in the text would split the cell."""
    return str(text).replace("|", "\\|")


def table1_markdown(rows: list[dict], setup: str | None = None, marks: dict | None = None) -> str:
    """Our Table 1 beside the paper's.  setup: None for the paper's cohort and scenario, else a
    description of this run's (then the paper's numbers are for orientation only).  marks:
    {(row label, T_u s): text} appended in bold to the row's controller cell (study.stability)."""
    marks = marks or {}
    def f(r, m):
        return f"{r[m + '_med']:.1f}({r[m + '_min']:.1f},{r[m + '_max']:.1f})"

    lines = ["| controller | rho | KI | T_u (s) | V | inacc % ours | inacc % paper | bias % ours | bias % paper | u_avg ours | u_avg paper |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p = PAPER_TABLE1.get(_key(r), ("", "", ""))
        mark = marks.get((r.get("design") or f"{r['controller']}|{r['rho']}|{r['KI']}", float(r["Tu_s"])))
        name = _cell(r.get("design", r["controller"])) + (f" **{mark}**" if mark else "")
        lines.append(f"| {name} | {num(r['rho'])} | {num(r['KI'])} | {r['Tu_s']:g} | {r['V']:g} | "
                     f"{f(r, 'inacc')} | {p[0]} | {f(r, 'bias')} | {p[1]} | {f(r, 'uavg')} | {p[2]} |")
    if setup is None:
        about = ("Our cohort is heavier and older than the paper's (see docs/reproduction.md), "
                 "so u_avg is higher.")
    else:
        about = (f"This run: {setup}, not the paper's. The paper's columns are its numbers for its own "
                 "cohort and scenario, for orientation only; empty where the paper reported no such configuration.")
    return ("# Table 1: ours beside the paper's\n\nMedian (min, max) over the cohort (nominal excluded). "
            f"u_avg in mg/min. {about}\n\n" + "\n".join(lines) + "\n")


def paper_findings(rows: list[dict]) -> list[tuple[str, bool, str]]:
    """The paper's findings (Sec. 3.3) checked on table rows: [(finding, holds, our numbers)].

    Only configurations the paper reported (PAPER_TABLE1) are checked, and only the
    findings whose rows are present, so a custom grid gets the ones that apply.
    Thresholds are those of the reproduction criteria: median inaccuracy PID <
    ILQG (rho 1e13) < LQG (rho 1e13) per (T_u, V); LQG rho 1e6 median bias <= -5 %
    with u_avg max - min < 5 % of the median; median bias within +/-1.5 % for
    every PID and ILQG row.
    """
    t = {_key(r): r for r in rows if _key(r) in PAPER_TABLE1}
    out = []
    cells = sorted({(k[3], k[4]) for k in t})
    for Tu, V in cells:
        pid, il, lq = (t.get((c, rho, ki, Tu, V)) for c, rho, ki in (("pid", None, None), ("ilqg", 1e13, 10.0), ("lqg", 1e13, None)))
        if pid and il and lq:
            a, b, c = pid["inacc_med"], il["inacc_med"], lq["inacc_med"]
            out.append((f"T_u {Tu:g} s, V {V:g}: median inaccuracy PID < ILQG(1e13) < LQG(1e13)", a < b < c,
                        f"{a:.2f} < {b:.2f} < {c:.2f}"))
        r = t.get(("lqg", 1e6, None, Tu, V))
        if r:
            spread = r["uavg_max"] - r["uavg_min"]
            out.append((f"T_u {Tu:g} s, V {V:g}: LQG(1e6) median bias <= -5 %, u_avg spread < 5 % of median",
                        r["bias_med"] <= -5.0 and spread < 0.05 * r["uavg_med"],
                        f"bias {r['bias_med']:.2f} %, spread {100 * spread / r['uavg_med']:.1f} %"))
    for k, r in t.items():
        if k[0] in ("pid", "ilqg"):
            name = "PID" if k[0] == "pid" else f"ILQG(rho {num(k[1])}, K_I {num(k[2])})"
            out.append((f"T_u {k[3]:g} s, V {k[4]:g}: {name} median bias within +/-1.5 %", abs(r["bias_med"]) < 1.5,
                        f"{r['bias_med']:+.2f} %"))
    return out


def literal_findings(rows: list[dict]) -> list[tuple[str, bool, str]]:
    """Sec. 3.3's "the inaccuracy and bias metrics for the PID are found to be lower than both ILQG
    and LQG" read literally: per (T_u, V), PID's median inaccuracy below that of every LQG and ILQG
    design the paper ran, and its |median bias| below theirs (paper_findings compares PID with ILQG
    rho 1e13 only).  [(finding, holds, our numbers)]."""
    t = {_key(r): r for r in rows if _key(r) in PAPER_TABLE1}
    out = []
    for Tu, V in sorted({(k[3], k[4]) for k in t}):
        pid = t.get(("pid", None, None, Tu, V))
        others = {k: r for k, r in t.items() if k[0] in ("lqg", "ilqg") and (k[3], k[4]) == (Tu, V)}
        if not pid or not others:
            continue
        name = lambda k: f"{k[0].upper()}({num(k[1])}{', ' + num(k[2]) if k[2] else ''})"  # noqa: E731
        ki, ri = min(others.items(), key=lambda kv: kv[1]["inacc_med"])
        out.append((f"T_u {Tu:g} s, V {V:g}: PID median inaccuracy below every LQG/ILQG design's",
                    pid["inacc_med"] < ri["inacc_med"], f"PID {pid['inacc_med']:.2f}, lowest other {name(ki)} {ri['inacc_med']:.2f}"))
        kb, rb = min(others.items(), key=lambda kv: abs(kv[1]["bias_med"]))
        out.append((f"T_u {Tu:g} s, V {V:g}: PID's absolute bias (median) below every LQG/ILQG design's",
                    abs(pid["bias_med"]) < abs(rb["bias_med"]),
                    f"PID {pid['bias_med']:+.2f}, smallest other {name(kb)} {rb['bias_med']:+.2f}"))
    return out


def literal_markdown(findings: list[tuple[str, bool, str]]) -> str:
    """The literal reading's section of table1.md (beside the findings above, which compare PID with ILQG 1e13)."""
    if not findings:
        return ""
    held = sum(ok for _, ok, _ in findings)
    lines = [f"\n## \"PID lower than both ILQG and LQG\" read literally: {held} of {len(findings)} hold\n",
             "The findings above compare PID with ILQG rho 1e13 only; here PID against every LQG and ILQG design "
             "the paper ran, inaccuracy and |bias| (Sec. 3.3).\n", "| finding | holds | ours |", "|---|---|---|"]
    lines += [f"| {_cell(n)} | {'yes' if ok else '**no**'} | {_cell(d)} |" for n, ok, d in findings]
    return "\n".join(lines) + "\n"


def findings_markdown(findings: list[tuple[str, bool, str]], setup: str | None = None) -> str:
    if not findings:
        return ""
    held = sum(ok for _, ok, _ in findings)
    lines = [f"\n## The paper's findings on this run: {held} of {len(findings)} hold\n"]
    if setup is not None:
        lines.append(f"Checked on this run's {setup}; the paper made them for its own cohort and scenario.\n")
    lines += ["| finding | holds | ours |", "|---|---|---|"]
    lines += [f"| {_cell(name)} | {'yes' if ok else '**no**'} | {_cell(detail)} |" for name, ok, detail in findings]
    if held < len(findings):
        lines.append("\nWhere and why findings fail is discussed in docs/reproduction.md.")
    return "\n".join(lines) + "\n"


def write_outputs(res: StudyResult, out: Path, basis: DesignBasis, figures: bool = True,
                  setup: str | None = None, progress=None, figure_style: str = "screen",
                  estimator: str = "steady", sessions_format: str = "csv", pool=None) -> dict[str, Path]:
    """Every output of a study into `out`; setup: see table1_markdown; estimator: the study's LQG/ILQG
    estimator (the sampled-loop check's); the sessions: res.sessions_path if run_study wrote them as
    the chunks finished, else written here as `sessions_format` ("csv" | "parquet"); progress: a
    study.progress.Progress, told of each output (a figure counts once, labelled with its PNG and SVG);
    figure_style: plots.STYLES ("screen": one grid per figure; "column": one condition per figure);
    pool: a study.cluster.DaskScheduler on this machine, whose workers draw the figures while the tables
    are written here (plots.start_figures)."""
    if progress is not None:
        progress.stage("write outputs", 4 + (plots.figure_count(res, figure_style) + 1 if figures else 0))

    def done(name):
        if progress is not None:
            progress.step(name)

    out.mkdir(parents=True, exist_ok=True)
    # the trajectory figures first (their inputs are ready), then the table rows the stability figure needs
    figs = [plots.start_figures(_trajectory_jobs(res, out, figure_style, pool is not None), pool)] if figures else []
    rows = res.table_rows()
    if figures:
        figs.append(plots.start_figures(_other_figure_jobs(res, out, basis, rows, figure_style), pool))
    paths = {"table1.csv": out / "table1.csv"}
    write_csv(paths["table1.csv"], rows, table_columns(rows))
    done("table1.csv")
    sessions = res.sessions_path
    if sessions is None:
        with SessionWriter(out, sessions_format, res.session_columns()) as w:
            for i, blocks in enumerate(res.session_blocks()):
                w.add(i, blocks)
            sessions = w.close()
    paths[sessions.name] = sessions
    done(sessions.name)
    paths.update({"table1.md": out / "table1.md", "design.json": out / "design.json"})
    from . import stability

    g0 = res.groups[0]
    sps = tuple(sorted({float(v) for v in g0.plan.y_sp[~g0.plan.induction]}))
    checks = stability.row_checks(rows, stability.design_index(res.designs()), basis, estimator, g0.timing.Ty_s, sps)
    marks = {k: ("unstable" if not c.stable else "no margin") for k, c in checks.items() if c.checked and not c.ok}
    write_text(paths["table1.md"], table1_markdown(rows, setup, marks) + findings_markdown(paper_findings(rows), setup)
                                  + literal_markdown(literal_findings(rows)) + stability.markdown(checks))
    done("table1.md")
    designs = {}
    for g in res.groups:
        Vs = set(g.lanes.Vs) if isinstance(g.lanes, LaneGrid) else {ln.V for ln in g.lanes}  # (a grid: no Lane made)
        for V in sorted(Vs):
            designs[f"Tu={g.timing.Tu_s:g}s V={V:g}"] = design_report(basis, g.timing.Tu, V, g.timing.Ty)
    write_text(paths["design.json"], json.dumps(designs, indent=2))
    done("design.json")
    for started in figs:
        paths.update(plots.finish_figures(started, done))
    return paths


def _trajectory_jobs(res: StudyResult, out: Path, style: str, costly_first: bool) -> list[tuple]:
    """plots.trajectory_jobs; costly_first: the figures with the most panels first (for workers taking jobs in
    turn)."""
    jobs = plots.trajectory_jobs(res, out, style=style)
    if costly_first:
        jobs.sort(key=lambda j: -len(j[4]) * len(j[5]))  # designs x conditions
    return jobs


def _other_figure_jobs(res: StudyResult, out: Path, basis: DesignBasis, rows: list[dict], style: str) -> list[tuple]:
    """The stability figure's job, then the metrics figures' (plots.start_figures)."""
    from . import stability

    Tus = sorted({g.timing.Tu_s for g in res.groups})
    return [(stability.stability_figure, res.designs(), basis, Tus, rows, out)] + plots.metrics_jobs(
        res, out, paper_medians(), style=style)
