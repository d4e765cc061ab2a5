"""Figures of a study: trajectory panels like the paper's Figs. 2-4 and a summary-metrics figure.

Trajectory figures (one per controller kind) draw, per design and (T_u, V)
condition, the marker y and the applied infusion rate u against time: the
cohort's 5-95 % and 25-75 % percentile bands and median, a bounded sample of
patients, the nominal patient, the set point and its +/-10 % band (the band of
the `time_in_band` metric).  Lines are 1-min block means of the per-tick traces (noise
shows as its local mean; noted on every panel).

`TraceSummary` is what the figures need from a cohort's traces; it is built
from full traces here (`summarise_traces`), and a study engine that keeps only
bands and a sample can build it directly.  Each figure is written as a 200-dpi
PNG and an SVG.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..control.design import controller_kinds
from ..model import NOMINAL
from .atomic import atomic_path
from ..numfmt import sci_text

PERCENTILES = (5, 25, 50, 75, 95)
BAND_PCT = 10.0  # set-point band half-width, % of y_sp (metrics.time_in_band)
DPI = 200
MEAN_S = 60.0  # plotted lines are 1-min block means (noise is shown as its local mean)
SAMPLE = 8  # cohort patients drawn individually
FORMATS = ("png", "svg")
Y_LABEL = "marker y (drug effect, 0-1)"
U_LABEL = "infusion rate u (mg/min)"
T_LABEL = "time (min)"
COL_NOMINAL, COL_SP, COL_BAND, COL_SAMPLE = "tab:blue", "tab:red", "tab:orange", "0.45"


def _decimate(a, step: int):
    """Means over consecutive blocks of `step` samples (noise is shown as its local mean)."""
    a = np.asarray(a, dtype=float)
    n = (a.shape[0] // step) * step
    return a[:n].reshape(n // step, step, *a.shape[1:]).mean(axis=1)


@dataclasses.dataclass
class TraceSummary:
    """One (design, T_u, V) cell for plotting; arrays over (decimated) time t (min).

    y_pct / u_pct: {percentile: (m,)} over the cohort (nominal excluded);
    y_sample / u_sample: (m, k) a bounded sample of cohort patients;
    y_nom / u_nom: (m,) the nominal patient, or None; y_sp: (m,) set point;
    step: ticks per plotted point (1 = no averaging); Tu_s: tick period (s).
    """

    t: np.ndarray
    y_sp: np.ndarray
    y_pct: dict
    u_pct: dict
    y_sample: np.ndarray
    u_sample: np.ndarray
    y_nom: np.ndarray | None
    u_nom: np.ndarray | None
    step: int
    Tu_s: float
    n_cohort: int

    @property
    def averaging_note(self) -> str:
        if self.step <= 1:
            return ""
        s = self.step * self.Tu_s
        return f"lines: {s / 60:g}-min means" if s % 60 == 0 else f"lines: {s:g}-s means"


def averaging_step(n_ticks: int, Tu_s: float, mean_s: float = MEAN_S, max_points: int = 1500) -> int:
    """Ticks per plotted point: `mean_s` seconds of ticks, more if that leaves over max_points points."""
    return max(1, round(mean_s / Tu_s), -(-n_ticks // max_points))


def summarise_traces(t, y_sp, Y, U, is_nominal, Tu_s: float, step: int | None = None,
                     sample: int = SAMPLE) -> TraceSummary:
    """TraceSummary from full traces Y, U (ticks, lanes) with a bool mask of the nominal lane."""
    is_nominal = np.asarray(is_nominal, dtype=bool)
    step = averaging_step(len(t), Tu_s) if step is None else step
    Yd, Ud = _decimate(Y, step), _decimate(U, step)
    coh = np.flatnonzero(~is_nominal)
    nom = np.flatnonzero(is_nominal)
    pick = coh[np.linspace(0, len(coh) - 1, min(sample, len(coh))).round().astype(int)] if len(coh) else coh

    def pct(A):
        if not len(coh):
            return {}
        return dict(zip(PERCENTILES, np.percentile(A[:, coh], PERCENTILES, axis=1)))

    return TraceSummary(t=_decimate(t, step), y_sp=_decimate(y_sp, step), y_pct=pct(Yd), u_pct=pct(Ud),
                        y_sample=Yd[:, pick], u_sample=Ud[:, pick],
                        y_nom=Yd[:, nom[0]] if len(nom) else None, u_nom=Ud[:, nom[0]] if len(nom) else None,
                        step=step, Tu_s=Tu_s, n_cohort=len(coh))


@dataclasses.dataclass(frozen=True)
class FigureStyle:
    """Sizes of the study's figures (in, pt). screen: the grid of every condition in one figure;
    column: one condition per figure at a two-column paper's column width (IFAC: 84 mm), fonts that
    stay >= 6.5 pt at print size, and at most `max_ticks` tick labels per axis."""
    name: str
    panel_w: float  # in, per column of conditions
    panel_h: float  # in, per row (y or u of one design)
    font: float  # pt
    tick: float  # pt
    small: float  # pt: panel notes, the design labels of the metrics figure
    max_ticks: int | None = None
    one_condition: bool = False  # one figure per (T_u, V): fig_<kind>_Tu5_V1e-4

    def rc(self) -> dict:
        return {"font.size": self.font, "axes.titlesize": self.font + 1, "axes.labelsize": self.font,
                "legend.fontsize": self.font, "xtick.labelsize": self.tick, "ytick.labelsize": self.tick,
                "svg.fonttype": "none",
                # titles at the axes' top (what the automatic placement gives without top ticks or offset text),
                # so a draw does not measure every y axis three times per panel to place them
                "axes.titley": 1.0}


STYLES = {"screen": FigureStyle("screen", 3.6, 2.3, 9, 8, 7),
          "column": FigureStyle("column", 3.3, 1.35, 7, 6.5, 6.5, max_ticks=4, one_condition=True)}


def _style(style) -> FigureStyle:
    if isinstance(style, FigureStyle):
        return style
    try:
        return STYLES[style]
    except KeyError:
        raise ValueError(f"figure style {style!r}: expected one of {', '.join(STYLES)}") from None


def _pyplot(style="screen"):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update(_style(style).rc())
    return plt


def _thin_ticks(fig, st: FigureStyle) -> None:
    """At most st.max_ticks tick labels on every linear axis (column width: labels that do not collide)."""
    if st.max_ticks is None:
        return
    from matplotlib.ticker import MaxNLocator

    for ax in fig.axes:
        ax.xaxis.set_major_locator(MaxNLocator(st.max_ticks))
        if ax.get_yscale() == "linear":
            ax.yaxis.set_major_locator(MaxNLocator(st.max_ticks))


def cond_slug(Tu, V) -> str:
    """A condition in a file name: Tu5_V1e-4."""
    return f"Tu{Tu:g}_V{v_text(V)}"


def files_label(paths: dict) -> str:
    """What one counted output is: 'fig_lqg.png + fig_lqg.svg'."""
    return " + ".join(paths)


def _figures_of(st: FigureStyle, stem: str, conds: list) -> list[tuple[str, list]]:
    """(file stem, its conditions) per figure: one grid of every condition, or one per condition."""
    if st.one_condition:
        return [(f"{stem}_{cond_slug(*c)}", [c]) for c in conds]
    return [(stem, conds)]


def _saved(plt, fig, out: Path, stem: str) -> dict[str, Path]:
    """Save fig as stem.png/.svg into out and close it; its files."""
    try:
        return _save(fig, out, stem)
    finally:
        plt.close(fig)


def lay_out(fig, rect=None) -> None:
    """tight_layout within rect (if given), then measure the crop that savefig's bbox_inches="tight" finds at
    DPI (one draw without output) and keep it as fig.crop_inches, so that the PNG and the SVG are saved with it
    rather than each measuring it with a draw of its own.  Call it last, when the figure is complete."""
    import matplotlib.pyplot as plt

    if rect is not None:
        fig.tight_layout(rect=rect)
    fig.set_layout_engine(None)  # laid out: savefig needs no draw for a layout engine
    dpi = fig.dpi
    fig.set_dpi(DPI)
    try:
        fig.draw_without_rendering()
        fig.crop_inches = fig.get_tightbbox().padded(plt.rcParams["savefig.pad_inches"])
    finally:
        fig.set_dpi(dpi)


def _save(fig, out: Path, stem: str) -> dict[str, Path]:
    """fig as stem.png and stem.svg in out, cropped to fig.crop_inches (lay_out) or else "tight"."""
    paths = {}
    crop = getattr(fig, "crop_inches", "tight")
    for ext in FORMATS:
        p = out / f"{stem}.{ext}"
        with atomic_path(p) as tmp:  # never a truncated figure under its final name (a SIGTERM while drawing)
            fig.savefig(tmp, dpi=DPI, bbox_inches=crop, format=ext)
        paths[p.name] = p
    return paths


def _call(fn, *args):
    return fn(*args)


def start_figures(jobs: list[tuple], pool=None):
    """Start the figure jobs (fn, *args; each writes its files and returns them, {name: path}): on `pool` (a
    study.cluster.DaskScheduler whose workers share this file system) all now, in this order; without one, here,
    one after another as finish_figures asks.  The (job index, files) of each as it finishes."""
    return enumerate(_call(*j) for j in jobs) if pool is None else pool.map_unordered(_call, jobs)


def finish_figures(started, done=None) -> dict[str, Path]:
    """Wait for start_figures' jobs, done(label) as each one finishes (label: its files); the paths in job order."""
    by_job = {}
    for i, saved in started:
        by_job[i] = saved
        if done is not None:
            done(files_label(saved))
    return {k: v for i in sorted(by_job) for k, v in by_job[i].items()}


