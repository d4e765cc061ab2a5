"""The study kernels' fused session metrics (metrics.lane_metrics; issue #27), on a block's buffers as it finishes
(study/kernel.py's _block_out calls _block_metrics): LB lanes side by side, in the block's own buffers (PE over the
marker, collected values over u).  The medians come from histograms of the float64 bits per lane (PE's also gives
|PE|'s; a lane of one sign: of PE less its mean), a pass collecting the values in the median's bins and a selection
among those few: exact (numpy's median).
The per-row work of each pass (PE and the sums, the bins, the key checks) is one vector of the LB lanes, written as
LLVM IR (_pe_row, _hist_row, _row_mask, _dev_row): numba's own loops over a row vectorised poorly or, with a
constant trip count, along the ticks with a gather per value.  The same IEEE operations per lane as the scalar code
(no fast-math, no FMA contraction): tests/test_kernel_rows.py checks them bit for bit against it.

The cached functions here are inlined into kernel.py's cached kernels; numba keys a cached kernel on its own file
only, so this file is one of kernel_support.KERNEL_MODULES (a change here drops the kernels' cache).
"""

from __future__ import annotations

import math
import os
import struct

import numpy as np

from claddaemon.study.kernel_support import prepare_cache

prepare_cache()  # (a per-user cache directory if needed; stale cached kernels dropped: kernel_support)
LB = 16  # lanes per block (measured: 8 and 16 fastest, 32 and 64 slower: the block state leaves L1)
_SIGN = 0x8000000000000000
_MAG = 0x7FFFFFFFFFFFFFFF
_SEEN_NEG, _SEEN_POS, _SEEN_NAN = 1, 2, 4  # S[4]'s bits (_pe_row): a PE with its sign bit set, clear, a NaN PE

