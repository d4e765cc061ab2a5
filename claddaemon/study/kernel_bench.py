"""The CLAD benchmark's metrics (metrics.benchmark_metrics, issue #22) fused into the compiled lane loops
(issue #27): each loop (study/kernel.py, study/kernel_surface.py) calls block_bench on a block's buffers
(ticks, LB) before they are discarded, so no lane's trace is kept for them.

The same definitions as metrics.py, which stays the reference (the numpy engine, the daemon):

* the induction metrics over the ticks t < induction_end_min (a prefix 0..ki-1): TT, the nadir, US,
  ST10, ST20 (first hit, extreme, last tick outside the band);
* the band metrics over ticks ki..: MDPE, MDAPE, wobble, divergence by the kernels' fused metrics
  (kernel_metrics._block_metrics, called through its signature with window start ki), time in band
  (|y - y_sp| <= 0.2 y_sp + 1e-12 |y_sp|) and GS;
* the overdose metrics over the closed loop (ticks kc..), and each stimulus window's TTp/NADIRp/TTn/NADIRn.

Every threshold is computed once per plan by bench_plan with metrics.band_edges (the one statement of each), and
the kernel compares y with it, so that the counts, first times, extremes and medians are bitwise those of
metrics.py.  Two are sums in a different order (tick order here; pairwise or einsum in numpy):
divergence and dose_over_band_mg, within 1e-12 relative (tests/test_kernel_bench.py).
"""

from __future__ import annotations

import numpy as np

from claddaemon import metrics
from claddaemon.study.kernel_metrics import LB, _block_metrics, _metrics_scratch, njit