def draw_figures(jobs: list[tuple], done=None, pool=None) -> dict[str, Path]:
    """start_figures then finish_figures."""
    return finish_figures(start_figures(jobs, pool), done)


def _draw(ax, t, pct, sample, nom, note: str, title: str = "", small: float = 7):
    if pct:
        ax.fill_between(t, pct[5], pct[95], color="0.82", lw=0, zorder=1)
        ax.fill_between(t, pct[25], pct[75], color="0.62", lw=0, zorder=2)
        ax.plot(t, pct[50], color="k", lw=0.9, zorder=6)  # above the nominal patient's line (it hid the median)
    if sample.size:
        ax.plot(t, sample, color=COL_SAMPLE, lw=0.4, alpha=0.6, zorder=3)
    if nom is not None:
        ax.plot(t, nom, color=COL_NOMINAL, lw=0.7, alpha=0.85, zorder=5)
    if title:  # the note goes on a line of its own under the title
        ax.set_title(title + ("\n " if note else ""), loc="left")
    if note:
        ax.set_title(note, loc="right", fontsize=small, color="0.3")
    ax.grid(True, lw=0.3, color="0.85")
    ax.margins(x=0)


def _legend_handles(n_cohort: int, n_sample: int):
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    return [Line2D([], [], color=COL_NOMINAL, lw=1.4, label="nominal patient"),
            Line2D([], [], color="k", lw=1.0, label=f"cohort median (n = {n_cohort})"),
            Patch(color="0.62", label="cohort 25-75 %"), Patch(color="0.82", label="cohort 5-95 %"),
            Line2D([], [], color=COL_SAMPLE, lw=0.6, label=f"{n_sample} cohort patients"),
            Line2D([], [], color=COL_SP, lw=1.2, ls="--", label="set point"),
            Line2D([], [], color=COL_BAND, lw=0.9, ls=":", label=f"set point +/-{BAND_PCT:g} %"),
            Patch(color="#fde0c5", label="open-loop induction"),
            Line2D([], [], color="#b07aa1", lw=0.9, ls="-.", label="disturbance onset")]