try:
    import numba
    from llvmlite import ir
    from numba import njit, types
    from numba.extending import intrinsic

    if os.environ.get("NUMBA_CACHE_DIR") and numba.config.CACHE_DIR != os.environ["NUMBA_CACHE_DIR"]:
        numba.config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]  # numba was imported before us

    @intrinsic
    def _bits(typingctx, x):
        """The IEEE-754 bits of a float64 as an int64 (a bitcast: no memory, vectorisable)."""
        if x != types.float64:
            return None

        def codegen(context, builder, sig, args):
            return builder.bitcast(args[0], ir.IntType(64))

        return types.int64(types.float64), codegen

    @intrinsic
    def _float(typingctx, i):
        """The float64 whose IEEE-754 bits are the int64 i (a bitcast)."""
        if i != types.int64:
            return None

        def codegen(context, builder, sig, args):
            return builder.bitcast(args[0], ir.DoubleType())

        return types.float64(types.int64), codegen

    def _vec(builder, arr, off, vt):
        """The LB elements of array struct arr from element off, as one vector load (<LB x ...>)."""
        return builder.load(builder.bitcast(builder.gep(arr.data, [off]), vt.as_pointer()), align=8)

    def _splat(t, v):
        return ir.Constant(ir.VectorType(t, LB), [ir.Constant(t, v)] * LB)

    def _arrays(context, builder, sig, args):
        """The array structs of an intrinsic's array arguments (None for the others)."""
        return [context.make_array(t)(context, builder, v) if isinstance(t, types.Array) else None
                for t, v in zip(sig.args, args)]

    def _c_arrays(*specs):
        """True if each (type, dtype, ndim) is a C-contiguous array of that dtype and ndim (the row ops read LB
        elements from a row's start: they take no other layout)."""
        return all(isinstance(t, types.Array) and t.layout == "C" and t.dtype == d and t.ndim == n for t, d, n in specs)

    def _mask(builder, c):
        """A <LB x i1> as the bits 0..LB-1 of an int64."""
        return builder.zext(builder.bitcast(c, ir.IntType(LB)), ir.IntType(64))

    def _row_bits(context, builder, a, j, c):
        """(x, d): row j of array struct a (ticks, LB) float64 and d = x - c (c an (LB,) float64 array struct), as
        <LB x i64> bits."""
        i64, vt, vd = ir.IntType(64), ir.VectorType(ir.IntType(64), LB), ir.VectorType(ir.DoubleType(), LB)
        v = _vec(builder, a, builder.mul(j, ir.Constant(i64, LB)), vd)
        return builder.bitcast(v, vt), builder.bitcast(builder.fsub(v, _vec(builder, c, ir.Constant(i64, 0), vd)), vt)

    @intrinsic
    def _row_mask(typingctx, V, j, c, r0, r1, r2, r3):
        """Row j of V (ticks, LB) float64, as one vector of LB lanes: bit b if _order_key(bits of V[j, b] - c[b]) -
        r0[b] <= r1[b], bit LB + b if (V[j, b]'s bits & _MAG) - r2[b] <= r3[b] (c (LB,) float64, r0..r3 (LB,) uint64;
        the checks of _collect)."""
        def codegen(context, builder, sig, args):
            i64, vt = ir.IntType(64), ir.VectorType(ir.IntType(64), LB)
            a = _arrays(context, builder, sig, args)
            w, dw = _row_bits(context, builder, a[0], args[1], a[2])
            r = [_vec(builder, x, ir.Constant(i64, 0), vt) for x in a[3:]]
            key = builder.xor(dw, builder.or_(builder.ashr(dw, _splat(i64, 63)), _splat(i64, -_SIGN)))
            x = builder.icmp_unsigned("<=", builder.sub(key, r[0]), r[1])
            ax = builder.icmp_unsigned("<=", builder.sub(builder.and_(w, _splat(i64, _MAG)), r[2]), r[3])
            return builder.or_(_mask(builder, x), builder.shl(_mask(builder, ax), ir.Constant(i64, LB)))

        if not _c_arrays((V, types.float64, 2), (c, types.float64, 1), *((r, types.uint64, 1) for r in (r0, r1, r2, r3))):
            return None
        return types.int64(V, j, c, r0, r1, r2, r3), codegen

    @intrinsic
    def _dev_row(typingctx, V, j, c, r0, r1, cnt):
        """Row j of V (ticks, LB) float64 as one vector: d = |V[j, b] - c[b]|'s bits; cnt[b] += d < r0[b]; returns
        bit b if d - r0[b] <= r1[b] (c (LB,) float64, r0, r1 (LB,) uint64, cnt (LB,) int64: _collect_dev's checks)."""
        def codegen(context, builder, sig, args):
            i64, vt, vd = ir.IntType(64), ir.VectorType(ir.IntType(64), LB), ir.VectorType(ir.DoubleType(), LB)
            a = _arrays(context, builder, sig, args)
            v = _vec(builder, a[0], builder.mul(args[1], ir.Constant(i64, LB)), vd)
            z = ir.Constant(i64, 0)
            d = builder.and_(builder.bitcast(builder.fsub(v, _vec(builder, a[2], z, vd)), vt), _splat(i64, _MAG))
            r0v, r1v = _vec(builder, a[3], z, vt), _vec(builder, a[4], z, vt)
            cp = builder.bitcast(builder.gep(a[5].data, [z]), vt.as_pointer())
            below = builder.zext(builder.icmp_unsigned("<", d, r0v), vt)
            builder.store(builder.add(builder.load(cp, align=8), below), cp, align=8)
            return _mask(builder, builder.icmp_unsigned("<=", builder.sub(d, r0v), r1v))

        if not _c_arrays((V, types.float64, 2), (c, types.float64, 1), (r0, types.uint64, 1), (r1, types.uint64, 1),
                         (cnt, types.int64, 1)):
            return None
        return types.int64(V, j, c, r0, r1, cnt), codegen

    @intrinsic
    def _pe_row(typingctx, V, U, j, ys, tj, S, pe_too):
        """Row j of V and U (ticks, LB) float64 as vectors into S (6, LB) float64: S[3] += U[j]; if pe_too (a literal
        bool), also PE = (V[j] - ys) * 100 / ys written over V[j], S[0] += |PE|, S[1] += |PE| tj, S[2] += |PE| <= 10,
        and S[4]'s bits |= _SEEN_NEG if PE's sign bit is set, _SEEN_POS if not, _SEEN_NAN if it is NaN (_block_sums'
        sums, per lane)."""
        def codegen(context, builder, sig, args):
            i64, f64 = ir.IntType(64), ir.DoubleType()
            vd, vt = ir.VectorType(f64, LB), ir.VectorType(i64, LB)
            a = _arrays(context, builder, sig, args)
            off = builder.mul(args[2], ir.Constant(i64, LB))
            terms = [None, None, None, _vec(builder, a[1], off, vd)]
            if pe_too.literal_value:
                pv = builder.bitcast(builder.gep(a[0].data, [off]), vd.as_pointer())
                ysv, tjv = (builder.shuffle_vector(builder.insert_element(ir.Constant(vd, ir.Undefined), x, ir.Constant(
                    ir.IntType(32), 0)), ir.Constant(vd, ir.Undefined), ir.Constant(ir.VectorType(ir.IntType(32), LB), [0] * LB))
                    for x in args[3:5])
                pe = builder.fdiv(builder.fmul(builder.fsub(builder.load(pv, align=8), ysv), _splat(f64, 100.0)), ysv)
                builder.store(pe, pv, align=8)
                ab = builder.bitcast(builder.and_(builder.bitcast(pe, vt), _splat(i64, _MAG)), vd)
                one, zero = _splat(f64, 1.0), _splat(f64, 0.0)
                terms[0], terms[1] = ab, builder.fmul(ab, tjv)
                terms[2] = builder.select(builder.fcmp_ordered("<=", ab, _splat(f64, 10.0)), one, zero)
                sign = builder.lshr(builder.bitcast(pe, vt), _splat(i64, 63))  # (_SEEN_POS - sign: _SEEN_NEG if set)
                seen = builder.or_(builder.sub(_splat(i64, _SEEN_POS), sign), builder.select(
                    builder.fcmp_unordered("uno", pe, pe), _splat(i64, _SEEN_NAN), _splat(i64, 0)))
                fp = builder.bitcast(builder.gep(a[5].data, [ir.Constant(i64, 4 * LB)]), vt.as_pointer())
                builder.store(builder.or_(builder.load(fp, align=8), seen), fp, align=8)
            for r, t in enumerate(terms):
                if t is not None:
                    sp = builder.bitcast(builder.gep(a[5].data, [ir.Constant(i64, r * LB)]), vd.as_pointer())
                    builder.store(builder.fadd(builder.load(sp, align=8), t), sp, align=8)
            return context.get_dummy_value()

        if not (_c_arrays((V, types.float64, 2), (U, types.float64, 2), (S, types.float64, 2))
                and isinstance(pe_too, types.BooleanLiteral)):
            return None
        return types.none(V, U, j, ys, tj, S, pe_too), codegen

    @intrinsic
    def _hist_row(typingctx, V, j, c, H, off):
        """Row j of V (ticks, LB) float64 into the histograms H (LB, 2 _NQ) int32: H[b, _signed_bin(bits of V[j, b] -
        c[b], _QLO)] += 1 (c (LB,) float64; off a literal bool: False takes c as 0, no subtraction), the bins as one
        vector, the LB increments scalar."""
        def codegen(context, builder, sig, args):
            i64, vt = ir.IntType(64), ir.VectorType(ir.IntType(64), LB)
            a = _arrays(context, builder, sig, args)
            w = _row_bits(context, builder, a[0], args[1], a[2])[1 if off.literal_value else 0]
            q = builder.sub(builder.lshr(builder.and_(w, _splat(i64, _MAG)), _splat(i64, 52 - _MB)), _splat(i64, _QLO))
            q = builder.select(builder.icmp_signed(">", q, _splat(i64, 0)), q, _splat(i64, 0))
            q = builder.select(builder.icmp_signed("<", q, _splat(i64, _NQ - 1)), q, _splat(i64, _NQ - 1))
            q = builder.xor(q, builder.sub(_splat(i64, 0), builder.lshr(w, _splat(i64, 63))))
            idx = builder.add(q, ir.Constant(vt, [ir.Constant(i64, _NQ + 2 * _NQ * b) for b in range(LB)]))
            for b in range(LB):
                hp = builder.gep(a[3].data, [builder.extract_element(idx, ir.Constant(ir.IntType(32), b))])
                builder.store(builder.add(builder.load(hp), ir.Constant(ir.IntType(32), 1)), hp)
            return context.get_dummy_value()

        if not (_c_arrays((V, types.float64, 2), (c, types.float64, 1), (H, types.int32, 2))
                and isinstance(off, types.BooleanLiteral)):
            return None
        return types.none(V, j, c, H, off), codegen

    @intrinsic
    def _ctz(typingctx, m):
        """The index of m's lowest set bit (m an int64, not 0)."""
        def codegen(context, builder, sig, args):
            return builder.cttz(args[0], ir.Constant(ir.IntType(1), 1))

        return types.int64(types.int64), codegen