try:  # the per-row work as one vector of the LB lanes, in LLVM IR (as kernel_metrics' row ops: numba's own loops over
    # a row's 16 lanes compiled to scalar code, and a kept value `x if c else a[b]` to masked stores); the induction and
    # count passes loop over their ticks inside the IR, so that their accumulators stay in registers
    from llvmlite import ir
    from numba import types
    from numba.core import cgutils
    from numba.extending import intrinsic

    from claddaemon.study.kernel_metrics import _arrays, _c_arrays, _splat

    _F64 = ir.DoubleType()
    _VD = ir.VectorType(_F64, LB)

    def _bcast(builder, x):
        """A float64 value as a vector of LB copies."""
        v = builder.insert_element(ir.Constant(_VD, ir.Undefined), x, ir.Constant(ir.IntType(32), 0))
        return builder.shuffle_vector(v, ir.Constant(_VD, ir.Undefined),
                                      ir.Constant(ir.VectorType(ir.IntType(32), LB), [0] * LB))

    def _rowp(builder, arr, row):
        """Pointer to row `row` (an i64) of a (rows, LB) float64 array struct, as <LB x double>*."""
        off = builder.mul(row, ir.Constant(ir.IntType(64), LB))
        return builder.bitcast(builder.gep(arr.data, [off]), _VD.as_pointer())

    def _acc(builder, F, r, fn):
        """F[r] <- fn(F[r]) as one vector (r a Python int)."""
        p = _rowp(builder, F, ir.Constant(ir.IntType(64), r))
        builder.store(fn(builder.load(p, align=8)), p, align=8)

    def _least(builder, v, a):
        return builder.select(builder.fcmp_ordered("<", v, a), v, a)

    def _count(builder, c):
        return builder.select(c, _splat(_F64, 1.0), _splat(_F64, 0.0))

    def _ld(builder, arr, k):
        """arr[k] of a 1-D float64 array struct (k an i64)."""
        return builder.load(builder.gep(arr.data, [k]))

    def _i64(context, builder, sig, args, *idx):
        """The integer arguments args[i] as i64 values."""
        return [context.cast(builder, args[i], sig.args[i], types.int64) for i in idx]

    def _ticks(builder, k0, k1, F, rows, body):
        """Rows `rows` of F (vectors) through body(k, accs) -> accs for the ticks k = k0..k1-1 (i64), then back into
        F: the accumulators stay in registers over the loop (allocas, promoted), not stored each tick."""
        i64 = ir.IntType(64)
        ptrs = [cgutils.alloca_once_value(builder, builder.load(_rowp(builder, F, ir.Constant(i64, r)), align=8))
                for r in rows]
        with cgutils.for_range_slice(builder, k0, k1, ir.Constant(i64, 1)) as (k, _):
            for p, v in zip(ptrs, body(k, [builder.load(p) for p in ptrs])):
                builder.store(v, p)
        for p, r in zip(ptrs, rows):
            builder.store(builder.load(p), _rowp(builder, F, ir.Constant(i64, r)), align=8)

    def _ints(*ts):
        return all(isinstance(t, types.Integer) for t in ts)

    @intrinsic
    def _ind_rows(typingctx, Y, k1, s, T0, T1, T2, T3, T4, F):
        """_induction's ticks k = 0..k1-1 (T0..T4: bench_plan's rows TH[0..4]): with y = Y[k] (LB lanes), sy = s y:
        F[0] <- min(F[0], k if sy < s T0[k] else inf), F[1] <- sy if sy < F[1] (NaN skipped), F[2] += y finite,
        F[3] <- max(F[3], -1 if T1[k] < y < T2[k] else k), F[4] the same for T3, T4."""
        def codegen(context, builder, sig, args):
            a = _arrays(context, builder, sig, args)
            sv = _bcast(builder, args[2])

            def body(kk, acc):
                y = builder.load(_rowp(builder, a[0], kk), align=8)
                sy = builder.fmul(sv, y)
                fk = _bcast(builder, builder.sitofp(kk, _F64))
                thr = _bcast(builder, builder.fmul(args[2], _ld(builder, a[3], kk)))
                hit = builder.select(builder.fcmp_ordered("<", sy, thr), fk, _splat(_F64, np.inf))
                fin = builder.fcmp_ordered("==", builder.fsub(y, y), _splat(_F64, 0.0))
                out = [_least(builder, hit, acc[0]), _least(builder, sy, acc[1]),
                       builder.fadd(acc[2], _count(builder, fin))]
                for o, (lo, hi) in zip(acc[3:], ((a[4], a[5]), (a[6], a[7]))):
                    inside = builder.and_(builder.fcmp_ordered(">", y, _bcast(builder, _ld(builder, lo, kk))),
                                          builder.fcmp_ordered("<", y, _bcast(builder, _ld(builder, hi, kk))))
                    w = builder.select(inside, _splat(_F64, -1.0), fk)
                    out.append(builder.select(builder.fcmp_ordered(">", w, o), w, o))
                return out

            _ticks(builder, ir.Constant(ir.IntType(64), 0), *_i64(context, builder, sig, args, 1), a[8], range(5), body)
            return context.get_dummy_value()

        rows = ((t, types.float64, 1) for t in (T0, T1, T2, T3, T4))
        if not (_c_arrays((Y, types.float64, 2), (F, types.float64, 2), *rows) and _ints(k1)):
            return None
        return types.none(Y, k1, s, T0, T1, T2, T3, T4, F), codegen

    @intrinsic
    def _band_rows(typingctx, Y, k0, k1, SP, BW, F):
        """_counts' band test over the ticks k0..k1-1: F[0] += |Y[k] - SP[k]| <= BW[k] (LB lanes, in tick order)."""
        def codegen(context, builder, sig, args):
            a = _arrays(context, builder, sig, args)
            i64v = ir.VectorType(ir.IntType(64), LB)

            def body(kk, acc):
                y = builder.load(_rowp(builder, a[0], kk), align=8)
                d = builder.bitcast(builder.fsub(y, _bcast(builder, _ld(builder, a[3], kk))), i64v)
                ad = builder.bitcast(builder.and_(d, _splat(ir.IntType(64), 0x7FFFFFFFFFFFFFFF)), _VD)
                inb = builder.fcmp_ordered("<=", ad, _bcast(builder, _ld(builder, a[4], kk)))
                return [builder.fadd(acc[0], _count(builder, inb))]

            _ticks(builder, *_i64(context, builder, sig, args, 1, 2), a[5], (0,), body)
            return context.get_dummy_value()

        if not (_c_arrays((Y, types.float64, 2), (SP, types.float64, 1), (BW, types.float64, 1), (F, types.float64, 2))
                and _ints(k0, k1)):
            return None
        return types.none(Y, k0, k1, SP, BW, F), codegen

    @intrinsic
    def _over_rows(typingctx, Y, U, k0, k1, s, ED, F):
        """_counts' overdose test over the ticks k0..k1-1: d = s Y[k] < s ED[k]; F[1] += d, F[2] += U[k] where d (LB
        lanes, in tick order)."""
        def codegen(context, builder, sig, args):
            a = _arrays(context, builder, sig, args)
            sv = _bcast(builder, args[4])

            def body(kk, acc):
                y = builder.load(_rowp(builder, a[0], kk), align=8)
                u = builder.load(_rowp(builder, a[1], kk), align=8)
                edge = _bcast(builder, builder.fmul(args[4], _ld(builder, a[5], kk)))
                d = builder.fcmp_ordered("<", builder.fmul(sv, y), edge)
                return [builder.fadd(acc[0], _count(builder, d)),
                        builder.fadd(acc[1], builder.select(d, u, _splat(_F64, 0.0)))]

            _ticks(builder, *_i64(context, builder, sig, args, 2, 3), a[6], (1, 2), body)
            return context.get_dummy_value()

        if not (_c_arrays((Y, types.float64, 2), (U, types.float64, 2), (ED, types.float64, 1), (F, types.float64, 2))
                and _ints(k0, k1)):
            return None
        return types.none(Y, U, k0, k1, s, ED, F), codegen

    @intrinsic
    def _hit_row(typingctx, Y, k, s, thr, F):
        """_stimuli's tick k: sy = s Y[k]; F[0] <- min(F[0], k if sy < thr else inf), F[1] <- sy if sy < F[1] (NaN
        skipped), F[2] += sy is NaN (LB lanes)."""
        def codegen(context, builder, sig, args):
            a = _arrays(context, builder, sig, args)
            sy = builder.fmul(_bcast(builder, args[2]), builder.load(_rowp(builder, a[0], args[1]), align=8))
            fk = _bcast(builder, builder.sitofp(args[1], _F64))
            hit = builder.select(builder.fcmp_ordered("<", sy, _bcast(builder, args[3])), fk, _splat(_F64, np.inf))
            _acc(builder, a[4], 0, lambda t: _least(builder, hit, t))
            _acc(builder, a[4], 1, lambda e: _least(builder, sy, e))
            _acc(builder, a[4], 2, lambda c: builder.fadd(c, _count(builder, builder.fcmp_unordered("uno", sy, sy))))
            return context.get_dummy_value()

        if not _c_arrays((Y, types.float64, 2), (F, types.float64, 2)):
            return None
        return types.none(Y, k, s, thr, F), codegen

