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
    """The metrics on the lanes-first layout: y, u (n, ticks) (each lane's trace one contiguous
    row); y_sp (ticks,) or (n, ticks); window (ticks,) bool.

    The medians are in-place partitions of rows (_median_rows), after the order-dependent
    divergence has been taken: 5-8x faster than np.median on ticks-first arrays, with the same
    values (equal to np.median's, tested).
    """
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
    th = np.asarray(t, dtype=float)[w] / 60.0
    thc = th - th.mean()
    # einsum, not ape @ thc: a BLAS product may round a row differently with the number of rows
    divergence = (np.einsum("ij,j->i", ape, thc) - ape.mean(axis=1) * thc.sum()) / (thc ** 2).sum()
    time_in_band = 100.0 * np.count_nonzero(ape <= 10.0, axis=1) / ape.shape[1]
    mdape = _median_rows(ape)  # reorders ape and pe within rows: only order-free statistics below
    mdpe = _median_rows(pe)
    pe -= mdpe[:, None]
    np.abs(pe, out=pe)
    wobble = _median_rows(pe)
    return {
        "inacc": mdape, "bias": mdpe, "uavg": np.mean(u, axis=1),
        "mdpe": mdpe, "mdape": mdape, "wobble": wobble, "divergence": divergence,
        "time_in_band": time_in_band,
    }


def _median_rows(a: np.ndarray) -> np.ndarray:
    """np.median(a, axis=1), partitioning a's rows in place (NaN in a row gives NaN, as np.median)."""
    m = a.shape[1]
    if m == 0:
        return np.full(a.shape[0], np.nan)
    h = m // 2
    bad = np.isnan(a).any(axis=1)
    a.partition(h, axis=1)  # one kth: several are many times slower
    med = a[:, h].copy() if m % 2 else (a[:, :h].max(axis=1) + a[:, h]) / 2.0
    med[bad] = np.nan
    return med