except ImportError:  # pragma: no cover - exercised only without numba

    def njit(*a, **k):
        return lambda f: f

    def _bits(x):
        return struct.unpack("<q", struct.pack("<d", x))[0]

    def _float(i):
        return struct.unpack("<d", struct.pack("<q", ((i + 2 ** 63) % 2 ** 64) - 2 ** 63))[0]


_RADIX = 4096  # buckets per radix-select pass (12 bits: the first pass is the sign and the exponent)


@njit(cache=True, nogil=True)
def _select(a, n, k):
    """The k-th smallest (0-based) of a[:n] (uint64), a reordered so that a[:k] <= a[k] <= a[k + 1:n]: Hoare's
    quickselect (median-of-three pivots), an insertion sort below 16 elements.  (numba's np.sort took 0.4 us for 13
    values and 1.7 us for 60: most of the kernels' small picks.)"""
    lo, hi = 0, n - 1
    while hi - lo > 16:
        mid = (lo + hi) >> 1
        if a[mid] < a[lo]:
            a[mid], a[lo] = a[lo], a[mid]
        if a[hi] < a[lo]:
            a[hi], a[lo] = a[lo], a[hi]
        if a[hi] < a[mid]:
            a[hi], a[mid] = a[mid], a[hi]
        p, i, j = a[mid], lo, hi
        while i <= j:
            while a[i] < p:
                i += 1
            while a[j] > p:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:  # j < k < i: a[k] is the pivot's value
            return a[k]
    for i in range(lo + 1, hi + 1):
        x, j = a[i], i
        while j > lo and a[j - 1] > x:
            a[j] = a[j - 1]
            j -= 1
        a[j] = x
    return a[k]


