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

The session metrics (metrics.lane_metrics) are fused too (_metrics_row, called for each lane as
it finishes, on its trace while it is in cache).  Lanes are independent: each lane runs all its steps with its state in
registers, and writes its marker y and applied rate u lanes-first (lane, tick)
for the metrics.  The result of a lane therefore does not depend on which other
lanes share its chunk (a chunk, a dask task, or a single-session rerun give
bit-identical numbers).

Compilation is cached on disk (numba cache=True: __pycache__ beside this file,
or NUMBA_CACHE_DIR; when neither is writable, a per-user cache directory is
chosen before numba is imported).  `compile_report()` says how long the first
call took and whether it came from the cache.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

AW_MODES = {"clamp": 0, "none": 1, "conditional": 2}
KF_INPUTS = {"applied": 0, "applied-integral": 1, "lqg": 2}


def _cache_dir_fallback(module_dir: Path | None = None) -> None:
    """Make numba's cache=True work from a read-only install (e.g. a system site-packages).

    numba writes beside the module when __pycache__ there is writable; otherwise we point
    NUMBA_CACHE_DIR at a per-user directory (XDG cache, else the temp directory).
    """
    if os.environ.get("NUMBA_CACHE_DIR"):
        return
    here = module_dir or Path(__file__).resolve().parent
    pyc = here / "__pycache__"
    try:
        pyc.mkdir(exist_ok=True)
        with tempfile.TemporaryFile(dir=pyc):
            pass
        return
    except OSError:
        pass
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    for cand in (base / "claddaemon" / "numba", Path(tempfile.gettempdir()) / f"claddaemon-numba-{os.getuid()}"):
        try:
            cand.mkdir(parents=True, exist_ok=True, mode=0o700)
            os.environ["NUMBA_CACHE_DIR"] = str(cand)
            return
        except OSError:
            continue


_cache_dir_fallback()
try:
    import numba
    from numba import njit

    AVAILABLE = True
    if os.environ.get("NUMBA_CACHE_DIR") and numba.config.CACHE_DIR != os.environ["NUMBA_CACHE_DIR"]:
        numba.config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]  # numba was imported before us
except ImportError:  # pragma: no cover - exercised only without numba
    AVAILABLE = False

    def njit(*a, **k):
        return lambda f: f


@njit(cache=True, inline="always")
def _sat(uc, umax):
    """session.saturate: fmin(fmax(u_c, 0), u_max); NaN -> 0."""
    v = uc if uc > 0.0 else 0.0  # fmax(NaN, 0) = 0
    return v if v < umax else umax


@njit(cache=True, inline="always")
def _windup(mode, uc, umax, e):
    if mode == 0:
        return uc <= 0.0 or uc >= umax
    if mode == 1:
        return False
    return (uc <= 0.0 and e < 0.0) or (uc >= umax and e > 0.0)


@njit(cache=True, inline="always")
def _hill(x4, x50, gam, e0, emax, unit):
    v = x4 if x4 > 0.0 else 0.0
    r = (v / x50) ** gam
    if unit:
        return r / (1.0 + r)
    return e0 + emax * r / (1.0 + r)


