"""Compiled lane loops for the model library's response-surface PDs (numba): BIS models with
remifentanil, stimulation profiles and monitor models (issue 22).

The paper's kernels (study/kernel.py) hold the paper's model only (Schnider 4-state PK, the Hill
of eq. 3 on x4, white noise).  These loops run any patient model whose PD gives
`PDModel.surface(P)` (model/pd.py: the paper's Hill and Bouillon 2004's BIS surface; not
bis-eleveld, whose marker is delayed): the same arithmetic as the numpy engine's Plant, step by
step, in the same order:

* propofol states (ns) and, with a remifentanil PK, its states (nr), each an exact ZOH of the
  patient's own A, B (model.patient_model, model.zoh) at the plan's base step; remifentanil is
  either the scenario's schedule (ug/kg/min x weight) or remifentanil_ratio x the applied
  propofol rate (ug/min per mg/min);
* marker y = e0 + semax U^g / (1 + U^g), U = (max(d q, 0) / c50p + max(qr, 0) / c50r) / U50(theta),
  U50 = 1 - beta theta + beta theta^2 (pd.surface; the paper's Hill: c50r = inf, beta = 0);
* + the stimulation profile's offset (Scenario.profile, BIS units), then the monitor model
  (monitor.MonitorStream: mean of the w samples ending d samples back, sample 0 before the
  start) and its noise (white: sd from V; shaped: monitor.shaped_noise, precomputed per patient);
* the controllers of study/kernel.py's loops (PID with filtered derivative, LQG/ILQG with the
  steady-state Kalman filter), with the same family arguments (control.kinds.StudyKernel).

Lanes run in blocks of LB side by side (inner loop over the block's lanes), as in study/kernel.py;
each lane's arithmetic does not depend on its block.  The benchmark's metrics are fused (kernel_bench,
from the block buffers); the session metrics are not: the study computes them from the traces
(engine._run_surface).  tests/test_kernel_surface.py holds each loop equal to
the numpy engine (1e-9).
"""

from __future__ import annotations

import numpy as np

from .kernel import LB, njit
from .kernel_bind import loop_bench, loop_scratch
from .kernel_laws import apply_jumps, engage, lqg_tick, pid_tick


@njit(cache=True, inline="always")
def _surface_y(q, qr, e0, semax, c50p, c50r, g_lo, g_hi, beta, form):
    """The PD surface (pd.PDModel.surface: e0, semax, c50p, c50r, g_lo, g_hi, beta, form) at q, qr."""
    cq = q if q > 0.0 else 0.0
    up = cq / c50p
    ur = (qr if qr > 0.0 else 0.0) / c50r
    s = up + ur
    if beta != 0.0:
        th = up / s if s > 0.0 else 0.0
        s = s / (1.0 - beta * th + beta * th * th)
    r = s ** (g_lo if cq < c50p else g_hi)
    if form == 1:
        return e0 * (1.0 - r / (1.0 + r))
    return e0 + semax * r / (1.0 + r)


@njit(cache=True, inline="always")
def _load_block(b0, nb, pat, ADp, BDp, ADr, BDr, SP, wgt, nscale, umax, uind, AP, AR, PS, PB, XP, XR, u, pb):
    """The block's plant (AP, AR: Ad row-major then Bd), PD surface and limits into the block buffers."""
    ns = ADp.shape[1]
    nr = ADr.shape[1]
    for b in range(nb):
        ln = b0 + b
        p = pat[ln]
        pb[b] = p
        for i in range(ns):
            for c in range(ns):
                AP[ns * i + c, b] = ADp[p, i, c]
            AP[ns * ns + i, b] = BDp[p, i]
            XP[i, b] = 0.0
        for i in range(nr):
            for c in range(nr):
                AR[nr * i + c, b] = ADr[p, i, c]
            AR[nr * nr + i, b] = BDr[p, i]
            XR[i, b] = 0.0
        for i in range(8):
            PS[i, b] = SP[p, i]
        PB[0, b] = nscale[ln]
        PB[1, b] = umax[ln]
        PB[2, b] = uind[ln]
        PB[3, b] = wgt[p]
        u[b] = uind[ln]