@njit(cache=True, inline="always")
def _below(a, k, x):
    """The largest of a[:k] (x if k = 0): after _select(a, n, k), the (k-1)-th smallest."""
    y = a[0] if k > 0 else x
    for i in range(1, k):
        y = a[i] if a[i] > y else y
    return y


@njit(cache=True, nogil=True)
def _kth_prev(a, k, rs, hist):
    """(k-th, (k-1)-th smallest, found) of a (finite, 0-based ranks), exactly; found False (the second the first)
    when the (k-1)-th is not in the k-th's last bucket or k = 0.  Radix select on the _order_keys, 12 bits a pass
    from the top, the last <= 64 by _select; rs (2, n) uint64, hist (_RADIX,) scratch."""
    bits, src, dst = a.view(np.uint64), rs[0], rs[1]
    for i in range(a.shape[0]):
        src[i] = _order_key(bits[i])
    m, shift, mask = a.shape[0], 52, np.uint64(_RADIX - 1)
    while m > 64 and shift >= 0:
        sh = np.uint64(shift)
        hist[:] = 0
        for i in range(m):
            hist[(src[i] >> sh) & mask] += 1
        bkt, c = _bucket(hist, _RADIX, k, False)[1:]
        k, ub, cnt = k - c, np.uint64(bkt), 0
        for i in range(m):
            x = src[i]
            dst[cnt] = x
            cnt += ((x >> sh) & mask) == ub
        m, src, dst, shift = cnt, dst, src, shift - 12
    x = _select(src, m, k)  # in the k-th's bucket; every element below it is below all of these
    return _edge(x), _edge(_below(src, k, x)), k > 0


@njit(cache=True, nogil=True)
def _kth2(a, k, rs, hist):
    """(k-th, (k-1)-th) smallest of a (finite, k >= 1), exactly: _kth_prev, else a pass for the largest below."""
    hi, lo, found = _kth_prev(a, k, rs, hist)
    if found:
        return hi, lo
    below, lo = 0, -np.inf  # the (k-1)-th is the largest value below the k-th, or the k-th itself (ties)
    for i in range(a.shape[0]):
        below += a[i] < hi
        lo = max(lo, a[i] if a[i] < hi else -np.inf)
    return hi, (lo if below >= k else hi)


# --- The fused session metrics (metrics.lane_metrics; issue #27): a block's lanes side by side, in its own buffers
# (PE over the marker, collected values over u); the medians from histograms of the float64 bits per lane (PE's
# also gives |PE|'s), a pass collecting the values in the median's bins and a selection among those few: exact.

_MB = 5  # mantissa bits per bin: 32 bins per binade (each bin 1/64-1/32 of the values it holds)
_NB = 20  # binades, the same for every lane (no pass for its largest |x|): |x| in [2^-10, 2^10) (PE in %)
_NQ = _NB << _MB  # bins of |x|; x has 2 _NQ; smaller |x| share the two bins next to zero, larger the end bins
# a collected bucket up to this size is quickselected (_select), a larger one radix-selected (_kth_prev); per median
# of n uniform values, one process (11:25 UTC): n 96 0.23 vs 1.55 us, 250 0.70 vs 2.95, 500 0.90 vs 3.54, 1000 2.86 vs 5.33
_SORT_MAX = 512
_SCAN = 32  # bins per group in _bucket's scan


def _qlo(top: float) -> int:
    """The bin offset for values |x| <= top (>= 0): the top bins hold top's binade."""
    q = ((struct.unpack("<Q", struct.pack("<d", top))[0] >> 52) + 1 << _MB) - _NQ
    return q if q > 0 else 0


_QLO = _qlo(512.0)  # the kernels' offset: the top binade [512, 1024) %


