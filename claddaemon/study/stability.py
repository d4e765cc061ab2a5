"""The sampled closed loop of each design of a study (issue #20): checked, marked, drawn.

The daemon refuses a design whose linearised sampled loop at T_u is not stable with margin
(control.sampled, claddaemon.build.check_sampled_loop); the study runs it (it is research)
but marks its rows in table1.md, warns, and draws the spectral radius of every design over
T_u (fig_stability.png/svg) with the study's own T_u marked and its cohort's median
inaccuracy beside it.  The figure shows the upper gain margin (the largest plant-gain multiplier
the loop stays stable for; 0 = unstable at the nominal gain): the spectral radius of every stable
design is ~0.9997 (the slow PK mode), which would not show where a design stops being stable.
"""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import numpy as np

from ..control import sampled
from ..control.design import ControllerDesign, DesignBasis, build_controllers

log = logging.getLogger(__name__)


@functools.lru_cache(maxsize=2048)
def _controller(design: ControllerDesign, Tu_s: float, basis: DesignBasis, V: float, estimator: str = "steady",
                Ty_s: float | None = None):
    Tu = Tu_s / 60.0
    est = estimator if design.spec.uses_estimator else "steady"
    [(ctrl, _)] = build_controllers([design], Tu, Tu if Ty_s is None else Ty_s / 60.0, V, [basis.u_max], basis, est)
    return ctrl


@functools.lru_cache(maxsize=2048)
def design_margin(design: ControllerDesign, Tu_s: float, basis: DesignBasis, V: float = 1e-6) -> float:
    """The upper gain margin of the design's sampled loop at T_u (s) (control.sampled.upper_gain_margin)."""
    c = _controller(design, Tu_s, basis, V)
    return sampled.upper_gain_margin(c, _model(c, basis), Tu_s / 60.0)


@functools.lru_cache(maxsize=2048)
def design_check(design: ControllerDesign, Tu_s: float, basis: DesignBasis, V: float = 1e-6,
                 estimator: str = "steady", Ty_s: float | None = None, setpoints: tuple = ()) -> sampled.SampledCheck:
    """The sampled-loop check of one design at T_u (s) as the study's engine runs it (the law on the held sample
    every tick when T_y (s) differs); an EKF / UKF (`estimator`) at each of `setpoints`."""
    c = _controller(design, Tu_s, basis, V, estimator, Ty_s)
    return sampled.check(c, _model(c, basis), Tu_s / 60.0, design.label, Ty=None if Ty_s is None else Ty_s / 60.0,
                         setpoints=setpoints if estimator != "steady" else (), hold=False)


def _model(ctrl, basis: DesignBasis):
    """The plant of the check (sampled.check_plant: a marker delay as lags)."""
    return sampled.check_plant(ctrl, basis.model)


def row_checks(rows: list[dict], designs: dict, basis: DesignBasis, estimator: str = "steady",
               Ty_s: float | None = None, setpoints: tuple = ()) -> dict[tuple, sampled.SampledCheck]:
    """{(design label, T_u s): check} for the designs of table rows; designs: {label: ControllerDesign}; the
    study's estimator, monitor period and closed-loop set points (design_check)."""
    out = {}
    for r in rows:
        label = r.get("design") or _row_label(r)
        d = designs.get(label)
        if d is not None:
            Tu = float(r["Tu_s"])
            ty = None if Ty_s is None or abs(Ty_s - Tu) < 1e-9 else Ty_s
            out[(label, Tu)] = design_check(d, Tu, basis, estimator=estimator, Ty_s=ty, setpoints=setpoints)
    return out


def _row_label(r: dict) -> str:
    return f"{r['controller']}|{r['rho']}|{r['KI']}"


def design_index(designs) -> dict:
    """{row label: design} matching _row_label / the "design" cell of table rows."""
    from .runner import needs_design_column

    out = {}
    for d in designs:
        label = d.label if needs_design_column(d) else _row_label(
            {"controller": d.kind, "rho": d.rho if d.rho is not None else "", "KI": d.KI if d.KI else ""})
        out[label] = d
    return out


