"""The sessions' monitor noise for the study engine, bit for bit noise.NoiseStream's, faster (issue #27: 7 against 40 us
a stream of 720 draws in one call for 3000 streams; 0.47x NoiseStream's time at 7201 draws, benchmarks/bench_noise.py).

`stream_draws(seed, patient_ids, Ty_s, n)` is row by row `NoiseStream(seed, patient_id, Ty_s).draws(n)`: the
first n standard normals of numpy's Generator.standard_normal on each stream's PCG64, in one compiled call for
all the streams.  The bit generator is run here too: numpy's SeedSequence (its pool of 4 32-bit words mixed from
the stream's entropy words, noise.session_entropy, and the state words drawn from it) and PCG64 (a 128-bit LCG
with the XSL-RR output), so that no numpy objects are made per stream (about 30 of a stream's 40 us).
numpy's ziggurat (256 layers, one 64-bit draw per candidate: 8 bits pick the layer, 1 the sign, 52 the
magnitude; a rejected candidate draws again, a wedge test or the tail draw uniforms (x >> 11) 2^-53) is run here in numba over the bit
generator's raw 64-bit outputs (PCG64.random_raw), with numpy's tables (numba's copy of them, used by its
own port of numpy's Generator): the same operations on the same numbers.  The candidate's sign is applied
by a multiplication by +-1.0 (exact, no branch: the sign bit is a coin flip that a branch mispredicts).
The raw draws are taken with a margin (a candidate is rejected about 0.7 % of the time); in the rare case
they run out, and whenever numba or the tables are missing or the first call's self-check against numpy
(bit generator and ziggurat) fails, the draws come from NoiseStream itself.  The daemon keeps NoiseStream
(no numba at its start-up).
"""

from __future__ import annotations

import logging

import numpy as np

from ..noise import NoiseStream, session_entropy
from .kernel_support import prepare_cache

log = logging.getLogger(__name__)
prepare_cache()  # (numba's cache directory, before numba is imported)
try:
    import math

    from numba import njit
    from numba.np.random._constants import fi_double, ki_double, wi_double, ziggurat_nor_inv_r, ziggurat_nor_r

    KI = np.asarray(ki_double, dtype=np.uint64).astype(np.int64)  # (all < 2^52)
    WI = np.asarray(wi_double, dtype=np.float64)
    FI = np.asarray(fi_double, dtype=np.float64)
    R, INV_R = float(ziggurat_nor_r), float(ziggurat_nor_inv_r)
    AVAILABLE = KI.shape == WI.shape == FI.shape == (256,)
except ImportError:  # pragma: no cover - exercised only without numba
    AVAILABLE = False
    njit = None

_M53 = (1 << 53) - 1
_U53 = 1.0 / 9007199254740992.0  # 2^-53
_MARGIN = 16  # raw draws taken: n + n // 16 + 64 (the rejections use about 0.7 % more)

