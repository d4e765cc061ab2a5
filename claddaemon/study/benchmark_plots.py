"""The benchmark's figures: marker and rate bands over time per design with the stimulation profile
marked (fig_bands), and the distribution of each metric per design (fig_metrics).  PNG + SVG,
through study/plots.py's figure style, layout and saving (plots.lay_out: one crop for both formats)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .plots import _pyplot, _saved, design_label, lay_out

BOX_METRICS = ("TT_min", "BIS_NADIR", "ST10_min", "ST20_min", "US", "MDAPE", "wobble", "GS", "time_in_band_pct")


def band_figure(res, out: Path) -> dict[str, Path]:
    """Per design (columns): the marker's median, 25-75 % and 5-95 % bands over the kept patients
    with the set point and its +/-10 % and +/-20 % bands, the profile shaded where it is non-zero;
    under it the applied rate's bands."""
    plt = _pyplot()
    D = len(res.designs)
    fig, axes = plt.subplots(2, D, figsize=(4.2 * D, 5.6), sharex=True, squeeze=False)
    t = res.t
    prof = res.scenario.profile(t)
    unit = "BIS" if res.falling else "marker (0-1)"
    for i, d in enumerate(res.designs):
        for row, (A, lab) in enumerate(((res.Y[i], unit), (res.U[i], "rate (mg/min)"))):
            ax = axes[row, i]
            p5, p25, p50, p75, p95 = np.percentile(A, [5, 25, 50, 75, 95], axis=0)
            ax.fill_between(t, p5, p95, color="0.82", lw=0, label="5-95 %")
            ax.fill_between(t, p25, p75, color="0.62", lw=0, label="25-75 %")
            ax.plot(t, p50, color="k", lw=0.9, label=f"median (n = {A.shape[0]})")
            if row == 0:
                ax.plot(t, res.y_sp, color="tab:red", ls="--", lw=1.0, label="set point")
                for f, ls in ((0.1, ":"), (0.2, "-.")):
                    ax.plot(t, res.y_sp * (1 + f), color="tab:red", ls=ls, lw=0.6)
                    ax.plot(t, res.y_sp * (1 - f), color="tab:red", ls=ls, lw=0.6,
                            label=f"+/-{100 * f:g} %" if i == 0 else None)
                ax.set_title(design_label(d), loc="left")
            on = prof != 0
            if on.any():
                lo, hi = ax.get_ylim()
                ax.fill_between(t, lo, hi, where=on, color="tab:orange", alpha=0.12, lw=0,
                                label=f"profile {res.scenario.disturbance_profile} active")
                ax.set_ylim(lo, hi)
                if row == 0:
                    tw = ax.twinx()
                    tw.plot(t, prof, color="tab:orange", lw=0.8)
                    tw.set_ylabel("stimulus (marker units)", color="tab:orange", fontsize=7)
                    tw.tick_params(labelsize=7, colors="tab:orange")
            ax.set_ylabel(lab)
            ax.grid(True, lw=0.3, color="0.85")
            ax.margins(x=0)
            if row == 1:
                ax.set_xlabel("time (min)")
    axes[0, 0].legend(loc="best", fontsize=7)
    fig.suptitle(f"benchmark: {len(res.patients)} patients, profile {res.scenario.disturbance_profile or 'none'}, "
                 f"monitor {res.scenario.monitor} (bands over the first {res.Y.shape[1]} patients)", fontsize=9)
    lay_out(fig, rect=(0, 0, 1, 1))  # tight_layout and the crop, measured once for the PNG and the SVG
    return _saved(plt, fig, out, "fig_bands")


def metric_figure(res, out: Path) -> dict[str, Path]:
    """One panel per metric: a box per design over all patients (finite values), NaN counts noted."""
    plt = _pyplot()
    names = [k for k in BOX_METRICS if k in res.metrics]
    cols = 3
    rows = -(-len(names) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.0 * cols, 2.6 * rows), squeeze=False)
    labels = [design_label(d) for d in res.designs]
    for ax, k in zip(axes.flat, names):
        data, notes = [], []
        for i in range(len(res.designs)):
            v = res.metrics[k][i]
            f = v[np.isfinite(v)]
            data.append(f if f.size else np.array([np.nan]))
            notes.append(v.size - f.size)
        ax.boxplot(data, showfliers=True, flierprops={"markersize": 2, "alpha": 0.4})
        ax.set_xticks(range(1, len(labels) + 1), [lab + (f"\n({n} NaN)" if n else "") for lab, n in zip(labels, notes)],
                      fontsize=7)
        ax.set_title(k, loc="left")
        ax.grid(True, axis="y", lw=0.3, color="0.85")
    for ax in list(axes.flat)[len(names):]:
        ax.set_visible(False)
    fig.suptitle(f"benchmark metrics over {len(res.patients)} patients per design", fontsize=9)
    lay_out(fig, rect=(0, 0, 1, 1))
    return _saved(plt, fig, out, "fig_metrics")