except ImportError:  # pragma: no cover - without numba the loops are not used
    pass

#: block_bench's columns; then DIST_COLS per stimulus window, as f"d{i}_{name}" (metrics.benchmark_metrics's keys)
BENCH_COLS = ("TT_min", "BIS_NADIR", "ST10_min", "ST20_min", "US", "MDPE", "MDAPE", "wobble", "divergence", "GS",
              "time_in_band_pct", "time_over_band_pct", "dose_over_band_mg")
DIST_COLS = ("TTp_min", "NADIRp", "TTn_min", "NADIRn")
DIST0, NDIST = len(BENCH_COLS), len(DIST_COLS)  # stimulus window i's columns: DIST0 + NDIST i + 0..NDIST-1
_TTN = DIST_COLS.index("TTn_min")  # the off-window pair (TTn_min, NADIRn) from here
#: bench_plan's threshold rows TH[0..9] (metrics.band_edges' names; y_sp: the set point itself)
_TH_ROWS = ("near10", "lo10", "hi10", "lo20", "hi20", "y_sp", "band20", "far20", "back_on", "back_off")


def bench_names(nd: int) -> tuple[str, ...]:
    """The columns of block_bench's output for nd stimulus windows."""
    return BENCH_COLS + tuple(f"d{i}_{k}" for i in range(nd) for k in DIST_COLS)


