"""Fused compiled study kernels (numba): one loop over lanes x integration steps per family.

The same arithmetic as the numpy engine (engine.run_lanes with engine="numpy",
the reference): exact ZOH plant (model.Plant), sigmoid-Emax output (eq. 3) with
the output or state disturbance, monitor noise from noise.NoiseStream, the
paper's saturation (session.saturate), the integrator anti-windup modes of
control.base.Controller ("clamp", "none", "conditional"), PID with filtered
derivative (control.pid) and LQG/ILQG with the steady-state Kalman filter
(control.lqg, control.estimators, every kf_input, with or without feed-through).
All parameters are taken from the very controller objects the numpy engine
builds (control.design.build_controllers), so designs cannot drift apart.

The session metrics (metrics.lane_metrics) are fused too (_block_metrics, on each block's buffers as
it finishes: study/kernel_metrics.py).  Lanes are independent.  They run in blocks of LB lanes side by side: the
loop over the block's lanes is the inner one, so the CPU overlaps the independent lanes' work
(the Hill output's pow, the plant's matrix-vector product, the controller) instead of waiting on
one lane's dependency chain; the lane-dependent decisions (saturation, anti-windup) are selects,
not branches.  The pow is pow_pos (below), over the block's lanes in a loop LLVM vectorises (AVX2:
4 lanes at a time), within 2e-13 relative of numpy.power: the kernels agree with the numpy engine
to 1e-12 (tests/test_study_kernel.py), no longer bit for bit where libm's and numpy's pow agreed.
Each lane's arithmetic is the same operations in the same order whatever its block (no fastmath,
no reassociation, no FMA contraction), so the result of a lane does not depend on which other
lanes share its block or chunk (a chunk, a dask task, or a single-session rerun give bit-identical
numbers).  A block's y and u (ticks, LB) stay in a
block buffer for its lanes' metrics; only kept lanes are copied out.

Compilation is cached on disk (numba cache=True: __pycache__ beside this file,
or NUMBA_CACHE_DIR; when neither is writable, a per-user cache directory is
chosen before numba is imported).  `compile_report()` says how long the first
call took and whether it came from the cache.
"""

from __future__ import annotations

import math
import struct
from decimal import Decimal, localcontext

import numpy as np

from claddaemon.study.kernel_support import _cache_dir_fallback, compile_report, prepare_cache, timed_call  # noqa: F401

prepare_cache()  # (a per-user cache directory if needed; stale cached kernels dropped: kernel_support)
from claddaemon.study.kernel_metrics import LB, _bits, _block_metrics, _float, _metrics_scratch  # noqa: E402,F401
from claddaemon.study.kernel_bind import loop_bench, loop_scratch  # noqa: E402

try:
    from numba import njit

    AVAILABLE = True
except ImportError:  # pragma: no cover - exercised only without numba
    AVAILABLE = False

    def njit(*a, **k):
        return lambda f: f

from claddaemon.study.kernel_laws import _sat, _windup, apply_jumps, engage, lqg_tick, pid_tick  # noqa: E402,F401


# x ** g for the Hill map, eq. (3) (pow_pos: issue 27, item 2).  libm's pow (numba's **) is scalar and about
# two thirds of a PID lane-step; numba's fastmath only widens it to llvm.pow.v4f64 (four libm calls), and
# SVML needs an llvmlite built with it (the PyPI wheel is not).  pow_pos = exp(g log x) in selects, integer
# bit operations and polynomials, which LLVM vectorises over a block's lanes (_sample).  From the series:
# * log: x = 2^k m, m in [sqrt(1/2), sqrt(2)) from the bits (subnormals scaled by 2^54 first); log m =
#   2 atanh(s), s = (m - 1)/(m + 1), |s| <= 0.1716, its series to s^21 (truncation < 1e-18 relative).
# * exp: t = n ln2 + q, |q| <= ln2/2 (ln2 in two parts); Taylor to q^13/13! (truncation < 1e-17 relative);
#   times 2^(n//2) 2^(n - n//2) from bits (a subnormal result rounded once); t clamped to [-746, 710].
# * x = 0 and inf give what IEEE pow gives (0, 1 or inf by the sign of g), NaN gives NaN.
# Error against numpy.power (tests/test_kernel_pow.py): relative <= 2.3e-16 (4 + 3 |t|), t = g log x (the
# rounding of t is most of it): 1.3e-13 at most over the float64 range, gamma in [0.1, 20] (the cohort's
# bounds); 5.5e-15 for the paper's gamma and x <= 5.  numba's cache is keyed on the file of the kernel it
# compiles: the modules whose cached kernels inline each other's functions (this file, kernel_laws.py,
# kernel_metrics.py, kernel_surface.py) are guarded by a digest of their sources (kernel_support.drop_stale_kernels).


