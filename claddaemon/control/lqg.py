"""LQG and ILQG output feedback (eqs. 11-17 and Sec. 2.5).

u_lqg  = u_sp - K_C (x_hat - x_sp)                      (eq. 13)
u_ilqg = u_lqg + K_I z,   dz/dt = y_sp - y              (Sec. 2.5)

x_sp, u_sp: steady state of the nominal model for the set point (eqs. 4-5).
x_hat comes from an estimator (estimators.py).  Plain LQG is K_I = 0.
Lanes may carry different designs (gains per lane) but share the nominal model.
"""

from __future__ import annotations

import numpy as np

from ..model import LinearModel
from .base import Controller


class LQGController(Controller):
    kind = "lqg"

    def __init__(self, model: LinearModel, Kc, KI, estimator, u_max, kf_input: str = "applied", feedthrough: bool = False,
                 anti_windup: str = "clamp"):
        super().__init__(u_max, anti_windup)
        if kf_input not in ("applied", "lqg", "applied-integral"):
            raise ValueError(f"kf_input must be 'applied', 'applied-integral' or 'lqg', not {kf_input!r}")
        self.kf_input = kf_input
        self.feedthrough = feedthrough
        n = self.n
        self.model = model
        self.Kc = np.broadcast_to(np.asarray(Kc, dtype=float), (n, 4)).copy()
        self._KcT = np.ascontiguousarray(self.Kc.T)
        self.KI = np.broadcast_to(np.asarray(KI, dtype=float), (n,)).copy()
        self.kind = "ilqg" if np.all(self.KI != 0) else "lqg"
        if estimator.n != n:
            raise ValueError(f"estimator has {estimator.n} lanes, controller {n}")
        self.est = estimator
        self._P0 = np.array(estimator.kf.P, dtype=float) if hasattr(estimator, "kf") else None
        self.c4 = float(model.C[3])
        self._sp_key = None
        self._sp = None

    @property
    def ki(self) -> np.ndarray:
        return self.KI

    def bumpless(self, u, mask=None) -> None:
        """Re-engage at the current rate u without a jump, consistently with the estimator.

        Absorbing the difference into the ILQG integrator would feed the estimator
        (kf_input "applied-integral") a rate that was never given, and it diverges
        (found by the soak).  Instead the integral restarts from zero and the estimate
        is moved along the model's steady-state direction g = -A^-1 B (mg per mg/min)
        until the LQG law gives u: x_hat += a g with a = (u_lqg - u) / (K_C g).
        """
        m = np.ones(self.n, dtype=bool) if mask is None else np.asarray(mask)
        u = np.broadcast_to(np.asarray(u, dtype=float), (self.n,))
        x = np.asarray(self.est.x, dtype=float)
        ff = self._sp[3] if self._sp is not None else self.u_c - self.KI * self.z + np.einsum("ij,ij->i", self.Kc, x)
        u_lqg = ff - np.einsum("ij,ij->i", self.Kc, x)  # the LQG law at the current estimate
        g = -np.linalg.solve(self.model.A, self.model.B)
        kg = self.Kc @ g
        a = np.where(m & (kg != 0), (u_lqg - u) / np.where(kg != 0, kg, 1.0), 0.0)
        self.est.x = x + a[:, None] * g[None, :]
        self.z = np.where(m, 0.0, self.z)
        self.u_c = np.where(m, u, self.u_c)
        self.engaged |= m

    def reset(self, u) -> None:
        super().reset(u)
        u = np.broadcast_to(np.asarray(u, dtype=float), (self.n,))
        self.est.x = np.asarray(self.model.x_ss(u), dtype=float).reshape(self.n, 4)
        if hasattr(self.est, "kf"):
            self.est.kf.P = self._P0.copy()

    def healthy(self) -> bool:
        return super().healthy() and bool(np.all(np.isfinite(self.est.x)))

    def state_dict(self) -> dict:
        out = super().state_dict()
        out["xhat"] = np.asarray(self.est.x).tolist()
        if hasattr(self.est, "kf"):
            out["P"] = self.est.kf.P.tolist()
        return out

    def load_state(self, state: dict) -> None:
        super().load_state(state)
        x = np.asarray(state["xhat"], dtype=float)
        if x.shape != np.asarray(self.est.x).shape:
            raise ValueError(f"controller state xhat: shape {x.shape}, expected {np.asarray(self.est.x).shape}")
        self.est.x = x.copy()
        if "P" in state and hasattr(self.est, "kf"):
            self.est.kf.P = np.asarray(state["P"], dtype=float)

    def _setpoint(self, y_sp):
        """(x_sp (.., 4), u_sp, C x_sp, u_sp + K_C x_sp), cached for a repeated scalar y_sp."""
        key = float(y_sp) if np.ndim(y_sp) == 0 else None
        if key is not None and key == self._sp_key:
            return self._sp
        x_sp, u_sp = self.model.setpoint(y_sp)
        x_sp = np.asarray(x_sp)
        cx = self.c4 * x_sp[..., 3]
        ff = u_sp + (self.Kc * np.atleast_2d(x_sp)).sum(axis=1)
        sp = (x_sp, u_sp, cx, ff)
        if key is not None:
            self._sp_key, self._sp = key, sp
        return sp

    def update(self, y, y_sp, fresh: bool = True) -> np.ndarray:
        y = np.asarray(y, dtype=float)
        _, _, cx, ff = self._setpoint(y_sp)
        if self.feedthrough and fresh:
            self.est.update(y - y_sp + cx)
        # u_c = u_sp - K_C (x_hat - x_sp) + K_I z (eq. 13); without feed-through (the
        # paper's continuous filter) x_hat is the prior: samples before t_k only
        u_c = ff - np.einsum("in,in->n", self._KcT, self.est.xt) + self.KI * self.z
        if fresh and not self.feedthrough:
            self.est.update(y - y_sp + cx)
        self.e = y_sp - y
        self._anti_windup(u_c)
        self.u_c = u_c
        return u_c

    def propagate(self, u, dt: float, integrate=True) -> None:
        u = np.asarray(u, dtype=float)
        # the estimator's input (docs/reproduction.md, ambiguity 6c): "applied" = the rate the
        # pump delivered; "lqg" = the LQG block's own unsaturated output
        # u_c - K_I z (a self-contained LQG with the integral action and the
        # saturation outside it), the applied rate while not engaged.
        # While not engaged (induction, hold, fall-back, manual) the estimator sees the rate given.
        kiz = self.KI * self.z
        if self.kf_input == "lqg":
            u_kf = np.where(self.engaged, self.u_c - kiz, u)
        elif self.kf_input == "applied-integral":
            u_kf = np.where(self.engaged, u - kiz, u)
        else:
            u_kf = u
        self._integrate(dt, integrate)
        self.est.predict(u_kf, dt)

    def prepare(self, dt: float) -> None:
        self.est.prepare(dt)

    def telemetry(self) -> dict:
        d = super().telemetry()
        d["xhat"] = [float(v) for v in self.est.x[0]]
        return d