def design_label(d) -> str:
    """The design's figure label (its kind's plot_label: 'PID', 'LQG \u03c1=1e13', 'ILQG \u03c1=1e13, K_I=10')."""
    return d.spec.plot_label(d.params)


def v_text(V: float) -> str:
    """V as the study prints it everywhere on the figures: 1e-4, 1e-6, 2.5e-5 (numfmt.sci_text, as rho is)."""
    return sci_text(V)


def cond_label(Tu, V) -> str:
    return f"T_u = {Tu:g} s, V = {v_text(V)}"


def _mark_protocol(ax, scenario) -> None:
    """The scenario's open-loop induction (shaded) and disturbance onsets (thin lines) on one panel."""
    if scenario is None:
        return
    if scenario.induction_min > 0:
        ax.axvspan(0, scenario.induction_min, color="#fde0c5", lw=0, zorder=0)
    for dist in scenario.disturbances:
        ax.axvline(dist.t_min, color="#b07aa1", lw=0.7, ls="-.", zorder=0.5)


def cell_summaries(res) -> dict:
    """{(design, T_u s, V): TraceSummary} for every cell of a study with traces or summaries."""
    cells = {}
    for g in res.groups:
        if getattr(g, "summaries", None):  # a chunked study keeps only these (study/chunks.py)
            cells.update(g.summaries)
            continue
        if g.y is None:
            continue
        for d in dict.fromkeys(ln.design for ln in g.lanes):
            for V in sorted({ln.V for ln in g.lanes}):
                idx = [i for i, ln in enumerate(g.lanes) if ln.design == d and ln.V == V]
                if idx:
                    nom = [g.lanes[i].patient.id == NOMINAL.id for i in idx]
                    cells[(d, g.timing.Tu_s, V)] = summarise_traces(g.plan.t, g.plan.y_sp, g.y[:, idx], g.u[:, idx],
                                                                    nom, g.timing.Tu_s)
    return cells