def _ln2_parts() -> tuple[float, float]:
    """ln 2 as hi + lo: hi with its 12 low significand bits zero (n hi exact for |n| < 2^12: exp_clamped's
    |n| <= 1077), lo the rest rounded to double (ln 2 from decimal to 50 digits)."""
    with localcontext() as c:
        c.prec = 50
        ln2 = Decimal(2).ln()
        hi = struct.unpack("<d", struct.pack("<Q", struct.unpack("<Q", struct.pack("<d", float(ln2)))[0]
                                             & 0xFFFFFFFFFFFFF000))[0]
        lo = float(ln2 - Decimal(hi))
    return hi, lo


LN2_HI, LN2_LO = _ln2_parts()
INV_LN2 = 1.0 / math.log(2.0)  # only picks n: its rounding moves q within |q| <= ln2/2 + 1e-16 t
_SHIFT = 6755399441055744.0  # 1.5 * 2^52: t/ln2 + _SHIFT rounds to the nearest integer in the low bits
_SHIFT_BITS = struct.unpack("<q", struct.pack("<d", _SHIFT))[0]
_TWO54 = 2.0 ** 54
_TINY = 2.0 ** -1022  # the smallest normal
_SQRT_HALF_BITS = struct.unpack("<q", struct.pack("<d", math.sqrt(0.5)))[0]
_ONE_BITS = 0x3FF0000000000000
_MANT = 0x000FFFFFFFFFFFFF
# atanh series 1 / (2i + 1), i = 1..10, and exp's Taylor 1 / n!, n = 2..13 (doubles nearest the fractions)
_A = tuple(1.0 / (2 * i + 1) for i in range(1, 11))
_E = tuple(1.0 / math.factorial(n) for n in range(2, 14))
(A1, A2, A3, A4, A5, A6, A7, A8, A9, A10) = _A
(E2, E3, E4, E5, E6, E7, E8, E9, E10, E11, E12, E13) = _E


@njit(cache=True, inline="always", error_model="numpy")
def log_pos(x):
    """log x (natural) for x > 0 finite, branch-free (selects); x = 0 or inf give finite garbage, which
    pow_pos replaces."""
    sub = x < _TINY
    xs = x * _TWO54 if sub else x
    ix = _bits(xs) + (_ONE_BITS - _SQRT_HALF_BITS)
    k = (ix >> 52) - 1023 - (54 if sub else 0)
    m = _float((ix & _MANT) + _SQRT_HALF_BITS)  # in [sqrt(1/2), sqrt(2))
    f = m - 1.0  # exact (Sterbenz)
    s = f / (2.0 + f)
    z = s * s
    z2 = z * z
    z4 = z2 * z2
    p = (((A1 + A2 * z) + z2 * (A3 + A4 * z)) + z4 * ((A5 + A6 * z) + z2 * (A7 + A8 * z))) + (z4 * z4) * (
        A9 + A10 * z)  # Estrin: a short dependency chain
    kf = _float(k + _SHIFT_BITS) - _SHIFT  # float(k), exact, without an int64 -> float64 convert (none in AVX2)
    lm = 2.0 * s + 2.0 * s * (z * p)
    return kf * LN2_HI + (lm + kf * LN2_LO)