@njit(cache=True, inline="always")
def _mag_bin(bits, qlo):
    """|x|'s bin 0.._NQ-1 from x's bits (uint64): exponent and top _MB mantissa bits less qlo, clamped (monotone)."""
    q = np.int64((bits & np.uint64(_MAG)) >> np.uint64(52 - _MB)) - qlo
    q = q if q > 0 else 0
    return q if q < _NQ - 1 else _NQ - 1


@njit(cache=True, inline="always")
def _signed_bin(bits, qlo):
    """x's bin 0..2 _NQ-1, monotone: _NQ + q for x >= 0 (+0 too), _NQ - 1 - q below (q = _mag_bin, |x|'s bin)."""
    return _NQ + (_mag_bin(bits, qlo) ^ -np.int64(bits >> np.uint64(63)))


@njit(cache=True, inline="always")
def _mag_range(qa, qb, qlo):
    """(lo, hi): the magnitude bits (x's bits & _MAG) of the values in |x|-bins qa..qb."""
    lo = 0 if qa == 0 else (qa + qlo) << (52 - _MB)
    hi = _MAG if qb == _NQ - 1 else ((qb + 1 + qlo) << (52 - _MB)) - 1
    return np.uint64(lo), np.uint64(hi)


@njit(cache=True, inline="always")
def _order_key(bits):
    """x's bits as an unsigned integer that orders as x does (negatives: all bits flipped; else the sign set)."""
    return bits ^ (np.uint64(np.int64(bits) >> 63) | np.uint64(_SIGN))


@njit(cache=True, inline="always")
def _key_range(sa, sb, qlo):
    """(lo, hi): the _order_key range of the values in x-bins sa..sb."""
    sg, mag = np.uint64(_SIGN), np.uint64(_MAG)
    lo = _mag_range(sa - _NQ, sa - _NQ, qlo)[0] | sg if sa >= _NQ else mag - _mag_range(_NQ - 1 - sa, _NQ - 1 - sa, qlo)[1]
    hi = _mag_range(sb - _NQ, sb - _NQ, qlo)[1] | sg if sb >= _NQ else mag - _mag_range(_NQ - 1 - sb, _NQ - 1 - sb, qlo)[0]
    return lo, hi


@njit(cache=True, nogil=True)
def _bucket(hist, nbin, k, two):
    """(lo, hi, below): bins lo..hi hold the k-th smallest (0-based) and, if two, the (k-1)-th; below: in bins < lo.
    The bins summed _SCAN at a time (a vector sum) up to the k-th's group, then one by one."""
    return _bucket_from(hist, nbin, k, two, 0, 0)[:3]


@njit(cache=True, nogil=True)
def _bucket_from(hist, nbin, k, two, g, c):
    """_bucket's scan from group start g (a multiple of _SCAN) with c values in bins < g (at most k): (lo, hi, below,
    the k-th's group start, the values below it), so that a larger rank's scan can go on from there."""
    while g + _SCAN <= nbin:
        s = hist[g:g + _SCAN].sum()
        if c + s > k:
            break
        c += s
        g += _SCAN
    b, g0, c0 = g, g, c
    for b in range(g, nbin):
        if c + hist[b] > k:
            break
        c += hist[b]
    lo, below = b, c
    if two and 0 < k == c:  # the (k-1)-th is the largest of the nearest non-empty bin below (k = 0: none, lo = hi)
        lo = b - 1
        while hist[lo] == 0:
            lo -= 1
        below = c - hist[lo]
    return lo, b, below, g0, c0


@njit(cache=True, nogil=True)
def _pick(buf, n, k, two, rs, hist):
    """The k-th smallest of buf[:n] or, if two, its mean with the (k-1)-th, exactly (_select, _kth_prev or _kth2)."""
    if n <= _SORT_MAX:  # (selected as keys)
        bits, keys = buf[:n].view(np.uint64), rs[0]
        for i in range(n):
            keys[i] = _order_key(bits[i])
        x = _select(keys, n, k)
        return (_edge(_below(keys, k, x)) + _edge(x)) / 2.0 if two else _edge(x)
    if not two:
        return _kth_prev(buf[:n], k, rs, hist)[0]
    hi, lo = _kth2(buf[:n], k, rs, hist)
    return (lo + hi) / 2.0


@njit(cache=True, nogil=True)
def _metrics_scratch(m, thc):
    """For a window of m ticks (0: none) and its centred times thc (h): (S (6, LB) sums and MDPE, H (LB, 2 _NQ)
    histograms, C counts, R key ranges, K ranks (LB each), rs (2, m) and hist (_RADIX,) radix scratch, sum thc,
    sum thc^2)."""
    st = s2 = 0.0
    for j in range(thc.shape[0]):
        s2 += thc[j] * thc[j]
        st += thc[j]
    return (np.empty((6, LB)), np.empty((LB, 2 * _NQ), np.int32), np.empty((2, LB), np.int64), np.empty((4, LB), np.uint64),
            np.empty((4, LB), np.int64), np.empty((2, m), dtype=np.uint64), np.empty(_RADIX, np.int32), st, s2)