def markdown(checks: dict) -> str:
    """The table1.md section: one line if every design is stable with margin, else each one that is not."""
    bad = [c for c in checks.values() if c.checked and not c.ok]
    unchecked = sorted({c.label for c in checks.values() if not c.checked})
    lines = ["\n## Sampled closed loop (linearised, with the hold and the estimator)\n"]
    if not bad:
        worst = max((c.radius_margin for c in checks.values() if c.checked), default=float("nan"))
        lines.append(f"Every design is stable with margin at its T_u (largest spectral radius {worst:.4f}, "
                     "plant gains x0.5..x2; control/sampled.py).")
    else:
        lines.append("Rows marked **unstable** (or *no margin*) ran a design the daemon refuses at that T_u "
                     "(exit 2): their numbers are those of a loop that is not stable with margin.\n")
        lines += ["| design | T_u (s) | spectral radius | over gains x0.5..x2 | verdict |", "|---|---|---|---|---|"]
        for c in sorted(bad, key=lambda c: (c.label, c.Tu_s)):
            lines.append(f"| {c.label} | {c.Tu_s:g} | {c.radius:.4f} | {c.radius_margin:.4f} | "
                         f"{'unstable' if not c.stable else 'no 6 dB margin'} |")
    if unchecked:
        lines.append(f"\nNot checked (no loop model for the kind): {', '.join(unchecked)}.")
    return "\n".join(lines) + "\n"


def warn(checks: dict) -> list[str]:
    """Warnings for the designs that are not stable with margin (logged; returned for the CLI)."""
    out = [f"warning: {c.message()}: the daemon refuses it; the study runs it (marked in table1.md)"
           for c in checks.values() if c.checked and not c.ok]
    for w in out:
        log.warning("%s", w)
    return out


def stability_figure(designs, basis: DesignBasis, run_Tus: list[float], rows: list[dict], out: Path,
                     grid_s=None) -> dict[str, Path]:
    """fig_stability: spectral radius over T_u per design (left) and the cohort's median inaccuracy at the
    study's T_u (right), the unstable region shaded."""
    from .plots import _pyplot, _saved, design_label, lay_out

    plt = _pyplot()
    grid = np.asarray(grid_s if grid_s is not None else np.arange(2.0, 30.01, 1.0))
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 3.8))
    idx = design_index(designs)
    lo, hi = 0.5, 100.0
    for label, d in idx.items():
        gm = np.array([design_margin(d, float(T), basis) for T in grid])
        line, = ax.plot(grid, np.clip(np.where(gm > 0, gm, lo), lo, hi), lw=1.0, label=design_label(d))
        pts = [(T, design_margin(d, float(T), basis)) for T in run_Tus]
        ax.plot([p[0] for p in pts], [min(max(p[1], lo), hi) if p[1] > 0 else lo for p in pts], "o", ms=3.5,
                color=line.get_color())
        mine = sorted(((float(x["Tu_s"]), x["inacc_med"]) for x in rows
                       if (x.get("design") or _row_label(x)) == label), key=lambda p: p[0])
        if mine:
            by_T: dict = {}
            for T, v in mine:
                by_T.setdefault(T, []).append(v)
            Ts = sorted(by_T)
            bx.plot(Ts, [max(by_T[T]) for T in Ts], "o-", ms=3.5, lw=0.9, color=line.get_color())
    ax.set_yscale("log")
    ax.set_ylim(lo, hi * 1.2)
    ax.axhspan(lo, 1.0, color="#f4d6d6", zorder=0)
    ax.axhspan(1.0, sampled.GAIN_MARGIN, color="#fbeed5", zorder=0)
    ax.axhline(sampled.GAIN_MARGIN, color="k", lw=0.6, ls="--")
    ax.text(0.98, 0.03, "unstable at the nominal gain (drawn at 0.5)", transform=ax.transAxes, ha="right",
            va="bottom", fontsize=7, color="0.3")
    ax.text(0.98, 0.30, f"stable, margin < x{sampled.GAIN_MARGIN:g}: refused by the daemon", transform=ax.transAxes,
            ha="right", va="bottom", fontsize=7, color="0.3")
    ax.set_xlabel("T_u (s)")
    ax.set_ylabel("upper gain margin of the sampled loop (x plant gain)")
    ax.set_title("linearised sampled loop (>= 100 drawn at 100)", loc="left")
    ax.grid(True, lw=0.3, color="0.85")
    ax.legend(fontsize=7, loc="center left")
    bx.set_xlabel("T_u (s)")
    bx.set_ylabel("median inaccuracy % (worst V)")
    bx.set_yscale("log")
    bx.set_title("this study: cohort median inaccuracy", loc="left")
    bx.grid(True, lw=0.3, color="0.85")
    lay_out(fig)
    return _saved(plt, fig, out, "fig_stability")