@njit(cache=True, nogil=True)
def pid_kernel(pat, Ad, Bd, x50, gam, e0, emax, unit, z_noise, nscale, dfac, jstep, jfac,
               ysp, induction, first_closed, spt, sps, n_steps,
               umax, uind, Kp, Ki, kdtf, uo, decay, Tu, aw, Y, U, YT, want_yt, rowmap, M, kw0, thc, mtrue):
    """PID lanes.  pat (n,) patient row of Ad (p,4,4), Bd (p,4), x50, gam, e0, emax, z_noise (p, samples);
    nscale (n,) noise sd; dfac (samples,) output disturbance; jstep/jfac state jumps (sorted);
    ysp, induction (ticks,); gains (n,); decay = exp(-T_u/T_f).  Outputs: lane ln's y, u (and the true
    y if want_yt) in row rowmap[ln] of Y, U, YT (rows, ticks) (lanes whose traces are not kept share a
    scratch row); its metrics (_metrics_row, on YT if mtrue else Y; window ticks kw0.., centred hours
    thc) in M[ln] when M has rows."""
    n = pat.shape[0]
    nj = jstep.shape[0]
    m = ysp.shape[0] - kw0
    pe = np.empty(max(m, 0))
    ape = np.empty(max(m, 0))
    for ln in range(n):
        r = rowmap[ln]
        p = pat[ln]
        x0 = 0.0
        x1 = 0.0
        x2 = 0.0
        x3 = 0.0
        u = uind[ln]
        um = umax[ln]
        z = 0.0
        e = 0.0
        xf = 0.0
        xf_set = False
        engaged = False
        wu = False
        ym = 0.0
        yt = 0.0
        ji = 0
        a = decay[ln]
        a00, a01, a02, a03 = Ad[p, 0, 0], Ad[p, 0, 1], Ad[p, 0, 2], Ad[p, 0, 3]
        a10, a11, a12, a13 = Ad[p, 1, 0], Ad[p, 1, 1], Ad[p, 1, 2], Ad[p, 1, 3]
        a20, a21, a22, a23 = Ad[p, 2, 0], Ad[p, 2, 1], Ad[p, 2, 2], Ad[p, 2, 3]
        a30, a31, a32, a33 = Ad[p, 3, 0], Ad[p, 3, 1], Ad[p, 3, 2], Ad[p, 3, 3]
        b0, b1, b2, b3 = Bd[p, 0], Bd[p, 1], Bd[p, 2], Bd[p, 3]
        px50, pgam, pe0, pemax, sd = x50[p], gam[p], e0[p], emax[p], nscale[ln]
        j = 0  # next monitor sample, at step j * sps
        k = 0  # next control tick, at step k * spt
        next_sample = 0
        next_tick = 0
        for step in range(n_steps):
            while ji < nj and jstep[ji] == step:
                x3 = x3 * jfac[ji]
                ji += 1
            if step == next_sample:  # (counters, not step % sps: no integer division per step)
                yt = _hill(dfac[j] * x3, px50, pgam, pe0, pemax, unit)
                ym = yt + sd * z_noise[p, j]
                j += 1
                next_sample += sps
            if step == next_tick:
                if k == first_closed:
                    z = 0.0
                    engaged = True
                if not xf_set:
                    xf = ym
                    xf_set = True
                e = ysp[k] - ym
                uc = uo[ln] + Kp[ln] * e + Ki[ln] * z - kdtf[ln] * (ym - xf)
                wu = _windup(aw, uc, um, e)
                if induction[k]:
                    u = uind[ln]
                else:
                    u = _sat(uc, um)
                Y[r, k] = ym
                U[r, k] = u
                if want_yt:
                    YT[r, k] = yt
                if engaged and not wu:
                    z += e * Tu
                xf = ym + (xf - ym) * a
                k += 1
                next_tick += spt
            n0 = a00 * x0 + a01 * x1 + a02 * x2 + a03 * x3 + b0 * u
            n1 = a10 * x0 + a11 * x1 + a12 * x2 + a13 * x3 + b1 * u
            n2 = a20 * x0 + a21 * x1 + a22 * x2 + a23 * x3 + b2 * u
            n3 = a30 * x0 + a31 * x1 + a32 * x2 + a33 * x3 + b3 * u
            x0 = n0
            x1 = n1
            x2 = n2
            x3 = n3
        if M.shape[0] > 0 and n_steps > 0:
            _metrics_row(YT[r] if mtrue else Y[r], U[r], ysp, kw0, thc, pe, ape, M, ln)