def _first(mask: np.ndarray, default: int) -> int:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else default


def _suffix(mask: np.ndarray, what: str) -> int:
    """The first index of a mask that is a suffix of the ticks (ValueError if it is not one)."""
    k = _first(mask, mask.size)
    if mask[:k].any() or not mask[k:].all():
        raise ValueError(f"the {what} window is not a suffix of the ticks")
    return k


def bench_plan(t, y_sp, induction_end_min: float, falling: bool, disturbances=(), closed_from_min: float = 0.0,
               mtrue: bool = False) -> tuple:
    """block_bench's plan argument for tick times t (ticks,) min and set point y_sp (ticks,) (metrics.benchmark_metrics'
    arguments; mtrue: the metrics on the true marker, else the measured one): (TH (10, ticks) thresholds, IV int64
    [ki, kc, falling, nd, mtrue], D (nd, 3) int64 ticks [on start, on end, off start], AB (nd, 2) the windows (min),
    t, thc (the band window's centred hours), FV [US's reference, tick length in min])."""
    t = np.ascontiguousarray(t, dtype=float)
    T = t.size
    sp = np.broadcast_to(np.asarray(y_sp, dtype=float), t.shape)
    ki = _suffix(~(t < induction_end_min), "band")  # induction: ticks 0..ki-1
    kc = _suffix(t >= closed_from_min, "closed-loop")
    e = dict(metrics.band_edges(sp, falling), y_sp=sp)  # the thresholds of metrics.induction_metrics, band_metrics, ...
    TH = np.empty((len(_TH_ROWS), T))
    for r, k in enumerate(_TH_ROWS):
        TH[r] = e[k]
    us_ref = np.nan
    if ki:
        us_ref = float(np.min(e["lo10"][:ki]) if falling else np.max(e["hi10"][:ki]))
    nd = len(disturbances)
    D = np.zeros((nd, 3), dtype=np.int64)
    AB = np.zeros((nd, 2))
    for i, (a, b) in enumerate(disturbances):
        on = (t >= a) & (t < b)
        ia = _first(on, 0)
        ib = ia + int(on.sum())
        if not on[ia:ib].all():
            raise ValueError("a stimulus window is not a run of ticks")
        D[i] = ia, ib, _suffix(t >= b, "stimulus")
        AB[i] = a, b
    th = t[ki:] / 60.0
    thc = th - th.mean() if T > ki else np.zeros(0)
    IV = np.array([ki, kc, int(falling), nd, int(mtrue)], dtype=np.int64)
    FV = np.array([us_ref, float(t[1] - t[0]) if T > 1 else 0.0])
    return TH, IV, D, AB, t, np.ascontiguousarray(thc), FV


def no_bench() -> tuple:
    """(BM, plan) for a loop that computes no benchmark metrics: no rows and no plan (the loop's specialisation
    without the benchmark code: kernel_bind)."""
    return np.empty((0, len(BENCH_COLS))), None


@njit(cache=True, nogil=True)
def bench_scratch(plan, T, keep, want, ms):
    """block_bench's buffers for a loop of T ticks: (the band window's _metrics_scratch, its metrics (LB, 8), the
    accumulators per lane (8, LB), copies of a block's marker and rate (ticks, LB) if keep (the loop's own metrics
    follow)).  want False (BM without rows): nothing allocated but the small buffers, ms (a _metrics_scratch the loop
    has anyway) stands in for the band window's."""
    TH, IV, D, AB, t, thc, FV = plan
    m = T - IV[0]
    c = T if keep and want else 0
    return (_metrics_scratch(m if m > 0 else 0, thc) if want else ms, np.empty((LB, 8)), np.empty((8, LB)),
            np.empty((c, LB)), np.empty((c, LB)))


