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
    if not w.any():  # e.g. an induction-only protocol: no maintenance window, NaN without numpy's warnings
        nan = np.full(y.shape[0], np.nan)
        return {"inacc": nan, "bias": nan.copy(), "uavg": np.mean(u, axis=1), "mdpe": nan.copy(),
                "mdape": nan.copy(), "wobble": nan.copy(), "divergence": nan.copy(), "time_in_band": nan.copy()}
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
    with np.errstate(divide="ignore", invalid="ignore"):  # a one-tick window: no slope, NaN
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


# --- The CLAD benchmark metrics (Ionescu et al. 2008; Varvel et al. 1992; Puri et al. 2016) -----------
#
# Definitions (docs/benchmark.md), on a marker y against a target y_sp with a band of half-width
# h10 = 10 % of the target (5 BIS at 50) and h20 = 20 % (10 BIS at 50); `falling` markers (BIS) go
# down as the drug acts, rising ones (the paper's 0-1 marker) up:
#   TT_min     first tick time at which y has crossed the near edge of the +/-h10 band (BIS < 55);
#   BIS_NADIR  the extreme of y over the induction window (BIS: its minimum);
#   US         undershoot past the far edge: max(0, (y_sp - h10) - nadir) (BIS: max(0, 45 - nadir));
#   ST10_min / ST20_min   the first tick time from which y stays strictly inside +/-h10 / +/-h20
#              to the end of the window (NaN if the last tick is outside);
#   time_in_band_pct      % of window ticks with |y - y_sp| <= h20 (BIS 40-60);
#   GS         global score (MDAPE + wobble) / time_in_band_pct (lower is better);
#   per disturbance window [a, b) (a stimulus raising BIS):  TTp_min = first tick t >= a with y back
#              inside the near edge, minus a; NADIRp = min y over [a, b); TTn_min = first tick t >= b
#              with y above y_sp - h10, minus b; NADIRn = max y over [b, end).
#   time_over_band_pct    % of the closed-loop ticks with y past the far edge of the +/-h20 band on the
#              drug's side (BIS < 40 at 50: too deep; the paper's rising marker: y > 1.2 y_sp);
#   dose_over_band_mg     the drug given (mg) during those ticks (u x tick length).
# All take lanes-first traces y (n, ticks) and tick times t (ticks,) in min.

INDUCTION_WINDOW_MIN = 10.0  # the induction metrics' window: the first 10 min (PAS 1.0.0 'total' phase)
BENCH_METRICS = ("TT_min", "BIS_NADIR", "ST10_min", "ST20_min", "US", "MDPE", "MDAPE", "wobble",
                 "divergence", "GS", "time_in_band_pct")
OVERDOSE_METRICS = ("time_over_band_pct", "dose_over_band_mg")


def band_edges(y_sp, falling: bool = True) -> dict[str, np.ndarray]:
    """The thresholds the benchmark metrics compare a marker with, for a set point y_sp (scalar or array), each
    stated only here (the compiled loops' plan, study/kernel_bench.bench_plan, takes them from this):
    near10 TT's near edge (falling: y_sp + 0.1 y_sp, y below it); lo10, hi10 and lo20, hi20 ST10's and ST20's open
    bands, y_sp -/+ 0.1 y_sp and 0.2 y_sp; band20 time in band's half-width, 0.2 y_sp + 1e-12 |y_sp| (|y - y_sp| <=
    it); far20 the overdose edge (falling: 0.8 y_sp, y below it); back_on TTp's edge (falling: 1.1 y_sp, y below),
    back_off TTn's (falling: 0.9 y_sp, y above).  A rising marker's are the mirror images."""
    sp = np.asarray(y_sp, dtype=float)
    h10, h20 = 0.1 * sp, 0.2 * sp
    s = 1.0 if falling else -1.0
    return {"near10": sp + h10 if falling else sp - h10, "lo10": sp - h10, "hi10": sp + h10, "lo20": sp - h20,
            "hi20": sp + h20, "band20": 0.2 * sp + 1e-12 * np.abs(sp), "far20": sp * (0.8 if falling else 1.2),
            "back_on": sp * (1 + s * 0.1), "back_off": sp * (1 - s * 0.1)}