@njit(cache=True, inline="always", error_model="numpy")
def exp_clamped(t):
    """exp t for t in [-746, 710] (outside: clamped, so 0 below and inf above as libm gives), branch-free."""
    t = min(max(t, -746.0), 710.0)
    kd = t * INV_LN2 + _SHIFT
    n = _bits(kd) - _SHIFT_BITS  # round(t / ln2)
    nf = kd - _SHIFT
    q = (t - nf * LN2_HI) - nf * LN2_LO
    q2 = q * q
    q4 = q2 * q2
    tail = (((E2 + E3 * q) + q2 * (E4 + E5 * q)) + q4 * ((E6 + E7 * q) + q2 * (E8 + E9 * q))) + (q4 * q4) * (
        (E10 + E11 * q) + q2 * (E12 + E13 * q))  # Estrin, as in log_pos
    p = 1.0 + (q + q2 * tail)
    n1 = n >> 1
    n2 = n - n1
    return p * _float((n1 + 1023) << 52) * _float((n2 + 1023) << 52)


@njit(cache=True, inline="always", error_model="numpy")
def pow_pos(x, g):
    """x ** g for x >= 0 (0, subnormal and inf included) and g finite: exp(g log x), within 2e-13
    relative of numpy.power (module docstring); x = 0 and inf as IEEE pow gives them (0, 1 or inf by
    the sign of g), NaN gives NaN; branch-free, so a loop over lanes vectorises."""
    xs = 1.0 if x == 0.0 else x  # (x = 0 would make exp underflow through subnormals: 3x slower on x86)
    r = exp_clamped(g * log_pos(xs))
    at0 = 0.0 if g > 0.0 else (1.0 if g == 0.0 else math.inf)  # 0 ** g
    r = at0 if x == 0.0 else r
    r = (math.inf if g > 0.0 else (1.0 if g == 0.0 else 0.0)) if x == math.inf else r
    return x if x != x else r


@njit(cache=True, inline="always", error_model="numpy")
def _sample(nb, df, X, P, unit, z_noise, pb, j, W, yt, ym):
    """The monitor sample of a block's nb lanes: the true output yt = e0 + emax r / (1 + r) (unit:
    r / (1 + r)), r = (max(df x4, 0) / x50) ** gamma (eq. 3; x4 = X[3], x50..emax = P[0..3]), and
    the measured ym = yt + sd z (sd = P[4], z the lane's patient's noise sample j).  Three loops over
    the lanes, the middle one the pow alone (pow_pos over W, the (LB,) scratch), so that LLVM
    vectorises each; the vectorised and the remainder lanes run the same IEEE operations (no FMA, no
    reassociation), so a lane's bits do not depend on its place in the block."""
    for b in range(nb):
        x4 = df * X[3, b]
        W[b] = (x4 if x4 > 0.0 else 0.0) / P[0, b]
    for b in range(nb):
        W[b] = pow_pos(W[b], P[1, b])
    if unit:
        for b in range(nb):
            r = W[b]
            v = r / (1.0 + r)
            yt[b] = v
            ym[b] = v + P[4, b] * z_noise[pb[b], j]
    else:
        for b in range(nb):
            r = W[b]
            v = P[2, b] + P[3, b] * r / (1.0 + r)
            yt[b] = v
            ym[b] = v + P[4, b] * z_noise[pb[b], j]