@njit(cache=True, nogil=True)
def _induction(Y, nb, b0, BM, plan, F):
    """TT_min, BIS_NADIR, ST10_min, ST20_min, US (metrics.induction_metrics) over ticks 0..ki-1 into BM[ln, 0:5].
    Every lane loop stores each accumulator unconditionally (a min or max: a kept value as `x if c else a[b]`
    compiles to masked stores, 5-20x slower here); a rising marker is the falling one's mirror (-y: exact)."""
    TH, IV, D, AB, t, thc, FV = plan
    ki, falling = IV[0], IV[2] != 0
    s = 1.0 if falling else -1.0
    tt, ex, fin, o10, o20 = F[0], F[1], F[2], F[3], F[4]
    for b in range(nb):
        tt[b] = ex[b] = np.inf  # first tick past the near edge; the extreme of s y, NaN skipped (np.nanmin)
        fin[b] = 0.0  # finite values seen
        o10[b] = o20[b] = -1.0  # the last tick outside +-10 %, +-20 %
    _ind_rows(Y, ki, s, TH[0], TH[1], TH[2], TH[3], TH[4], F)
    for b in range(nb):
        ln = b0 + b
        BM[ln, 0] = t[int(tt[b])] if tt[b] < np.inf else np.nan
        nadir = s * ex[b] if fin[b] > 0.0 else np.nan
        BM[ln, 1] = nadir
        k10, k20 = int(o10[b]) + 1, int(o20[b]) + 1
        BM[ln, 2] = t[k10] if k10 < ki else np.nan
        BM[ln, 3] = t[k20] if k20 < ki else np.nan
        v = FV[0] - nadir if falling else nadir - FV[0]
        BM[ln, 4] = 0.0 if v <= 0.0 else v  # np.maximum(0, v): NaN stays NaN


@njit(cache=True, nogil=True)
def _counts(Y, UB, nb, b0, BM, plan, F):
    """time_in_band_pct (ticks ki..) and the overdose metrics (ticks kc..) into BM[ln, 10:13]."""
    TH, IV, D, AB, t, thc, FV = plan
    ki, kc, falling = IV[0], IV[1], IV[2] != 0
    T = Y.shape[0]
    s = 1.0 if falling else -1.0
    inb, deep, dose = F[0], F[1], F[2]
    for b in range(nb):
        inb[b] = deep[b] = dose[b] = 0.0  # in band, past the far edge, the dose given then (mg/min x ticks)
    _band_rows(Y, ki, T, TH[5], TH[6], F)
    _over_rows(Y, UB, kc, T, s, TH[7], F)
    m, nw = T - ki, T - kc
    for b in range(nb):
        ln = b0 + b
        BM[ln, 10] = 100.0 * (inb[b] / m) if m > 0 else np.nan
        BM[ln, 11] = 100.0 * deep[b] / nw if nw > 0 else np.nan
        BM[ln, 12] = dose[b] * FV[1]