def _rows(y) -> np.ndarray:
    y = np.asarray(y, dtype=float)
    return y[None, :] if y.ndim == 1 else y


def _nan_extreme(y, fn) -> np.ndarray:
    """fn (np.nanmin / np.nanmax) of each row, NaN for an all-NaN or empty row (no warning)."""
    if y.shape[1] == 0:
        return np.full(y.shape[0], np.nan)
    ok = np.isfinite(y).any(axis=1)
    out = np.full(y.shape[0], np.nan)
    if ok.any():
        out[ok] = fn(y[ok], axis=1)
    return out


def first_time(t, mask) -> np.ndarray:
    """t of the first True of each row of mask (n, ticks); NaN where a row has none."""
    mask = np.asarray(mask, dtype=bool)
    any_ = mask.any(axis=1)
    idx = mask.argmax(axis=1)
    return np.where(any_, np.asarray(t, dtype=float)[idx], np.nan)


def settling_time(t, y, lo, hi) -> np.ndarray:
    """First t from which each row of y (n, ticks) stays strictly inside (lo, hi) to its end
    (Ionescu 2008's ST); NaN if the last tick is outside.  lo, hi: scalars or (ticks,)."""
    y = _rows(y)
    t = np.asarray(t, dtype=float)
    out_ = ~((y > lo) & (y < hi))
    T = y.shape[1]
    last_out = T - 1 - out_[:, ::-1].argmax(axis=1)  # index of the last tick outside
    any_out = out_.any(axis=1)
    k = np.where(any_out, last_out + 1, 0)
    return np.where(k < T, t[np.minimum(k, T - 1)], np.nan)


def induction_metrics(t, y, y_sp, falling: bool = True) -> dict[str, np.ndarray]:
    """TT_min, BIS_NADIR, ST10_min, ST20_min, US over the ticks given (the induction window).

    t (ticks,) min; y (n, ticks) or (ticks,); y_sp scalar or (ticks,).  For a falling marker the
    nadir is the minimum and the near edge is y_sp + h10; for a rising one the mirror image.  No ticks (an
    induction window ending at or before the first tick): NaN for all five, as in the compiled loops.
    """
    y = _rows(y)
    if y.shape[1] == 0:  # no crossing, extreme or settling to measure (argmax and min of nothing would raise)
        return {k: np.full(y.shape[0], np.nan) for k in ("TT_min", "BIS_NADIR", "ST10_min", "ST20_min", "US")}
    e = band_edges(y_sp, falling)
    if falling:
        tt = first_time(t, y < e["near10"])
        nadir = _nan_extreme(y, np.nanmin)
        us = np.maximum(0.0, np.min(e["lo10"]) - nadir)
    else:
        tt = first_time(t, y > e["near10"])
        nadir = _nan_extreme(y, np.nanmax)
        us = np.maximum(0.0, nadir - np.max(e["hi10"]))
    return {"TT_min": tt, "BIS_NADIR": nadir, "ST10_min": settling_time(t, y, e["lo10"], e["hi10"]),
            "ST20_min": settling_time(t, y, e["lo20"], e["hi20"]), "US": us}


def disturbance_metrics(t, y, y_sp, a: float, b: float, falling: bool = True) -> dict[str, np.ndarray]:
    """Response to one stimulus window [a, b) min (PAS 1.0.0's 'maintenance' definitions,
    Ionescu 2008): TTp_min, NADIRp, TTn_min, NADIRn (see the module notes).  A rising marker is
    the mirror image (NADIRp the maximum over [a, b), NADIRn the minimum after b)."""
    y = _rows(y)
    t = np.asarray(t, dtype=float)
    sp = np.broadcast_to(np.asarray(y_sp, dtype=float), t.shape)
    on = (t >= a) & (t < b)
    off = t >= b
    s = 1.0 if falling else -1.0
    e = band_edges(sp, falling)
    nan = np.full(y.shape[0], np.nan)
    yp, yn = y[:, on], y[:, off]
    out = {"TTp_min": nan.copy(), "NADIRp": nan.copy(), "TTn_min": nan.copy(), "NADIRn": nan.copy()}
    if yp.shape[1]:
        out["TTp_min"] = first_time(t[on], s * yp < s * e["back_on"][on]) - a
        out["NADIRp"] = yp.min(axis=1) if falling else yp.max(axis=1)
    if yn.shape[1]:
        out["TTn_min"] = first_time(t[off], s * yn > s * e["back_off"][off]) - b
        out["NADIRn"] = yn.max(axis=1) if falling else yn.min(axis=1)
    return out