@njit(cache=True, inline="always")
def _sample(nb, j, df, pr, eff, effr, nr, XP, XR, PS, PB, z_noise, pb, dly, win, MB, FV, yt, ym):
    """Monitor sample j: the true marker (+ profile pr) and the measured one (monitor, noise).  XP: the
    propofol states the PD reads (the delayed copy for a delayed marker)."""
    L = MB.shape[0]
    for b in range(nb):
        qr = XR[effr, b] if nr > 0 else 0.0
        yt[b] = _surface_y(df * XP[eff, b], qr, PS[0, b], PS[1, b], PS[2, b], PS[3, b], PS[4, b], PS[5, b],
                           PS[6, b], PS[7, b])
    if pr != 0.0:
        for b in range(nb):
            yt[b] = yt[b] + pr
    if L > 1:  # a delay or a smoothing window (monitor.MonitorStream)
        for b in range(nb):
            v = yt[b]
            if j == 0:
                FV[b] = v
            MB[j % L, b] = v
            acc = 0.0
            for i in range(win):
                kk = j - dly - i
                acc += MB[kk % L, b] if kk >= 0 else FV[b]
            ym[b] = acc / win + PB[0, b] * z_noise[pb[b], j]
    else:
        for b in range(nb):
            ym[b] = yt[b] + PB[0, b] * z_noise[pb[b], j]


@njit(cache=True, inline="always")
def _mv4(X, A, b, ub):
    """X[:, b] <- Ad X[:, b] + Bd ub for 4 states (A: Ad row-major, then Bd), unrolled (the common case)."""
    x0 = X[0, b]
    x1 = X[1, b]
    x2 = X[2, b]
    x3 = X[3, b]
    X[0, b] = A[0, b] * x0 + A[1, b] * x1 + A[2, b] * x2 + A[3, b] * x3 + A[16, b] * ub
    X[1, b] = A[4, b] * x0 + A[5, b] * x1 + A[6, b] * x2 + A[7, b] * x3 + A[17, b] * ub
    X[2, b] = A[8, b] * x0 + A[9, b] * x1 + A[10, b] * x2 + A[11, b] * x3 + A[18, b] * ub
    X[3, b] = A[12, b] * x0 + A[13, b] * x1 + A[14, b] * x2 + A[15, b] * x3 + A[19, b] * ub


@njit(cache=True, inline="always")
def _mv(X, A, b, ub, tmp):
    """X[:, b] <- Ad X[:, b] + Bd ub, any number of states (the same sums in the same order as _mv4)."""
    ns = X.shape[0]
    for i in range(ns):
        tmp[i] = X[i, b]
    for i in range(ns):
        acc = A[ns * i, b] * tmp[0]
        for c in range(1, ns):
            acc += A[ns * i + c, b] * tmp[c]
        X[i, b] = acc + A[ns * ns + i, b] * ub


@njit(cache=True, inline="always")
def _advance(nb, step, u, XP, XR, AP, AR, PB, remi_mode, ratio, rr, tmp):
    """One base step of the plant: x <- Ad x + Bd u per drug (remifentanil: ratio x u, or the schedule x weight).
    The branches are outside the loops over the block's lanes (so these loops vectorise)."""
    ns = XP.shape[0]
    nr = XR.shape[0]
    if ns == 4:
        for b in range(nb):
            _mv4(XP, AP, b, u[b])
    else:
        for b in range(nb):
            _mv(XP, AP, b, u[b], tmp)
    if nr == 0:
        return
    if remi_mode == 1:
        for b in range(nb):
            tmp[b] = ratio * u[b]
    else:
        r = rr[step]
        for b in range(nb):
            tmp[b] = r * PB[3, b]
    if nr == 4:
        for b in range(nb):
            _mv4(XR, AR, b, tmp[b])
    else:
        for b in range(nb):
            _mv(XR, AR, b, tmp[b], tmp[LB:])


@njit(cache=True, inline="always")
def _advance_delayed(nb, step, u, XD, AD1, AD2, HB, MD):
    """The marker's delayed copy of the propofol states over one base step dt (model.Plant._advance_delayed):
    tau = m dt + delta; over delta it sees the rate of step k - m - 1, then over dt - delta that of step
    k - m (0 before the start); HB (H, LB) the rates of the last H steps."""
    H = HB.shape[0]
    slot = step % H
    for b in range(nb):
        HB[slot, b] = u[b]
    for b in range(nb):
        io = step - MD[b] - 1
        inew = io + 1
        ro = HB[io % H, b] if io >= 0 else 0.0
        rn = HB[inew % H, b] if inew >= 0 else 0.0
        _mv4(XD, AD1, b, ro)
        _mv4(XD, AD2, b, rn)


@njit(cache=True, inline="always")
def _load_delay(b0, nb, pat, DA1, DB1, DA2, DB2, dm, AD1, AD2, HB, MD, XD):
    for b in range(nb):
        p = pat[b0 + b]
        for i in range(4):
            for c in range(4):
                AD1[4 * i + c, b] = DA1[p, i, c]
                AD2[4 * i + c, b] = DA2[p, i, c]
            AD1[16 + i, b] = DB1[p, i]
            AD2[16 + i, b] = DB2[p, i]
            XD[i, b] = 0.0
        MD[b] = dm[p]
        for k in range(HB.shape[0]):
            HB[k, b] = 0.0