def coinciding_from(c, rel: float = 0.01) -> tuple[float, float] | None:
    """(t0 min, width mg/min): from t0 to the end the cohort's 5-95 % rate band is at most `width`, less
    than `rel` of the panel's scale (thinner than the median's line), if t0 leaves at least half the
    session; else None. The rho = 1e6 designs' rate hardly depends on the marker: said on the panel, so
    the invisible band is not read as a missing cohort."""
    if not c.u_pct or c.n_cohort < 2:
        return None
    width = np.abs(np.asarray(c.u_pct[95]) - np.asarray(c.u_pct[5]))
    scale = max(1e-9, float(np.nanmax(np.abs(c.u_pct[95]))))
    apart = np.flatnonzero(~(width <= rel * scale))
    first = 0 if apart.size == 0 else int(apart[-1]) + 1
    t = np.asarray(c.t)
    if first >= t.size or t[first] - t[0] > 0.5 * (t[-1] - t[0]):
        return None
    return float(t[first]), float(np.nanmax(width[first:]))


def _trajectory_panels(ay, au, c, d, Tu, V, scenario, small: float) -> None:
    """One (design, condition) cell: the marker panel ay above the rate panel au."""
    ay.plot(c.t, c.y_sp, color=COL_SP, lw=1.1, ls="--", zorder=6)
    for f in (1 - BAND_PCT / 100, 1 + BAND_PCT / 100):
        ay.plot(c.t, f * c.y_sp, color=COL_BAND, lw=0.8, ls=":", zorder=6)
    _draw(ay, c.t, c.y_pct, c.y_sample, c.y_nom, c.averaging_note, f"{design_label(d)} | {cond_label(Tu, V)}", small)
    _draw(au, c.t, c.u_pct, c.u_sample, c.u_nom, c.averaging_note, small=small)
    same = coinciding_from(c)
    if same is not None:
        when = "" if same[0] <= c.t[0] else f" from {same[0]:.0f} min"
        au.text(0.98, 0.92, f"all {c.n_cohort} cohort patients' rates within {same[1]:.2g} mg/min{when}",
                transform=au.transAxes,
                ha="right", va="top", fontsize=small, color="0.25", zorder=7,
                bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="0.7", lw=0.5))
    _mark_protocol(ay, scenario)
    _mark_protocol(au, scenario)
    ay.set_ylim(0.0, 1.05)  # from 0: the induction and the widest bands stay on the axis
    au.set_ylim(bottom=0)