@njit(cache=True, nogil=True)
def lqg_kernel(pat, Ad, Bd, x50, gam, e0, emax, unit, z_noise, nscale, dfac, jstep, jfac,
               ysp, induction, first_closed, spt, sps, n_steps,
               umax, uind, Kc, KI, L, FF, CX, spi, Fm, Gm, c4, Tu, aw, kf_in, feedthrough,
               Y, U, YT, want_yt, rowmap, M, kw0, thc, mtrue):
    """LQG/ILQG lanes (KI = 0 for LQG).  Kc, L (n, 4); FF (setpoints, n) = u_sp + K_C x_sp and
    CX (setpoints,) = C x_sp per distinct set point, spi (ticks,) its index; Fm (4,4), Gm (4,)
    the nominal model's ZOH over T_u; kf_in 0 applied, 1 applied-integral, 2 lqg."""
    n = pat.shape[0]
    nj = jstep.shape[0]
    m = ysp.shape[0] - kw0
    pe = np.empty(max(m, 0))
    ape = np.empty(max(m, 0))
    for ln in range(n):
        r = rowmap[ln]
        p = pat[ln]
        x0 = 0.0
        x1 = 0.0
        x2 = 0.0
        x3 = 0.0
        h0 = 0.0
        h1 = 0.0
        h2 = 0.0
        h3 = 0.0
        u = uind[ln]
        um = umax[ln]
        ki = KI[ln]
        k0 = Kc[ln, 0]
        k1 = Kc[ln, 1]
        k2 = Kc[ln, 2]
        k3 = Kc[ln, 3]
        l0 = L[ln, 0]
        l1 = L[ln, 1]
        l2 = L[ln, 2]
        l3 = L[ln, 3]
        z = 0.0
        e = 0.0
        uc = 0.0
        engaged = False
        wu = False
        fresh = False
        ym = 0.0
        yt = 0.0
        ji = 0
        a00, a01, a02, a03 = Ad[p, 0, 0], Ad[p, 0, 1], Ad[p, 0, 2], Ad[p, 0, 3]
        a10, a11, a12, a13 = Ad[p, 1, 0], Ad[p, 1, 1], Ad[p, 1, 2], Ad[p, 1, 3]
        a20, a21, a22, a23 = Ad[p, 2, 0], Ad[p, 2, 1], Ad[p, 2, 2], Ad[p, 2, 3]
        a30, a31, a32, a33 = Ad[p, 3, 0], Ad[p, 3, 1], Ad[p, 3, 2], Ad[p, 3, 3]
        b0, b1, b2, b3 = Bd[p, 0], Bd[p, 1], Bd[p, 2], Bd[p, 3]
        px50, pgam, pe0, pemax, sd = x50[p], gam[p], e0[p], emax[p], nscale[ln]
        j = 0  # next monitor sample, at step j * sps
        k = 0  # next control tick, at step k * spt
        next_sample = 0
        next_tick = 0
        for step in range(n_steps):
            while ji < nj and jstep[ji] == step:
                x3 = x3 * jfac[ji]
                ji += 1
            if step == next_sample:  # (counters, not step % sps: no integer division per step)
                yt = _hill(dfac[j] * x3, px50, pgam, pe0, pemax, unit)
                ym = yt + sd * z_noise[p, j]
                j += 1
                next_sample += sps
                fresh = True
            if step == next_tick:
                if k == first_closed:
                    z = 0.0
                    engaged = True
                s = spi[k]
                yk = ysp[k]
                if feedthrough and fresh:
                    inn = (ym - yk + CX[s]) - c4 * h3
                    h0 += l0 * inn
                    h1 += l1 * inn
                    h2 += l2 * inn
                    h3 += l3 * inn
                uc = FF[s, ln] - (k0 * h0 + k1 * h1 + k2 * h2 + k3 * h3) + ki * z
                if fresh and not feedthrough:
                    inn = (ym - yk + CX[s]) - c4 * h3
                    h0 += l0 * inn
                    h1 += l1 * inn
                    h2 += l2 * inn
                    h3 += l3 * inn
                fresh = False
                e = yk - ym
                wu = _windup(aw, uc, um, e)
                if induction[k]:
                    u = uind[ln]
                else:
                    u = _sat(uc, um)
                Y[r, k] = ym
                U[r, k] = u
                if want_yt:
                    YT[r, k] = yt
                kiz = ki * z
                if kf_in == 2 and engaged:
                    ukf = uc - kiz
                elif kf_in == 1 and engaged:
                    ukf = u - kiz
                else:
                    ukf = u
                if engaged and not wu:
                    z += e * Tu
                g0 = Fm[0, 0] * h0 + Fm[0, 1] * h1 + Fm[0, 2] * h2 + Fm[0, 3] * h3 + Gm[0] * ukf
                g1 = Fm[1, 0] * h0 + Fm[1, 1] * h1 + Fm[1, 2] * h2 + Fm[1, 3] * h3 + Gm[1] * ukf
                g2 = Fm[2, 0] * h0 + Fm[2, 1] * h1 + Fm[2, 2] * h2 + Fm[2, 3] * h3 + Gm[2] * ukf
                g3 = Fm[3, 0] * h0 + Fm[3, 1] * h1 + Fm[3, 2] * h2 + Fm[3, 3] * h3 + Gm[3] * ukf
                h0 = g0
                h1 = g1
                h2 = g2
                h3 = g3
                k += 1
                next_tick += spt
            n0 = a00 * x0 + a01 * x1 + a02 * x2 + a03 * x3 + b0 * u
            n1 = a10 * x0 + a11 * x1 + a12 * x2 + a13 * x3 + b1 * u
            n2 = a20 * x0 + a21 * x1 + a22 * x2 + a23 * x3 + b2 * u
            n3 = a30 * x0 + a31 * x1 + a32 * x2 + a33 * x3 + b3 * u
            x0 = n0
            x1 = n1
            x2 = n2
            x3 = n3
        if M.shape[0] > 0 and n_steps > 0:
            _metrics_row(YT[r] if mtrue else Y[r], U[r], ysp, kw0, thc, pe, ape, M, ln)