def _delay_buffers(dm, delayed):
    H = (dm.max() + 2) if delayed and dm.size else 1
    return np.empty((20, LB)), np.empty((20, LB)), np.zeros((H, LB)), np.zeros(LB, dtype=np.int64), np.zeros((4, LB))


_delay_buffers_jit = njit(cache=True)(_delay_buffers)


@njit(cache=True, inline="always")
def _block_traces(YB, UB, YTB, want_yt, nb, b0, rowmap, Y, U, YT):
    T = YB.shape[0]
    for b in range(nb):
        r = rowmap[b0 + b]
        if r >= 0:
            for k in range(T):
                Y[r, k] = YB[k, b]
                U[r, k] = UB[k, b]
            if want_yt:
                for k in range(T):
                    YT[r, k] = YTB[k, b]


def _buffers(ADp, ADr, dly, win, T, want_yt):
    ns, nr = ADp.shape[1], ADr.shape[1]
    return (np.empty((ns * ns + ns, LB)), np.empty((max(nr * nr + nr, 1), LB)), np.empty((8, LB)),
            np.empty((4, LB)), np.zeros((ns, LB)), np.zeros((nr, LB)), np.zeros((dly + win, LB)), np.zeros(LB),
            np.empty((T, LB)), np.empty((T, LB)), np.empty((T, LB if want_yt else 0)), np.empty(LB + max(ns, nr)))


_buffers_jit = njit(cache=True)(_buffers)


@njit(cache=True, nogil=True)
def pid_surface_kernel(pat, ADp, BDp, ADr, BDr, eff, effr, SP, DA1, DB1, DA2, DB2, dm, delayed, remi_mode, ratio, rr, wgt, z_noise, nscale,
                       dfac, prof, dly, win, jstep, jfac, ysp, induction, first_closed, spt, sps, n_steps,
                       umax, uind, Kp, Ki, kdtf, uo, decay, Tu, aw, Y, U, YT, want_yt, rowmap, BM, bplan):
    """PID lanes (study/kernel.pid_kernel's controller) on the surface plant; outputs y, u (and the true
    y if want_yt) in row rowmap[ln] of Y, U, YT (rows, ticks) when rowmap[ln] >= 0, and lane ln's benchmark
    metrics in BM[ln] when BM has rows (kernel_bench.block_bench, bplan its bench_plan)."""
    n = pat.shape[0]
    nr = ADr.shape[1]
    T = ysp.shape[0]
    AP, AR, PS, PB, XP, XR, MB, FV, YB, UB, YTB, tmp = _buffers_jit(ADp, ADr, dly, win, T, want_yt)
    AD1, AD2, HB, MD, XD = _delay_buffers_jit(dm, delayed)
    XQ = XD if delayed else XP  # the states the PD reads
    bs = loop_scratch(bplan, T, False, BM.shape[0] > 0, None)  # (None without a plan: kernel_bind)
    ym = np.zeros(LB)
    yt = np.zeros(LB)
    u = np.zeros(LB)
    z = np.zeros(LB)
    xf = np.zeros(LB)
    pb = np.zeros(LB, dtype=np.int64)
    for b0 in range(0, n, LB):
        nb = min(LB, n - b0)
        _load_block(b0, nb, pat, ADp, BDp, ADr, BDr, SP, wgt, nscale, umax, uind, AP, AR, PS, PB, XP, XR, u, pb)
        if delayed:
            _load_delay(b0, nb, pat, DA1, DB1, DA2, DB2, dm, AD1, AD2, HB, MD, XD)
        for b in range(nb):
            z[b] = 0.0
            xf[b] = 0.0
        xf_set = False
        engaged = False
        ji = 0
        j = 0
        k = 0
        next_sample = 0
        next_tick = 0
        for step in range(n_steps):
            # (Plant.scale_x4: the delayed copy exists after the first step)
            ji = apply_jumps(nb, ji, step, jstep, jfac, XP, eff, XD, delayed and step > 0)
            if step == next_sample:
                _sample(nb, j, dfac[j], prof[j], eff, effr, nr, XQ, XR, PS, PB, z_noise, pb, dly, win, MB, FV, yt, ym)
                j += 1
                next_sample += sps
            if step == next_tick:
                engaged = engage(nb, k, first_closed, z, engaged)
                xf_set = pid_tick(nb, b0, k, ysp[k], induction[k], engaged, xf_set, ym, yt, PB[1], PB[2], uo, Kp, Ki,
                                  kdtf, decay, z, xf, u, YB, UB, YTB, want_yt, aw, Tu)
                k += 1
                next_tick += spt
            if delayed:
                _advance_delayed(nb, step, u, XD, AD1, AD2, HB, MD)
            _advance(nb, step, u, XP, XR, AP, AR, PB, remi_mode, ratio, rr, tmp)
        if n_steps > 0:
            _block_traces(YB, UB, YTB, want_yt, nb, b0, rowmap, Y, U, YT)
            loop_bench(YB, YTB, UB, nb, b0, BM, bplan, bs)