@njit(cache=True, nogil=True, error_model="numpy")
def pid_kernel(pat, Ad, Bd, x50, gam, e0, emax, unit, z_noise, nscale, dfac, jstep, jfac,
               ysp, induction, first_closed, spt, sps, n_steps,
               umax, uind, Kp, Ki, kdtf, uo, decay, Tu, aw, Y, U, YT, want_yt, rowmap, M, kw0, thc, mtrue, BM, bplan):
    """PID lanes.  pat (n,) patient row of Ad (p,4,4), Bd (p,4), x50, gam, e0, emax, z_noise (p, samples);
    nscale (n,) noise sd; dfac (samples,) output disturbance; jstep/jfac state jumps (sorted);
    ysp, induction (ticks,); gains (n,); decay = exp(-T_u/T_f).  Outputs: lane ln's y, u (and the true
    y if want_yt) in row rowmap[ln] of Y, U, YT (rows, ticks) if rowmap[ln] >= 0 (-1: not kept); its metrics (_block_metrics, on YT if mtrue else Y; window ticks kw0.., centred hours
    thc) in M[ln] when M has rows; its benchmark metrics (kernel_bench.block_bench, bplan: bench_plan) in BM[ln] when
    BM has rows."""
    n = pat.shape[0]
    T = ysp.shape[0]
    m = T - kw0
    ms = _metrics_scratch(m if M.shape[0] > 0 else 0, thc)  # the fused metrics' buffers
    bs = loop_scratch(bplan, T, M.shape[0] > 0, BM.shape[0] > 0, ms)  # the benchmark metrics' (None: no plan)
    YB = np.empty((T, LB))
    UB = np.empty((T, LB))
    YTB = np.empty((T, LB if want_yt else 0))
    A = np.empty((20, LB))  # per-lane plant: Ad row-major, then Bd
    P = np.empty((10, LB))  # per-lane: x50, gam, e0, emax, sd, umax, uind, Kp, Ki, kdtf
    P2 = np.empty((2, LB))  # uo, decay
    X = np.zeros((4, LB))
    ym = np.zeros(LB)
    yt = np.zeros(LB)
    u = np.zeros(LB)
    z = np.zeros(LB)
    xf = np.zeros(LB)
    pb = np.zeros(LB, dtype=np.int64)
    W = np.empty(LB)  # _sample's scratch
    for b0 in range(0, n, LB):
        nb = min(LB, n - b0)
        for b in range(nb):
            ln = b0 + b
            p = pat[ln]
            pb[b] = p
            for i in range(4):
                for c in range(4):
                    A[4 * i + c, b] = Ad[p, i, c]
                A[16 + i, b] = Bd[p, i]
                X[i, b] = 0.0
            P[0, b] = x50[p]
            P[1, b] = gam[p]
            P[2, b] = e0[p]
            P[3, b] = emax[p]
            P[4, b] = nscale[ln]
            P[5, b] = umax[ln]
            P[6, b] = uind[ln]
            P[7, b] = Kp[ln]
            P[8, b] = Ki[ln]
            P[9, b] = kdtf[ln]
            P2[0, b] = uo[ln]
            P2[1, b] = decay[ln]
            u[b] = uind[ln]
            z[b] = 0.0
            xf[b] = 0.0
            ym[b] = 0.0
            yt[b] = 0.0
        xf_set = False
        engaged = False
        ji = 0
        j = 0  # next monitor sample, at step j * sps
        k = 0  # next control tick, at step k * spt
        next_sample = 0
        next_tick = 0
        for step in range(n_steps):
            ji = apply_jumps(nb, ji, step, jstep, jfac, X, 3, X, False)
            if step == next_sample:  # (counters, not step % sps: no integer division per step)
                df = dfac[j]
                _sample(nb, df, X, P, unit, z_noise, pb, j, W, yt, ym)
                j += 1
                next_sample += sps
            if step == next_tick:
                engaged = engage(nb, k, first_closed, z, engaged)
                xf_set = pid_tick(nb, 0, k, ysp[k], induction[k], engaged, xf_set, ym, yt, P[5], P[6], P2[0], P[7], P[8],
                                  P[9], P2[1], z, xf, u, YB, UB, YTB, want_yt, aw, Tu)
                k += 1
                next_tick += spt
            for b in range(nb):
                x0 = X[0, b]
                x1 = X[1, b]
                x2 = X[2, b]
                x3 = X[3, b]
                ub = u[b]
                X[0, b] = A[0, b] * x0 + A[1, b] * x1 + A[2, b] * x2 + A[3, b] * x3 + A[16, b] * ub
                X[1, b] = A[4, b] * x0 + A[5, b] * x1 + A[6, b] * x2 + A[7, b] * x3 + A[17, b] * ub
                X[2, b] = A[8, b] * x0 + A[9, b] * x1 + A[10, b] * x2 + A[11, b] * x3 + A[18, b] * ub
                X[3, b] = A[12, b] * x0 + A[13, b] * x1 + A[14, b] * x2 + A[15, b] * x3 + A[19, b] * ub
        _block_out(YB, UB, YTB, want_yt, nb, b0, rowmap, Y, U, YT, n_steps, M, mtrue, ysp, kw0, thc, ms, BM, bplan, bs)