def _trajectory_figure(plt, st: FigureStyle, kind: str, designs: list, conds: list, cells: dict, scenario):
    nrow, ncol = 2 * len(designs), len(conds)
    legend_h = 0.9 if not st.one_condition else 1.1
    fig, axes = plt.subplots(nrow, ncol, figsize=(st.panel_w * ncol + (0.2 if st.one_condition else 0),
                                                  st.panel_h * nrow + legend_h), sharex=True, squeeze=False)
    some = None
    for di, d in enumerate(designs):
        for ci, (Tu, V) in enumerate(conds):
            ay, au = axes[2 * di, ci], axes[2 * di + 1, ci]
            c = cells.get((d, Tu, V))
            if c is None:
                ay.set_visible(False)
                au.set_visible(False)
                continue
            some = c
            _trajectory_panels(ay, au, c, d, Tu, V, scenario, st.small)
            if ci == 0:
                ay.set_ylabel(Y_LABEL if not st.one_condition else "marker y")
                au.set_ylabel(U_LABEL if not st.one_condition else "u (mg/min)")
    for di in range(len(designs)):  # one rate scale across a row's columns
        row = [ax for ax in axes[2 * di + 1] if ax.get_visible()]
        if row:
            top = max(ax.get_ylim()[1] for ax in row)
            for ax in row:
                ax.set_ylim(0, top)
    for ax in axes[-1]:
        ax.set_xlabel(T_LABEL)
    if some is not None:
        fig.legend(handles=_legend_handles(some.n_cohort, some.y_sample.shape[1]), loc="lower center",
                   ncol=5 if not st.one_condition else 2, frameon=False, bbox_to_anchor=(0.5, 0.0))
    if not st.one_condition:
        fig.suptitle(f"{kind.upper()}: marker y and infusion rate u over the session, "
                     f"nominal patient and cohort", fontsize=12)
    _thin_ticks(fig, st)
    lay_out(fig, rect=(0, legend_h * 0.83 / (st.panel_h * nrow + legend_h), 1, 1))
    return fig


def draw_trajectory(out: Path, st: FigureStyle, kind: str, designs: list, conds: list, cells: dict, scenario,
                    stem: str) -> dict[str, Path]:
    """One trajectory figure written as stem.png/.svg (a job of draw_figures)."""
    plt = _pyplot(st)
    return _saved(plt, _trajectory_figure(plt, st, kind, designs, conds, cells, scenario), out, stem)


def trajectory_jobs(res, out: Path, cells: dict | None = None, style="screen") -> list[tuple]:
    """The jobs (draw_figures) of trajectory_figures; each carries only its own cells."""
    st = _style(style)
    cells = cell_summaries(res) if cells is None else cells
    conds = list(dict.fromkeys((Tu, V) for _, Tu, V in cells))
    scenario = next((g.plan.scenario for g in getattr(res, "groups", ()) if getattr(g, "plan", None) is not None), None)
    jobs = []
    for kind in controller_kinds():
        designs = list(dict.fromkeys(d for d, _, _ in cells if d.kind == kind))
        for stem, cs in _figures_of(st, f"fig_{kind}", conds) if designs else ():
            mine = {k: c for k, c in cells.items() if k[0] in designs and (k[1], k[2]) in cs}
            jobs.append((draw_trajectory, out, st, kind, designs, cs, mine, scenario, stem))
    return jobs


def trajectory_figures(res, out: Path, cells: dict | None = None, done=None, style="screen") -> dict[str, Path]:
    """fig_<kind>.png/.svg: rows = (y, u) per design of that kind, columns = (T_u, V) conditions; with
    style "column", one figure per condition, fig_<kind>_<Tu5_V1e-4>. done(label) is called after each
    figure is written (label: its files)."""
    return draw_figures(trajectory_jobs(res, out, cells, style), done)


def group_configs(g) -> list[tuple]:
    """The (design, V) pairs of a group's lanes, each once: a chunked study's LaneGrid's configs (its 10^6 lanes
    are not made), else found lane by lane."""
    if hasattr(g.lanes, "configs"):
        return list(g.lanes.configs)
    return list(dict.fromkeys((ln.design, ln.V) for ln in g.lanes))


def figure_count(res, style="screen") -> int:
    """How many figures (one counted output each, PNG + SVG) trajectory_figures + metrics_figure write."""
    st = _style(style)
    kinds = {d.kind for g in res.groups for d, _ in group_configs(g)}
    conds = {(g.timing.Tu_s, V) for g in res.groups for _, V in group_configs(g)}
    return (len(kinds) + 1) * (len(conds) if st.one_condition else 1)


