"""Entry points to the compiled kernels' metrics for tests and benchmarks (compiled per process: not cached,
so they can never run a stale copy of study/kernel_metrics.py's functions)."""

from __future__ import annotations

import numpy as np

from claddaemon.study.kernel_metrics import LB, _block_metrics, _metrics_scratch, _pick, njit
from claddaemon.study.kernel_bench import DIST0, NDIST, block_bench
from claddaemon.study.kernel_bind import loop_scratch


@njit(nogil=True)
def median(a, rs, hist):
    """np.median of a 1-d array (NaN -> NaN), a unchanged: median_finite after a NaN scan."""
    m = a.shape[0]
    for i in range(m):
        if np.isnan(a[i]):
            return np.nan
    return median_finite(a, rs, hist)


@njit(nogil=True)
def median_finite(a, rs, hist):
    """np.median of an array without NaN, as the kernels take it (kernel_metrics._pick: a sort or a radix select)."""
    return _pick(a, a.shape[0], a.shape[0] // 2, a.shape[0] % 2 == 0, rs, hist)


@njit(nogil=True)
def _load_block(Y, U, b0, YB, UB):
    """Lanes b0.. of ticks-first traces Y, U (ticks, n) into a block's buffers YB, UB (ticks, LB), as the kernels
    hold a block: the number of lanes loaded (<= LB)."""
    nb = min(LB, Y.shape[1] - b0)
    for k in range(Y.shape[0]):
        for b in range(nb):
            YB[k, b] = Y[k, b0 + b]
            UB[k, b] = U[k, b0 + b]
    return nb


@njit(nogil=True)
def fused_metrics(Y, U, ysp, k0, thc):
    """The kernels' fused metrics of ticks-first traces Y, U (ticks, n), in blocks of LB lanes as the kernels
    run them: (n, len(metrics.METRICS)) (tests and benchmarks; the kernels call _block_metrics)."""
    T, n = Y.shape
    M = np.empty((n, 8))
    ms = _metrics_scratch(T - k0, thc)
    YB = np.empty((T, LB))
    UB = np.empty((T, LB))
    for b0 in range(0, n, LB):
        nb = _load_block(Y, U, b0, YB, UB)
        _block_metrics(YB, UB, nb, b0, ysp, k0, thc, M, ms)
    return M


@njit(nogil=True)
def bench_metrics(Y, U, plan):
    """The kernels' fused benchmark metrics (kernel_bench.block_bench) of ticks-first traces Y, U (ticks, n) and a
    kernel_bench.bench_plan, in blocks of LB lanes as the loops run them: (n, columns) (tests and benchmarks)."""
    T, n = Y.shape
    BM = np.empty((n, DIST0 + NDIST * plan[1][3]))
    bs = loop_scratch(plan, T, False, True, None)  # (the loops' own binding: its stand-in band scratch)
    YB = np.empty((T, LB))
    UB = np.empty((T, LB))
    for b0 in range(0, n, LB):
        nb = _load_block(Y, U, b0, YB, UB)
        block_bench(YB, YB, UB, nb, b0, BM, plan, bs)
    return BM