@njit(cache=True, inline="always")
def _block_out(YB, UB, YTB, want_yt, nb, b0, rowmap, Y, U, YT, n_steps, M, mtrue, ysp, kw0, thc, ms, BM, bplan, bs):
    """A block's traces into the lanes' rows of Y, U, YT, its lanes' benchmark metrics into BM (block_bench) and
    their session metrics into M (_block_metrics)."""
    T = YB.shape[0]
    if n_steps == 0:
        return
    for b in range(nb):
        r = rowmap[b0 + b]
        if r >= 0:  # a kept lane
            for k in range(T):
                Y[r, k] = YB[k, b]
                U[r, k] = UB[k, b]
            if want_yt and YT.shape[0] > 0:
                for k in range(T):
                    YT[r, k] = YTB[k, b]
    loop_bench(YB, YTB, UB, nb, b0, BM, bplan, bs)  # (compiled to nothing when bplan is None: kernel_bind)
    if M.shape[0] > 0:
        _block_metrics(YTB if mtrue else YB, UB, nb, b0, ysp, kw0, thc, M, ms)


@njit(cache=True, inline="always")
def _lqg_block_start(b0, nb, pat, Ad, Bd, x50, gam, e0, emax, nscale, umax, uind, Kc, KI, L, FF,
                     A, P, FB, X, H, u, z, ym, yt, pb):
    """lqg_kernel: load the block of lanes b0..b0+nb into the block buffers (A: plant, P: patient and
    gains, FB: feed-forward per set point) and zero its states (copies only: no arithmetic)."""
    nsp = FF.shape[0]
    for b in range(nb):
        ln = b0 + b
        p = pat[ln]
        pb[b] = p
        for i in range(4):
            for c in range(4):
                A[4 * i + c, b] = Ad[p, i, c]
            A[16 + i, b] = Bd[p, i]
            X[i, b] = 0.0
            H[i, b] = 0.0
            P[8 + i, b] = Kc[ln, i]
            P[12 + i, b] = L[ln, i]
        P[0, b] = x50[p]
        P[1, b] = gam[p]
        P[2, b] = e0[p]
        P[3, b] = emax[p]
        P[4, b] = nscale[ln]
        P[5, b] = umax[ln]
        P[6, b] = uind[ln]
        P[7, b] = KI[ln]
        for s in range(nsp):
            FB[s, b] = FF[s, ln]
        u[b] = uind[ln]
        z[b] = 0.0
        ym[b] = 0.0
        yt[b] = 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def lqg_kernel(pat, Ad, Bd, x50, gam, e0, emax, unit, z_noise, nscale, dfac, jstep, jfac,
               ysp, induction, first_closed, spt, sps, n_steps,
               umax, uind, Kc, KI, L, FF, CX, spi, Fm, Gm, c4, Tu, aw, kf_in, feedthrough,
               Y, U, YT, want_yt, rowmap, M, kw0, thc, mtrue, BM, bplan):
    """LQG/ILQG lanes (KI = 0 for LQG).  Kc, L (n, 4); FF (setpoints, n) = u_sp + K_C x_sp and
    CX (setpoints,) = C x_sp per distinct set point, spi (ticks,) its index; Fm (4,4), Gm (4,)
    the nominal model's ZOH over T_u; kf_in 0 applied, 1 applied-integral, 2 lqg."""
    n = pat.shape[0]
    T = ysp.shape[0]
    m = T - kw0
    nsp = FF.shape[0]
    ms = _metrics_scratch(m if M.shape[0] > 0 else 0, thc)  # the fused metrics' buffers
    bs = loop_scratch(bplan, T, M.shape[0] > 0, BM.shape[0] > 0, ms)  # the benchmark metrics' (None: no plan)
    YB = np.empty((T, LB))
    UB = np.empty((T, LB))
    YTB = np.empty((T, LB if want_yt else 0))
    A = np.empty((20, LB))
    P = np.empty((16, LB))  # x50, gam, e0, emax, sd, umax, uind, KI, Kc0..3, L0..3
    FB = np.empty((nsp, LB))
    X = np.zeros((4, LB))
    H = np.zeros((4, LB))
    ym = np.zeros(LB)
    yt = np.zeros(LB)
    u = np.zeros(LB)
    z = np.zeros(LB)
    pb = np.zeros(LB, dtype=np.int64)
    W = np.empty(LB)  # _sample's scratch
    for b0 in range(0, n, LB):
        nb = min(LB, n - b0)
        _lqg_block_start(b0, nb, pat, Ad, Bd, x50, gam, e0, emax, nscale, umax, uind, Kc, KI, L, FF,
                         A, P, FB, X, H, u, z, ym, yt, pb)
        engaged = False
        fresh = False
        ji = 0
        j = 0  # next monitor sample, at step j * sps
        k = 0  # next control tick, at step k * spt
        next_sample = 0
        next_tick = 0
        for step in range(n_steps):
            ji = apply_jumps(nb, ji, step, jstep, jfac, X, 3, X, False)
            if step == next_sample:  # (counters, not step % sps: no integer division per step)
                df = dfac[j]
                _sample(nb, df, X, P, unit, z_noise, pb, j, W, yt, ym)
                j += 1
                next_sample += sps
                fresh = True
            if step == next_tick:
                engaged = engage(nb, k, first_closed, z, engaged)
                s = spi[k]
                lqg_tick(nb, 0, k, ysp[k], CX[s], c4, induction[k], fresh, feedthrough, kf_in, engaged, ym, yt, H,
                         P[5], P[6], FB[s], P[7], (P[8], P[9], P[10], P[11]), (P[12], P[13], P[14], P[15]), z, u,
                         (YB, UB, YTB), want_yt, aw, Tu, Fm, Gm)
                fresh = False
                k += 1
                next_tick += spt
            for b in range(nb):
                x0 = X[0, b]
                x1 = X[1, b]
                x2 = X[2, b]
                x3 = X[3, b]
                ub = u[b]
                X[0, b] = A[0, b] * x0 + A[1, b] * x1 + A[2, b] * x2 + A[3, b] * x3 + A[16, b] * ub
                X[1, b] = A[4, b] * x0 + A[5, b] * x1 + A[6, b] * x2 + A[7, b] * x3 + A[17, b] * ub
                X[2, b] = A[8, b] * x0 + A[9, b] * x1 + A[10, b] * x2 + A[11, b] * x3 + A[18, b] * ub
                X[3, b] = A[12, b] * x0 + A[13, b] * x1 + A[14, b] * x2 + A[15, b] * x3 + A[19, b] * ub
        _block_out(YB, UB, YTB, want_yt, nb, b0, rowmap, Y, U, YT, n_steps, M, mtrue, ysp, kw0, thc, ms, BM, bplan, bs)




#: the compiled lane loops by name: a controller kind's StudyKernel.loop (control/kinds.py) picks one;
#: its arguments are the plant, noise, schedule and rate limits, then the family's
#: (StudyKernel.arguments), then the outputs (engine._run_kernel).  The anti-windup code `aw` is the
#: index in control.base.Controller.ANTI_WINDUP, the LQG `kf_in` in LQGController.KF_INPUTS.
LOOPS = {"pid": pid_kernel, "lqg": lqg_kernel}
