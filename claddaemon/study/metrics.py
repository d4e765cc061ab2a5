"""Session performance metrics (paper Sec. 3.2; Varvel et al. 1992).

PE_k = 100 (y_k - y_sp,k) / y_sp,k over the metric window (closed-loop ticks).
inacc = median |PE| (paper's epsilon_I, = Varvel MDAPE); bias = median PE
(epsilon_B, = MDPE); wobble = median |PE - MDPE|; divergence = least-squares
slope of |PE| against time, in % per hour; time_in_band = % of window ticks
with |PE| <= 10 %; uavg = mean applied rate over the whole session (mg/min).
session_metrics takes ticks x lanes (the daemon, the numpy engine); lane_metrics lanes x ticks.
"""

from __future__ import annotations

import numpy as np

METRICS = ("inacc", "bias", "uavg", "mdpe", "mdape", "wobble", "divergence", "time_in_band")


def session_metrics(t, y, y_sp, u, window) -> dict[str, np.ndarray]:
    """t (ticks,) min; y (ticks, n) marker; y_sp (ticks,) or (ticks, n); u (ticks, n) mg/min;
    window (ticks,) bool: ticks that count for the PE metrics.  (Ticks-first wrapper of lane_metrics.)"""
    y = np.asarray(y, dtype=float)
    u = np.asarray(u, dtype=float)
    single = y.ndim == 1
    ysp = np.asarray(y_sp, dtype=float)
    if single:
        y, u = y[None, :], u[None, :]
    else:
        y, u = np.ascontiguousarray(y.T), np.ascontiguousarray(u.T)
        if ysp.ndim == 2:
            ysp = np.ascontiguousarray(ysp.T)
    out = lane_metrics(t, y, ysp, u, window)
    if single:
        out = {k: float(v[0]) for k, v in out.items()}
    return out


def lane_metrics(t, y, y_sp, u, window) -> dict[str, np.ndarray]:
    """The metrics on the lanes-first layout: y, u (n, ticks) C-contiguous (each lane's trace one
    contiguous row: the medians partition rows in place, 2-3x faster than ticks-first);
    y_sp (ticks,) or (n, ticks); window (ticks,) bool."""
    y = np.asarray(y, dtype=float)
    u = np.asarray(u, dtype=float)
    w = np.asarray(window, dtype=bool)
    ysp = np.asarray(y_sp, dtype=float)
    ysp_w = ysp[..., w]
    pe = y[:, w]
    pe -= ysp_w
    pe *= 100.0
    pe /= ysp_w
    ape = np.abs(pe)
    mdpe = np.median(pe, axis=1)
    mdape = np.median(ape, axis=1)
    pe -= mdpe[:, None]
    np.abs(pe, out=pe)
    wobble = np.median(pe, axis=1)
    th = np.asarray(t, dtype=float)[w] / 60.0
    thc = th - th.mean()
    divergence = (ape @ thc - ape.mean(axis=1) * thc.sum()) / (thc ** 2).sum()
    return {
        "inacc": mdape, "bias": mdpe, "uavg": np.mean(u, axis=1),
        "mdpe": mdpe, "mdape": mdape, "wobble": wobble, "divergence": divergence,
        "time_in_band": 100.0 * np.count_nonzero(ape <= 10.0, axis=1) / ape.shape[1],
    }