def _percent_ticks(ax, smallest: float):
    from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator

    ticks = [s * v for s in (-1, 1) for v in (0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50) if v >= smallest] + [0.0]
    ax.yaxis.set_major_locator(FixedLocator(sorted(ticks)))
    ax.yaxis.set_minor_locator(NullLocator())
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))


MAX_FLIERS = 40  # dots per box beyond the whiskers, spread evenly over the sorted outliers (extremes included)


def _cohort_cells(res) -> dict:
    """{(T_u s, V): {design: lane indices of the cohort (nominal excluded)}} for every group of a study.

    A chunked study's lanes are a chunks.LaneGrid (configuration-major): its cells are index ranges,
    made without touching every lane; a plain list of lanes is walked lane by lane.
    """
    by_cell: dict = {}
    for g in res.groups:
        lanes = g.lanes
        if hasattr(lanes, "configs") and hasattr(lanes, "patients"):
            P = len(lanes.patients)
            coh = np.array([i for i, p in enumerate(lanes.patients) if p.id != NOMINAL.id], dtype=np.int64)
            if coh.size:
                for ci, (d, V) in enumerate(lanes.configs):
                    by_cell.setdefault((g.timing.Tu_s, V), {})[d] = ci * P + coh
            continue
        for i, ln in enumerate(lanes):
            if ln.patient.id != NOMINAL.id:
                by_cell.setdefault((g.timing.Tu_s, ln.V), {}).setdefault(ln.design, []).append(i)
    return by_cell