if AVAILABLE:
    @njit(cache=True, nogil=True, error_model="numpy")
    def _fill(raw, out, KI, WI, FI, R, INV_R):
        """out[:] = the standard normals numpy's ziggurat makes from the 64-bit draws raw (int64 view);
        returns how many draws it used, -1 if raw ran out."""
        p = 0
        m = raw.shape[0]
        for i in range(out.shape[0]):
            while True:
                if p >= m:
                    return -1
                r = raw[p]
                p += 1
                idx = r & 0xff
                rabs = (r >> 9) & 0x000fffffffffffff
                x = float(rabs) * WI[idx]
                x = x * (1.0 - 2.0 * ((r >> 8) & 1))  # the sign bit: -x when set (exact)
                if rabs < KI[idx]:
                    out[i] = x
                    break
                if idx == 0:  # the tail beyond R
                    got = False
                    while not got:
                        if p + 2 > m:
                            return -1
                        xx = -INV_R * math.log1p(-(((raw[p] >> 11) & _M53) * _U53))
                        yy = -math.log1p(-(((raw[p + 1] >> 11) & _M53) * _U53))
                        p += 2
                        if yy + yy > xx * xx:
                            out[i] = -(R + xx) if (rabs >> 8) & 1 else R + xx
                            got = True
                    break
                if p >= m:
                    return -1
                u = ((raw[p] >> 11) & _M53) * _U53
                p += 1
                if (FI[idx - 1] - FI[idx]) * u + FI[idx] < math.exp(-0.5 * x * x):  # the wedge
                    out[i] = x
                    break
        return p


    _M32 = np.uint64(0xFFFFFFFF)
    _S16, _S32, _S58, _S64 = np.uint64(16), np.uint64(32), np.uint64(58), np.uint64(64)
    # numpy's SeedSequence (a pool of 4 32-bit words, O'Neill's hash and mix) and PCG64 (a 128-bit LCG, XSL-RR
    # output): their constants
    _INIT_A, _MULT_A = np.uint64(0x43B0D7E5), np.uint64(0x931E8875)
    _INIT_B, _MULT_B = np.uint64(0x8B51F9DD), np.uint64(0x58F38DED)
    _MIX_L, _MIX_R = np.uint64(0xCA01F9DD), np.uint64(0x4973F715)

    @njit(cache=True, inline="always")
    def _hashmix(v, h):
        """(hashed v, next hash constant): SeedSequence's hashmix, in 32 bits."""
        v = (v ^ h) & _M32
        h = (h * _MULT_A) & _M32
        v = (v * h) & _M32
        return v ^ (v >> _S16), h

    @njit(cache=True, inline="always")
    def _mix(x, y):
        r = (_MIX_L * x - _MIX_R * y) & _M32
        return r ^ (r >> _S16)

    from llvmlite import ir
    from numba import types
    from numba.extending import intrinsic

    _I128 = ir.IntType(128)
    _PCG_MUL = (0x2360ED051FC65DA4 << 64) | 0x4385DF649FCCF645  # PCG64's multiplier

    @intrinsic
    def _step(typingctx, hi, lo, ihi, ilo):
        """PCG64's state (hi, lo) times its multiplier plus the increment (ihi, ilo), mod 2^128 (an i128 multiply:
        numba has no 128-bit integers)."""
        def codegen(context, builder, sig, args):
            def join(h, lo_):
                return builder.or_(builder.shl(builder.zext(h, _I128), ir.Constant(_I128, 64)), builder.zext(lo_, _I128))
            x = builder.add(builder.mul(join(args[0], args[1]), ir.Constant(_I128, _PCG_MUL)), join(args[2], args[3]))
            i64 = ir.IntType(64)
            return context.make_tuple(builder, sig.return_type, (builder.trunc(builder.lshr(x, ir.Constant(_I128, 64)),
                                                                               i64), builder.trunc(x, i64)))

        if not all(t == types.uint64 for t in (hi, lo, ihi, ilo)):
            return None
        return types.UniTuple(types.uint64, 2)(hi, lo, ihi, ilo), codegen

    @njit(cache=True, nogil=True)
    def _raw(words, nw, raw):
        """raw[:] = the first draws of PCG64(SeedSequence(entropy=words[:nw])).random_raw (words: 32-bit values)."""
        pool = np.empty(4, np.uint64)
        h = _INIT_A
        for i in range(4):
            pool[i], h = _hashmix(words[i] if i < nw else np.uint64(0), h)
        for i in range(4):
            for j in range(4):
                if i != j:
                    x, h = _hashmix(pool[i], h)
                    pool[j] = _mix(pool[j], x)
        for i in range(4, nw):
            for j in range(4):
                x, h = _hashmix(words[i], h)
                pool[j] = _mix(pool[j], x)
        st = np.empty(8, np.uint64)  # generate_state(4, uint64) as 8 words, little-endian pairs
        h = _INIT_B
        for i in range(8):
            v = (pool[i % 4] ^ h) & _M32
            h = (h * _MULT_B) & _M32
            v = (v * h) & _M32
            st[i] = v ^ (v >> _S16)
        shi, slo = st[0] | (st[1] << _S32), st[2] | (st[3] << _S32)  # the initial state, then the sequence
        qhi, qlo = st[4] | (st[5] << _S32), st[6] | (st[7] << _S32)
        ihi, ilo = (qhi << np.uint64(1)) | (qlo >> np.uint64(63)), (qlo << np.uint64(1)) | np.uint64(1)
        hi, lo = _step(np.uint64(0), np.uint64(0), ihi, ilo)
        lo2 = lo + slo
        hi, lo = hi + shi + np.uint64(lo2 < lo), lo2
        hi, lo = _step(hi, lo, ihi, ilo)
        for k in range(raw.shape[0]):
            hi, lo = _step(hi, lo, ihi, ilo)
            x, r = hi ^ lo, hi >> _S58
            raw[k] = (x >> r) | (x << ((_S64 - r) & np.uint64(63)))

    @njit(cache=True, nogil=True)
    def _streams(W, NW, m, out, KI, WI, FI, R, INV_R):
        """out[p] = the normals of stream p (entropy words W[p, :NW[p]]) from m raw draws each; ok[p] False where
        m were too few."""
        raw = np.empty(m, np.uint64)
        ok = np.empty(out.shape[0], np.bool_)
        for p in range(out.shape[0]):
            _raw(W[p], NW[p], raw)
            ok[p] = _fill(raw.view(np.int64), out[p], KI, WI, FI, R, INV_R) >= 0
        return ok


_checked: list[bool] = []  # [True] once the self-check passed, [False] if it failed (then NoiseStream)


def _fast(seed: int, patient_ids: list, Ty_s: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(the streams' first n normals (P, n), ok (P,): False where the raw draws ran out)."""
    E = [session_entropy(seed, pid, Ty_s) for pid in patient_ids]
    NW = np.array([len(e) for e in E], dtype=np.int64)
    W = np.zeros((len(E), int(NW.max(initial=0))), dtype=np.uint64)
    for p, e in enumerate(E):
        W[p, :len(e)] = e
    out = np.empty((len(E), n))
    return out, _streams(W, NW, n + n // _MARGIN + 64, out, KI, WI, FI, R, INV_R)


def stream_draws(seed: int, patient_ids: list, Ty_s: float, n: int) -> np.ndarray:
    """(P, n): row p NoiseStream(seed, patient_ids[p], Ty_s).draws(n), the same bits (see the module's notes)."""
    ids = list(patient_ids)
    if AVAILABLE and not _checked and ids:
        ref = NoiseStream(seed, ids[0], Ty_s).draws(max(n, 20000))
        got, ok = _fast(seed, ids[:1], Ty_s, ref.size)
        _checked.append(bool(ok[0]) and np.array_equal(got[0], ref))
        if not _checked[0]:
            log.warning("the compiled noise draws differ from numpy's: the study draws its noise with numpy")
    if AVAILABLE and _checked and _checked[0]:
        out, ok = _fast(seed, ids, Ty_s, n)
        for p in np.flatnonzero(~ok):
            out[p] = NoiseStream(seed, ids[p], Ty_s).draws(n)
        return out
    return np.array([NoiseStream(seed, pid, Ty_s).draws(n) for pid in ids]).reshape(len(ids), n)


def first_draws(seed: int, patient_id: str, Ty_s: float, n: int) -> np.ndarray:
    """NoiseStream(seed, patient_id, Ty_s).draws(n), the same bits: stream_draws of one stream."""
    return stream_draws(seed, [patient_id], Ty_s, n)[0]