@njit(cache=True, nogil=True)
def _block_sums(YB, UB, nb, ysp, k0, thc, S):
    """PE (%) of the block's window over YB's rows k0.. (in place), and per lane into S: sum |PE|, sum |PE| thc,
    ticks with |PE| <= 10 %, sum u over the session, and as S[4]'s bits the signs and NaN seen (_pe_row).  Each
    lane's sums in tick order (_pe_row: a row of all LB lanes at once; the lanes past nb are scratch)."""
    T = YB.shape[0]
    S[:, :] = 0.0
    for k in range(k0):
        _pe_row(YB, UB, k, 0.0, 0.0, S, False)
    for j in range(T - k0):
        _pe_row(YB, UB, k0 + j, ysp[k0 + j], thc[j], S, True)


@njit(cache=True, nogil=True)
def _collect(V, k0, R, C, B, T, keep, c):
    """Into lane b's part of B the values keyed in R (C counts), for the lanes of keep's bits: x (bit b: x - c[b]'s key
    in R[0:2]) from b T up, |x| (bit LB + b: in R[2:4]) from (b+1) T down.  Each row's checks are one vector
    (_row_mask); only its few set bits are visited."""
    r0, r1, r2, r3 = R[0], R[1], R[2], R[3]
    for j in range(k0, V.shape[0]):
        m = _row_mask(V, j, c, r0, r1, r2, r3) & keep
        if m:  # (x's bits, then |x|'s: no branch on which; 0.91-0.93 vs 0.97-0.98 ns per value)
            mx = m & ((1 << LB) - 1)
            while mx:
                b = _ctz(mx)
                mx &= mx - 1
                B[b * T + C[0, b]] = V[j, b]
                C[0, b] += 1
            ma = m >> LB
            while ma:
                b = _ctz(ma)
                ma &= ma - 1
                C[1, b] += 1
                B[(b + 1) * T - C[1, b]] = abs(V[j, b])


@njit(cache=True, inline="always")
def _mag_bucket(hist, h, two, qlo, R, K, b):
    """|x|'s bins of the median (_bucket on its histogram) as magnitude bits R[2, b] + 0..R[3, b], rank K[1, b]: their count."""
    lo, hi, below = _bucket(hist, _NQ, h, two)
    a, z = _mag_range(lo, hi, qlo)
    R[2, b], R[3, b], K[1, b] = a, z - a, h - below
    return hist[lo:hi + 1].sum()


@njit(cache=True, inline="always")
def _edge(key):
    """The float of an _order_key (NaN's: +-inf, for the clamped end bins' edges)."""
    f = _float(np.int64(key ^ np.uint64(_SIGN) if key & np.uint64(_SIGN) else ~key))
    return f if f == f else (math.inf if key & np.uint64(_SIGN) else -math.inf)


@njit(cache=True, inline="always")
def _lo_edge(s):
    """The smallest float of x-bin s (-inf for the bottom end bin): _edge(_key_range(s, s, _QLO)[0]), fewer steps."""
    q = s - _NQ if s >= _NQ else _NQ - 1 - s  # |x|'s bin
    if s >= _NQ:
        return 0.0 if q == 0 else _float((q + _QLO) << (52 - _MB))
    return -math.inf if q == _NQ - 1 else -_float(((q + 1 + _QLO) << (52 - _MB)) - 1)


@njit(cache=True, inline="always")
def _hi_edge(s):
    """The largest float of x-bin s (inf for the top end bin): _edge(_key_range(s, s, _QLO)[1]), fewer steps."""
    q = s - _NQ if s >= _NQ else _NQ - 1 - s
    if s >= _NQ:
        return math.inf if q == _NQ - 1 else _float(((q + 1 + _QLO) << (52 - _MB)) - 1)
    return -0.0 if q == 0 else -_float((q + _QLO) << (52 - _MB))