def box_stats(x, max_fliers: int = MAX_FLIERS) -> dict:
    """matplotlib boxplot statistics (whis=(5, 95)) of x, with at most max_fliers of the points beyond
    the whiskers: median, quartiles; whiskers at the most extreme points inside the 5-95 % percentiles;
    non-finite values dropped.  Time O(n log n) in numpy, drawing O(max_fliers): independent of the cohort."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if not x.size:
        nan = float("nan")
        return dict(med=nan, q1=nan, q3=nan, whislo=nan, whishi=nan, fliers=np.zeros(0), n_beyond=0)
    p5, q1, med, q3, p95 = np.percentile(x, (5, 25, 50, 75, 95))
    lo, hi = x[x >= p5].min(), x[x <= p95].max()
    fl = np.sort(x[(x < lo) | (x > hi)])
    n_beyond = fl.size
    if fl.size > max_fliers:
        fl = fl[np.unique(np.linspace(0, fl.size - 1, max_fliers).round().astype(np.int64))]
    return dict(med=med, q1=q1, q3=q3, whislo=lo, whishi=hi, fliers=fl, n_beyond=n_beyond)


def metrics_figure(res, out: Path, paper: dict | None = None, style="screen", done=None) -> dict[str, Path]:
    """fig_metrics.png/.svg: inaccuracy and bias distributions over the cohort per design, per (T_u, V);
    with style "column", one figure per condition, fig_metrics_<Tu5_V1e-4>. done(label) after each.

    Boxes: median, quartiles; whiskers 5-95 %; dots beyond (at most MAX_FLIERS per box, spread evenly
    over the sorted outliers, the extremes included), so the time does not grow with the cohort beyond
    the percentiles.  paper: {(kind, rho, KI, Tu_s, V): (inacc med, bias med)} draws the paper's Table 1
    medians as diamonds where the configuration is one it reported.
    """
    return draw_figures(metrics_jobs(res, out, paper, style), done)


_BOX_METRICS = (("inacc", "inaccuracy: median |PE| (%, log)"), ("bias", "bias: median PE (%, symlog)"))


def metrics_jobs(res, out: Path, paper: dict | None = None, style="screen") -> list[tuple]:
    """The jobs (draw_figures) of metrics_figure, each with its boxes' statistics (box_stats, computed here:
    a job carries no cohort-sized array)."""
    st = _style(style)
    by_cell = _cohort_cells(res)
    groups = {(g.timing.Tu_s, V): g for g in res.groups for _, V in group_configs(g)}
    designs = list(dict.fromkeys(d for c in by_cell.values() for d in c))
    boxes = {cond: {m: [(d, box_stats(np.asarray(groups[cond].metrics[m])[np.asarray(by_cell[cond][d])]))
                        for d in designs if d in by_cell[cond]] for m, _ in _BOX_METRICS} for cond in by_cell}
    return [(draw_metrics, out, st, cs, {c: boxes[c] for c in cs}, designs, paper, stem)
            for stem, cs in _figures_of(st, "fig_metrics", list(by_cell))]


def draw_metrics(out: Path, st: FigureStyle, conds: list, boxes: dict, designs: list, paper, stem: str) -> dict[str, Path]:
    """One metrics figure written as stem.png/.svg (a job of draw_figures); boxes: {cond: {metric: [(design,
    box_stats)]}}."""
    plt = _pyplot(st)
    return _saved(plt, _metrics_figure(plt, st, conds, boxes, designs, paper), out, stem)


def _metrics_figure(plt, st: FigureStyle, conds, boxes, designs, paper):
    from matplotlib.lines import Line2D

    width = (max(2.6, 0.62 * len(designs) + 0.5) * len(conds) + 0.6) if not st.one_condition else st.panel_w
    fig, axes = plt.subplots(2, len(conds), figsize=(width, 7.0 if not st.one_condition else 4.6),
                             squeeze=False, sharey="row")
    shown_paper = thinned = False
    for ci, cond in enumerate(conds):
        for ri, (m, label) in enumerate(_BOX_METRICS):
            ax = axes[ri, ci]
            ds, stats = [d for d, _ in boxes[cond][m]], [b for _, b in boxes[cond][m]]
            ax.bxp(stats, widths=0.6, patch_artist=True,
                   boxprops=dict(facecolor="0.85", edgecolor="k", lw=0.8),
                   medianprops=dict(color="k", lw=1.4), flierprops=dict(marker=".", ms=3, mec="0.4"))
            thinned = thinned or any(st_["n_beyond"] > st_["fliers"].size for st_ in stats)
            if m == "bias":
                ax.axhline(0.0, color=COL_SP, lw=0.8, ls="--", zorder=0)
            # logarithmic (bias: linear within +/-1 %): a poorly tracking design does not squash the rest
            if m == "inacc":
                ax.set_yscale("log")
            else:
                ax.set_yscale("symlog", linthresh=1.0, linscale=0.6)
            _percent_ticks(ax, 0.1 if m == "inacc" else 1.0)
            for j, d in enumerate(ds):
                ref = (paper or {}).get((d.kind, d.rho, d.KI or None, cond[0], cond[1]))
                if ref is not None:
                    ax.plot(j + 1, ref[ri], marker="D", color=COL_NOMINAL, ms=5, zorder=5)
                    shown_paper = True
            ax.set_xticks(range(1, len(ds) + 1), [design_label(d).replace(" ", "\n") for d in ds], fontsize=st.small)
            ax.grid(True, axis="y", lw=0.3, color="0.85")
            if ri == 0:
                ax.set_title(cond_label(*cond))
            if ci == 0:
                ax.set_ylabel(label if not st.one_condition else label.split(":")[0] + " (%)")
    handles = [Line2D([], [], color="k", lw=1.4, label="median over the cohort (box: 25-75 %, whiskers: 5-95 %)")]
    if thinned:
        handles.append(Line2D([], [], color="0.4", marker=".", ls="", label=f"beyond the whiskers (at most {MAX_FLIERS} "
                              "per box, spread evenly, extremes included)"))
    if shown_paper:
        handles.append(Line2D([], [], color=COL_NOMINAL, marker="D", ls="", label="paper's Table 1 median"))
    fig.legend(handles=handles, loc="lower center", ncol=len(handles) if not st.one_condition else 1, frameon=False)
    if not st.one_condition:
        fig.suptitle("Session metrics per design across the cohort (nominal excluded)", fontsize=12)
    lay_out(fig, rect=(0, 0.05 if not st.one_condition else 0.04 + 0.045 * len(handles), 1, 1))
    return fig