def band_metrics(t, y, y_sp, u, window) -> dict[str, np.ndarray]:
    """MDPE, MDAPE, wobble, divergence (lane_metrics over `window`), time_in_band_pct (|y - y_sp|
    <= 20 % of y_sp: BIS 40-60 at 50) and GS = (MDAPE + wobble) / time_in_band_pct."""
    y = _rows(y)
    u = _rows(u)
    w = np.asarray(window, dtype=bool)
    sp = np.broadcast_to(np.asarray(y_sp, dtype=float), np.shape(t))
    m = lane_metrics(t, y, sp, u, w)
    inb = np.abs(y[:, w] - sp[w]) <= band_edges(sp[w])["band20"]
    tib = 100.0 * inb.mean(axis=1) if w.any() else np.full(y.shape[0], np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        gs = np.where(tib > 0, (m["mdape"] + m["wobble"]) / tib, np.where(np.isnan(tib), np.nan, np.inf))
    return {"MDPE": m["mdpe"], "MDAPE": m["mdape"], "wobble": m["wobble"], "divergence": m["divergence"],
            "GS": gs, "time_in_band_pct": tib}


def overdose_metrics(t, y, y_sp, u, window, falling: bool = True) -> dict[str, np.ndarray]:
    """time_over_band_pct and dose_over_band_mg (see the module notes) over the ticks of `window`.

    t (ticks,) min, evenly spaced; y, u (n, ticks) (u in mg/min, held over each tick); y_sp scalar or
    (ticks,).  The far edge is 20 % of y_sp past it (BIS 40 at 50), the band of time_in_band_pct."""
    y, u = _rows(y), _rows(u)
    t = np.asarray(t, dtype=float)
    w = np.asarray(window, dtype=bool)
    sp = np.broadcast_to(np.asarray(y_sp, dtype=float), t.shape)
    edge = band_edges(sp, falling)["far20"]
    deep = (y < edge) if falling else (y > edge)
    deep &= w
    dt = float(t[1] - t[0]) if t.size > 1 else 0.0
    n_w = int(w.sum())
    pct = 100.0 * deep.sum(axis=1) / n_w if n_w else np.full(y.shape[0], np.nan)
    return {"time_over_band_pct": pct, "dose_over_band_mg": np.where(deep, u, 0.0).sum(axis=1) * dt}


def benchmark_metrics(t, y, y_sp, u, induction_end_min: float = INDUCTION_WINDOW_MIN, falling: bool = True,
                      disturbances: tuple = (), closed_from_min: float = 0.0) -> dict[str, np.ndarray]:
    """The benchmark's metric set for lanes y, u (n, ticks): induction metrics over t <
    induction_end_min, the band metrics over t >= induction_end_min, the overdose metrics over the
    closed loop (t >= closed_from_min: the scenario's open-loop induction left out), and for each
    stimulus window (a, b) in `disturbances` its TTp/TTn/nadirs as `d{i}_TTp_min` etc."""
    y = _rows(y)
    t = np.asarray(t, dtype=float)
    sp = np.broadcast_to(np.asarray(y_sp, dtype=float), t.shape)
    ind = t < induction_end_min
    out = induction_metrics(t[ind], y[:, ind], sp[ind], falling)
    out |= band_metrics(t, y, sp, u, ~ind)
    out |= overdose_metrics(t, y, sp, u, t >= closed_from_min, falling)
    for i, (a, b) in enumerate(disturbances):
        out |= {f"d{i}_{k}": v for k, v in disturbance_metrics(t, y, sp, a, b, falling).items()}
    return out