@njit(cache=True, nogil=True)
def _dev_bracket(hs, c0, h, two, alo, t0):
    """(lo, hi): at most h - two of the values x have |x - c0| < lo and more than h have it <= hi (c0 finite); x's
    histogram hs (_signed_bin, upper half folded to |x|'s) taken bin by bin outward, the nearer side first, from the
    bins of c0 +- lo0: alo >= 0 has at most h - two of the |x| below it (|x|'s median bins' lower edge), so by
    |x - c0| >= |x| - |c0| so has lo0 = alo - |c0|, or t0 if larger: also at most h - two below it (_block_medians:
    the values between two ranks h - two + 1 apart); less 2^-40 of it for rounding; 0 if negative: from c0's bin."""
    kk, lo = h - 1 if two else h, max(0.0, max(alo - abs(c0), t0) * (1.0 - 2.0 ** -40))
    a = _signed_bin(np.float64(c0 - lo).view(np.uint64), _QLO) - 1  # bins a + 1..z - 1 are in, c values
    z = _signed_bin(np.float64(c0 + lo).view(np.uint64), _QLO) + 1
    u = max(a + 1, _NQ)  # bins u..z - 1 of the upper half hold |x|'s: less their mirror bins 2 _NQ - z..2 _NQ - 1 - u
    c = hs[a + 1:max(min(z, _NQ), a + 1)].sum() + hs[u:max(z, u)].sum() - hs[min(2 * _NQ - z, _NQ):2 * _NQ - u].sum()
    dl = c0 - _hi_edge(a) if a >= 0 else math.inf  # every value outside is >= min(dl, dr) off (each side's
    dr = _lo_edge(z) - c0 if z < 2 * _NQ else math.inf  # recomputed only when that side moves)
    while True:
        if c <= kk:
            lo = max(lo, min(dl, dr))
        if c > h:
            return lo, max(lo, c0 - _lo_edge(a + 1), _hi_edge(z - 1) - c0)
        if z >= 2 * _NQ or (a >= 0 and dl <= dr):
            c += hs[a] - (hs[2 * _NQ - 1 - a] if a >= _NQ else 0)
            a -= 1
            dl = c0 - _hi_edge(a) if a >= 0 else math.inf
        else:
            c += hs[z] - (hs[2 * _NQ - 1 - z] if z >= _NQ else 0)
            z += 1
            dr = _lo_edge(z) - c0 if z < 2 * _NQ else math.inf


@njit(cache=True, nogil=True)
def _collect_dev(V, k0, nb, c, R, C, B, T):
    """d = |x - c[b]| of lane b's values: how many have d's bits below R[0, b] into C[0, b], those keyed R[0, b] + 0..
    R[1, b] into B from (b + 1) T down (C[1, b] counts).  Each row's checks are one vector (_dev_row)."""
    keep, r0, r1, c0 = (1 << nb) - 1, R[0], R[1], C[0]
    for j in range(k0, V.shape[0]):
        m = _dev_row(V, j, c, r0, r1, c0) & keep
        while m:
            b = _ctz(m)
            m &= m - 1
            C[1, b] += 1
            B[(b + 1) * T - C[1, b]] = abs(V[j, b] - c[b])