@njit(cache=True, nogil=True)
def lqg_surface_kernel(pat, ADp, BDp, ADr, BDr, eff, effr, SP, DA1, DB1, DA2, DB2, dm, delayed, remi_mode, ratio, rr, wgt, z_noise, nscale,
                       dfac, prof, dly, win, jstep, jfac, ysp, induction, first_closed, spt, sps, n_steps,
                       umax, uind, Kc, KI, L, FF, CX, spi, Fm, Gm, c4, Tu, aw, kf_in, feedthrough,
                       Y, U, YT, want_yt, rowmap, BM, bplan):
    """LQG/ILQG lanes (study/kernel.lqg_kernel's controller, a 4-state nominal model) on the surface plant
    (outputs as pid_surface_kernel's)."""
    n = pat.shape[0]
    nr = ADr.shape[1]
    T = ysp.shape[0]
    AP, AR, PS, PB, XP, XR, MB, FV, YB, UB, YTB, tmp = _buffers_jit(ADp, ADr, dly, win, T, want_yt)
    AD1, AD2, HB, MD, XD = _delay_buffers_jit(dm, delayed)
    XQ = XD if delayed else XP  # the states the PD reads
    bs = loop_scratch(bplan, T, False, BM.shape[0] > 0, None)  # (None without a plan: kernel_bind)
    H = np.zeros((4, LB))
    ym = np.zeros(LB)
    yt = np.zeros(LB)
    u = np.zeros(LB)
    z = np.zeros(LB)
    pb = np.zeros(LB, dtype=np.int64)
    for b0 in range(0, n, LB):
        nb = min(LB, n - b0)
        _load_block(b0, nb, pat, ADp, BDp, ADr, BDr, SP, wgt, nscale, umax, uind, AP, AR, PS, PB, XP, XR, u, pb)
        if delayed:
            _load_delay(b0, nb, pat, DA1, DB1, DA2, DB2, dm, AD1, AD2, HB, MD, XD)
        for b in range(nb):
            z[b] = 0.0
            for i in range(4):
                H[i, b] = 0.0
        engaged = False
        fresh = False
        ji = 0
        j = 0
        k = 0
        next_sample = 0
        next_tick = 0
        for step in range(n_steps):
            # (Plant.scale_x4: the delayed copy exists after the first step)
            ji = apply_jumps(nb, ji, step, jstep, jfac, XP, eff, XD, delayed and step > 0)
            if step == next_sample:
                _sample(nb, j, dfac[j], prof[j], eff, effr, nr, XQ, XR, PS, PB, z_noise, pb, dly, win, MB, FV, yt, ym)
                j += 1
                next_sample += sps
                fresh = True
            if step == next_tick:
                engaged = engage(nb, k, first_closed, z, engaged)
                s = spi[k]
                lqg_tick(nb, b0, k, ysp[k], CX[s], c4, induction[k], fresh, feedthrough, kf_in, engaged, ym, yt, H,
                         PB[1], PB[2], FF[s], KI, (Kc[:, 0], Kc[:, 1], Kc[:, 2], Kc[:, 3]),
                         (L[:, 0], L[:, 1], L[:, 2], L[:, 3]), z, u, (YB, UB, YTB), want_yt, aw, Tu, Fm, Gm)
                fresh = False
                k += 1
                next_tick += spt
            if delayed:
                _advance_delayed(nb, step, u, XD, AD1, AD2, HB, MD)
            _advance(nb, step, u, XP, XR, AP, AR, PB, remi_mode, ratio, rr, tmp)
        if n_steps > 0:
            _block_traces(YB, UB, YTB, want_yt, nb, b0, rowmap, Y, U, YT)
            loop_bench(YB, YTB, UB, nb, b0, BM, bplan, bs)


#: the surface loops by the name of the paper loop whose controller (and family arguments) they share
LOOPS = {"pid": pid_surface_kernel, "lqg": lqg_surface_kernel}
N_STEPS_ARG = 31  # position of n_steps in the loops' arguments (a warm-up call with 0 steps compiles)