@njit(cache=True, nogil=True)
def _stimuli(Y, nb, b0, BM, plan, F):
    """Each stimulus window's TTp_min, NADIRp, TTn_min, NADIRn (metrics.disturbance_metrics) into BM[ln, DIST0 + NDIST i
    + 0..3]: a forward pass over each window [a, b), one backward pass for every window's ticks from b on (the first hit
    after b as the least hit index, the extreme as a running one).  Mirrored as _induction (-y); np.min's NaN
    through a NaN count."""
    TH, IV, D, AB, t, thc, FV = plan
    falling, nd = IV[2] != 0, IV[3]
    T = Y.shape[0]
    hit, ex, nan = F[0], F[1], F[2]
    for i in range(nd):  # [a, b): y back past the near edge (falling: y < 1.1 y_sp), NADIRp its minimum
        s = 1.0 if falling else -1.0
        for b in range(nb):
            hit[b] = ex[b] = np.inf
            nan[b] = 0.0
        for k in range(D[i, 0], D[i, 1]):
            _hit_row(Y, k, s, s * TH[8, k], F)
        _record(BM, nb, b0, DIST0 + NDIST * i, D[i, 1] > D[i, 0], s, t, AB[i, 0], hit, ex, nan)
    if nd == 0:
        return
    s = -1.0 if falling else 1.0  # from b: y back above the far edge (falling: y > 0.9 y_sp), NADIRn its maximum
    for b in range(nb):
        hit[b] = ex[b] = np.inf
        nan[b] = 0.0
    k0 = T
    for i in range(nd):
        k0 = min(k0, D[i, 2])
        if D[i, 2] == T:
            _record(BM, nb, b0, DIST0 + NDIST * i + _TTN, False, s, t, AB[i, 1], hit, ex, nan)
    for k in range(T - 1, k0 - 1, -1):
        _hit_row(Y, k, s, s * TH[9, k], F)
        for i in range(nd):
            if D[i, 2] == k:
                _record(BM, nb, b0, DIST0 + NDIST * i + _TTN, True, s, t, AB[i, 1], hit, ex, nan)


@njit(cache=True, inline="always")
def _record(BM, nb, b0, c, any_, s, t, a, hit, ex, nan):
    """BM[ln, c] = the hit's time less a, BM[ln, c + 1] = the extreme (NaN if a NaN was seen or no ticks)."""
    for b in range(nb):
        BM[b0 + b, c] = t[int(hit[b])] - a if any_ and hit[b] < np.inf else np.nan
        BM[b0 + b, c + 1] = s * ex[b] if any_ and nan[b] == 0.0 else np.nan


@njit(cache=True, nogil=True)
def block_bench(YB, YTB, UB, nb, b0, BM, plan, bs):
    """metrics.benchmark_metrics of the block's lanes b0..b0+nb into BM[ln] (bench_names order): YB, YTB, UB (ticks, LB)
    the measured and the true marker and the rate (the marker IV[4] picks and UB are overwritten unless bs holds
    copies for the loop's own metrics); plan: bench_plan; bs: bench_scratch."""
    TH, IV, D, AB, t, thc, FV = plan
    ms, Mt, F, YC, UC = bs
    Y = YTB if IV[4] != 0 else YB
    T = Y.shape[0]
    ki = IV[0]
    if ki > 0:
        _induction(Y, nb, b0, BM, plan, F)
    else:
        for b in range(nb):
            BM[b0 + b, 0:5] = np.nan
    _counts(Y, UB, nb, b0, BM, plan, F)
    _stimuli(Y, nb, b0, BM, plan, F)
    if T - ki > 0:
        Yv, Uv = Y, UB
        if YC.shape[0] > 0:  # the loop's own metrics read the buffers after this
            YC[:, :] = Y
            UC[:, :] = UB
            Yv, Uv = YC, UC
        _block_metrics(Yv, Uv, nb, np.int64(0), TH[5], ki, thc, Mt, ms)  # (int64, not a literal 0: the loops' signature)
    for b in range(nb):
        ln = b0 + b
        if T - ki > 0:
            BM[ln, 5], BM[ln, 6], BM[ln, 7], BM[ln, 8] = Mt[b, 3], Mt[b, 4], Mt[b, 5], Mt[b, 6]
        else:
            BM[ln, 5] = BM[ln, 6] = BM[ln, 7] = BM[ln, 8] = np.nan
        tib = BM[ln, 10]
        BM[ln, 9] = (BM[ln, 6] + BM[ln, 7]) / tib if tib > 0.0 else (np.nan if tib != tib else np.inf)