@njit(cache=True, nogil=True)
def _block_medians(V, B, k0, nb, S, H, C, R, K, rs, hist, M, b0):
    """Medians of PE, |PE| and |PE - MDPE| (PE in V's rows k0..; left PE or |PE - MDPE|) into M[ln, 1], 0, 5; B: scratch.
    A lane whose PE has one sign bit (S[4]: no NaN) is binned as PE - c, c its mean PE, so that the bins are
    fine where its values are, not at 0 (an offset lane's median bins held 28-44 values, 2-7 this way); its |PE|'s
    median is |MDPE| (|x| keeps or reverses the order of one sign's values).  The other lanes: c = 0, PE's own bins
    (the upper half folded to |PE|'s)."""
    T = V.shape[0]
    m = T - k0
    h, two, c, sgl = m // 2, m % 2 == 0, S[5], 0  # (S[5]: c per lane, then MDPE; sgl: the one-sign lanes' bits)
    kk = h - 1 if two else h
    qi = (m - kk - 1) // 2  # the ranks qi, qi + kk + 1: about the quartiles, kk values between
    for b in range(LB):
        seen = _bits(S[4, b])
        one_sign = b < nb and (seen == _SEEN_NEG or seen == _SEEN_POS)
        mean = (S[0, b] if seen == _SEEN_POS else -S[0, b]) / m
        sgl |= (1 << b) if one_sign else 0
        c[b] = mean if one_sign and 0.0 < abs(mean) < math.inf else 0.0
    for b in range(nb):
        H[b, :] = 0
    if sgl:  # (all LB lanes: H has a row for each)
        for j in range(k0, T):
            _hist_row(V, j, c, H, True)
    else:  # (no offset lane: 0.07-0.11 us per lane less)
        for j in range(k0, T):
            _hist_row(V, j, c, H, False)
    one = True  # PE's and |PE|'s bins collected in one pass (their values fit in the lane's part of B)
    for b in range(nb):  # the bins of the two medians, as ranges of keys
        hs = H[b]
        K[2, b], _, _, g, cg = _bucket_from(hs, 2 * _NQ, qi, False, 0, 0)  # (ranks qi <= h <= qi + kk + 1: one scan)
        slo, shi, sbelow, g, cg = _bucket_from(hs, 2 * _NQ, h, two, g, cg)
        K[3, b] = _bucket_from(hs, 2 * _NQ, qi + kk + 1, False, g, cg)[1]
        lo, hi = _key_range(slo, shi, _QLO)
        R[0, b], R[1, b], K[0, b], C[0, b], C[1, b], n0 = lo, hi - lo, h - sbelow, 0, 0, hs[slo:shi + 1].sum()
        for q in range(_NQ):  # |x - c|'s histogram into the upper half: bin q holds x's _NQ + q, _NQ - 1 - q
            hs[_NQ + q] += hs[_NQ - 1 - q]
        na = _mag_bucket(hs[_NQ:], h, two, _QLO, R, K, b)  # (one-sign lanes: only its lower edge, for _dev_bracket)
        one &= n0 + (0 if (sgl >> b) & 1 else na) <= T
    ape = ((1 << nb) - 1) & ~sgl  # the lanes whose |PE| is collected
    _collect(V, k0, R, C, B, T, ((1 << nb) - 1) | ((ape if one else 0) << LB), c)
    mdpe = S[5]
    for b in range(nb):  # PE's median, then |PE - MDPE|'s bracket from the histogram (a NaN lane: every value)
        cb = c[b]
        mdpe[b] = _pick(B[b * T:], C[0, b], K[0, b], two, rs, hist)
        R[0, b], R[1, b], c0 = 0, _MAG, mdpe[b] - cb
        if (_bits(S[4, b]) & _SEEN_NAN) == 0 and abs(c0) < math.inf:
            t0 = min(c0 - _hi_edge(K[2, b]), _lo_edge(K[3, b]) - c0) if qi + kk + 1 < m else 0.0  # (ranks qi+1..)
            lo, hi = _dev_bracket(H[b], c0, h, two, _float(np.int64(R[2, b])), t0)
            if cb != 0.0:  # (H holds x - c: widened by more than the roundings of x - c, c0 and x - MDPE)
                e = (hi + abs(c0) + abs(cb)) * 2.0 ** -44
                lo, hi = max(0.0, lo - e), hi + e
            R[0, b], R[1, b] = _bits(lo), _bits(hi) - _bits(lo)
    if not one:
        _collect(V, k0, R, C, B, T, ape << LB, c)  # (|x|'s bits only: c, now MDPE, unread)
    for b in range(nb):
        if (sgl >> b) & 1:
            M[b0 + b, 0] = abs(mdpe[b])
        else:
            M[b0 + b, 0] = _pick(B[(b + 1) * T - C[1, b]:], C[1, b], K[1, b], two, rs, hist)
    for _ in range(2):  # (a second pass only if a lane's bracket missed: that lane takes every value)
        C[:, :nb] = 0
        ok = True
        _collect_dev(V, k0, nb, mdpe, R, C, B, T)
        for b in range(nb):
            if C[0, b] > h - two or C[0, b] + C[1, b] <= h:
                R[0, b], R[1, b], ok = 0, _MAG, False
        if ok:
            break
    for b in range(nb):
        M[b0 + b, 1] = mdpe[b]
        M[b0 + b, 5] = _pick(B[(b + 1) * T - C[1, b]:], C[1, b], h - C[0, b], two, rs, hist)


@njit(cache=True, nogil=True)
def _block_metrics(YB, UB, nb, b0, ysp, k0, thc, M, ms):
    """metrics.lane_metrics of lanes b0..b0+nb into M[ln] (METRICS order): YB, UB (ticks, LB) marker and rate (both
    overwritten), window ticks k0.., thc (h) centred, ms _metrics_scratch; a NaN marker: NaN medians."""
    S, H, C, R, K, rs, hist, st, s2 = ms
    T = YB.shape[0]
    m = T - k0
    _block_sums(YB, UB, nb, ysp, k0, thc, S)
    _block_medians(YB, UB.reshape(UB.size), k0, nb, S, H, C, R, K, rs, hist, M, b0)
    for b in range(nb):
        ln = b0 + b
        M[ln, 2] = S[3, b] / T
        M[ln, 6] = (S[1, b] - S[0, b] / m * st) / s2
        M[ln, 7] = 100.0 * S[2, b] / m
        if _bits(S[4, b]) & _SEEN_NAN:  # a NaN marker in the window
            M[ln, 0] = M[ln, 1] = M[ln, 5] = np.nan
        M[ln, 3], M[ln, 4] = M[ln, 1], M[ln, 0]
