"""State estimators behind LQG/ILQG (eq. 14 sampled; see lqg_design).

Both estimate the nominal model's state x (mg) from the marker and the
applied rate.  The measurement model is the paper's eq. (12):
  y - y_sp = C_o (x - x_sp) + v,  i.e.  z = y - y_sp + C_o x_sp = C_o x + v.

* SteadyStateKF: n lanes at once, fixed steady-state gain, regular samples
  (the batch study).
* FilterpyKF: one lane, a filterpy KalmanFilter whose F and Q follow the
  actual step length and which simply skips the update on a missing sample
  (the daemon).  Started at the steady-state covariance it gives the same
  estimates as SteadyStateKF on regular samples.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter

from ..model import LinearModel, zoh_cached
from .lqg_design import process_noise_discrete


class SteadyStateKF:
    """Fixed-gain Kalman filter for n lanes.

    L: (n, 4) posterior gains (lanes may have different designs); the model
    (A, B, C) is the nominal one shared by all lanes.
    """

    def __init__(self, model: LinearModel, L: np.ndarray):
        self.model = model
        self.L = np.atleast_2d(np.asarray(L, dtype=float))
        self.n = self.L.shape[0]
        self._LT = np.ascontiguousarray(self.L.T)
        self.xt = np.zeros((4, self.n))  # lanes last (4, n): the layout the arithmetic uses
        self.c4 = float(model.C[3])
        self._disc: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def x(self) -> np.ndarray:
        """Estimates (n, 4) in mg (a view of xt)."""
        return self.xt.T

    @x.setter
    def x(self, value) -> None:
        v = np.broadcast_to(np.asarray(value, dtype=float), (self.n, 4))
        self.xt = np.ascontiguousarray(v.T)

    def update(self, z: np.ndarray) -> None:
        """Measurement update with z = y - y_sp + C x_sp (n,)."""
        innov = z - self.c4 * self.xt[3]
        self.xt += self._LT * innov

    def predict(self, u: np.ndarray, dt: float) -> None:
        """Time update over dt (min) with the applied rate u (mg/min) held."""
        d = self._disc.get(dt)
        if d is None:
            d = self.prepare(dt)
        self.xt = d[0] @ self.xt + d[1] * u

    def prepare(self, dt: float):
        """The discretisation (Ad, Bd) for steps of dt (min), computed once."""
        d = self._disc.get(dt)
        if d is None:
            ad, bd = zoh_cached(self.model.A, self.model.B, dt)
            d = self._disc[dt] = (np.ascontiguousarray(ad), np.ascontiguousarray(bd[:, None]))
        return d


class FilterpyKF:
    """One-lane Kalman filter on filterpy.KalmanFilter, for irregular or missing samples.

    W: process noise intensity (4, 4); Rd: variance of one marker sample;
    P0: initial covariance (use the design's steady-state prior so that it
    matches SteadyStateKF exactly on regular samples).
    """

    n = 1

    def __init__(self, model: LinearModel, W: np.ndarray, Rd: float, P0: np.ndarray):
        self.model = model
        self.W = np.asarray(W, dtype=float)
        kf = KalmanFilter(dim_x=4, dim_z=1, dim_u=1)
        kf.x = np.zeros((4, 1))
        kf.P = np.array(P0, dtype=float)
        kf.H = model.C.reshape(1, 4).copy()
        kf.R = np.array([[Rd]])
        self.kf = kf
        self._q: dict[float, np.ndarray] = {}

    @property
    def x(self) -> np.ndarray:
        return self.kf.x.reshape(1, 4)

    @x.setter
    def x(self, value) -> None:
        self.kf.x = np.asarray(value, dtype=float).reshape(4, 1).copy()

    @property
    def xt(self) -> np.ndarray:
        """Estimate as (4, 1), the lanes-last layout of SteadyStateKF.xt."""
        return self.kf.x

    def update(self, z) -> None:
        self.kf.update(np.array([[float(np.asarray(z).reshape(-1)[0])]]))

    def prepare(self, dt: float) -> None:
        """Compute the discretisation and the process noise for steps of dt (min) once."""
        zoh_cached(self.model.A, self.model.B, dt)
        if dt not in self._q:
            self._q[dt] = process_noise_discrete(self.model.A, self.W, dt)

    def predict(self, u, dt: float) -> None:
        ad, bd = zoh_cached(self.model.A, self.model.B, dt)
        q = self._q.get(dt)
        if q is None:
            q = self._q[dt] = process_noise_discrete(self.model.A, self.W, dt)
        self.kf.predict(u=np.array([[float(np.asarray(u).reshape(-1)[0])]]), B=bd.reshape(4, 1), F=ad, Q=q)