_COMPILE: dict[str, tuple[float, bool]] = {}


def timed_call(name: str, fn, *args) -> None:
    """Call a kernel; the first call per process records its time (compile or cache load)."""
    if name in _COMPILE or not AVAILABLE:
        fn(*args)
        return
    hits0 = sum(fn.stats.cache_hits.values())
    t0 = time.perf_counter()
    fn(*args)
    el = time.perf_counter() - t0
    cached = sum(fn.stats.cache_hits.values()) > hits0
    _COMPILE[name] = (el, cached)
    log.info("numba %s: first call %.2f s (%s)", name, el, "loaded from cache" if cached else "compiled")


def compile_report() -> str:
    """One line on the first calls of the kernels in this process ('' if none ran)."""
    if not _COMPILE:
        return ""
    parts = [f"{k} {t:.2f} s ({'cache' if c else 'compiled'})" for k, (t, c) in _COMPILE.items()]
    where = os.environ.get("NUMBA_CACHE_DIR") or "__pycache__ beside claddaemon/study/kernel.py"
    return "numba kernel first call (incl. compile or cache load, cache in " + where + "): " + ", ".join(parts)


@njit(cache=True, nogil=True)
def _median_inplace(a):
    """np.median of a 1-d array, reordering it (quickselect at the middle; NaN -> NaN)."""
    m = a.shape[0]
    for i in range(m):
        if np.isnan(a[i]):
            return np.nan
    h = m // 2
    lo = 0
    hi = m - 1
    while lo < hi:  # Hoare selection of the h-th smallest
        piv = a[(lo + hi) // 2]
        i = lo
        j = hi
        while i <= j:
            while a[i] < piv:
                i += 1
            while a[j] > piv:
                j -= 1
            if i <= j:
                t = a[i]
                a[i] = a[j]
                a[j] = t
                i += 1
                j -= 1
        if h <= j:
            hi = j
        elif h >= i:
            lo = i
        else:
            break
    mid = a[h]
    if m % 2 == 1:
        return mid
    below = a[0]
    for i in range(1, h):
        if a[i] > below:
            below = a[i]
    return (below + mid) / 2.0


@njit(cache=True)
def _metrics_row(y, u, ysp, k0, thc, pe, ape, out, ln):
    """metrics.lane_metrics for one lane: y, u (ticks,); window ticks k0..; thc (window,) centred
    time in h; pe, ape scratch (window,); out[ln] in metrics.METRICS order
    (inacc, bias, uavg, mdpe, mdape, wobble, divergence, time_in_band)."""
    T = y.shape[0]
    m = T - k0
    s2 = 0.0
    st = 0.0
    for j in range(m):
        s2 += thc[j] * thc[j]
        st += thc[j]
    sa = 0.0
    sat = 0.0
    band = 0
    for j in range(m):
        v = (y[k0 + j] - ysp[k0 + j]) * 100.0 / ysp[k0 + j]
        pe[j] = v
        a = abs(v)
        ape[j] = a
        sa += a
        sat += a * thc[j]
        if a <= 10.0:
            band += 1
    su = 0.0
    for k in range(T):
        su += u[k]
    mdape = _median_inplace(ape)
    mdpe = _median_inplace(pe)
    for j in range(m):
        pe[j] = abs(pe[j] - mdpe)
    out[ln, 0] = mdape
    out[ln, 1] = mdpe
    out[ln, 2] = su / T
    out[ln, 3] = mdpe
    out[ln, 4] = mdape
    out[ln, 5] = _median_inplace(pe)
    out[ln, 6] = (sat - sa / m * st) / s2
    out[ln, 7] = 100.0 * band / m
