"""Patient model: 4-compartment Schnider propofol PK and sigmoid-Emax PD.

Equation numbers refer to Chakravarty et al., IFAC 2020 (the paper).
Units: drug amounts x in mg, time in min, infusion rate u in mg/min,
rate constants in 1/min.  The marker y is dimensionless (E0 = 0, Emax = 1).

Everything here works on a single patient or on stacked arrays of patients
("lanes"): matrices carry a leading lane axis (n, 4, 4).
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import scipy.linalg

KE0 = 0.456  # 1/min, Schnider 1999: k41 = ke0
EFFECT_RATIO = 1e-5  # k14 = 1e-5 * k41 (docs/reproduction.md, ambiguity 1)
X50_NOMINAL = 6.8e-5  # mg, effect-site amount at half effect (paper Sec. 3.1)
GAMMA_NOMINAL = 3.0965  # Hill coefficient (paper Sec. 3.1)


@dataclasses.dataclass(frozen=True)
class Patient:
    """Demographics and PD parameters of one patient.

    age in yr, height in cm, weight in kg, sex "M" or "F"; x50 in mg.
    """

    id: str
    age: float
    height: float
    weight: float
    sex: str
    x50: float = X50_NOMINAL
    gamma: float = GAMMA_NOMINAL
    e0: float = 0.0
    emax: float = 1.0

    @property
    def u_max(self) -> float:
        """Maximum infusion rate, 1 mg/kg/min x weight (paper Sec. 3.1), mg/min."""
        return 1.0 * self.weight


NOMINAL = Patient("nominal", 35.5, 177.5, 79.5, "M")


def lean_body_mass(weight: float, height: float, sex: str) -> float:
    """James lean body mass in kg (weight kg, height cm)."""
    if sex == "M":
        return 1.1 * weight - 128.0 * (weight / height) ** 2
    return 1.07 * weight - 148.0 * (weight / height) ** 2


def schnider_rates(p: Patient) -> dict[str, float]:
    """Schnider 1998 rate constants (1/min) with k14 = 1e-5 k41, k41 = ke0."""
    lbm = lean_body_mass(p.weight, p.height, p.sex)
    v1 = 4.27
    v2 = 18.9 - 0.391 * (p.age - 53.0)
    v3 = 238.0
    cl1 = 1.89 + 0.0456 * (p.weight - 77.0) - 0.0681 * (lbm - 59.0) + 0.0264 * (p.height - 177.0)
    cl2 = 1.29 - 0.024 * (p.age - 53.0)
    cl3 = 0.836
    k = {
        "k10": cl1 / v1,
        "k12": cl2 / v1,
        "k13": cl3 / v1,
        "k21": cl2 / v2,
        "k31": cl3 / v3,
        "k41": KE0,
    }
    k["k14"] = EFFECT_RATIO * k["k41"]
    bad = [name for name, v in k.items() if not (np.isfinite(v) and v > 0)]
    if bad:
        raise ValueError(
            f"patient {p.id!r}: Schnider covariates give non-positive rate constants {bad} "
            f"(age {p.age} yr, height {p.height} cm, weight {p.weight} kg, sex {p.sex})"
        )
    return k


def pk_matrices(p: Patient) -> tuple[np.ndarray, np.ndarray]:
    """A (4x4, 1/min) and B (4, dimensionless) of eqs. (1)-(2)."""
    k = schnider_rates(p)
    a = np.array(
        [
            [-(k["k10"] + k["k12"] + k["k13"] + k["k14"]), k["k21"], k["k31"], k["k41"]],
            [k["k12"], -k["k21"], 0.0, 0.0],
            [k["k13"], 0.0, -k["k31"], 0.0],
            [k["k14"], 0.0, 0.0, -k["k41"]],
        ]
    )
    b = np.array([1.0, 0.0, 0.0, 0.0])
    return a, b


def hill(x4, x50, gamma, e0=0.0, emax=1.0):
    """Sigmoid-Emax PD, eq. (3): marker y from effect-site amount x4 (mg)."""
    r = np.power(np.maximum(x4, 0.0) / x50, gamma)
    return e0 + emax * r / (1.0 + r)


def hill_inverse(y, x50, gamma, e0=0.0, emax=1.0):
    """x4 (mg) that gives marker y, the inverse of eq. (3); y in (e0, e0 + emax)."""
    f = (np.asarray(y) - e0) / emax
    return x50 * np.power(f / (1.0 - f), 1.0 / gamma)


def hill_slope(x4, x50, gamma, emax=1.0):
    """dy/dx4 in closed form, eq. (10), 1/mg."""
    r = np.power(x4 / x50, gamma)
    return emax / x50 * gamma * np.power(x4 / x50, gamma - 1.0) / (1.0 + r) ** 2


def steady_state_x(a: np.ndarray, b: np.ndarray, u):
    """x_ss = -A^-1 B u_ss, eq. (4); x in mg for u in mg/min."""
    return -np.linalg.solve(a, b) * np.asarray(u, dtype=float)[..., None]


@dataclasses.dataclass(frozen=True)
class LinearModel:
    """Linearisation of the nominal plant about (y_o, x_o, u_o), eqs. (6)-(10)."""

    A: np.ndarray  # 1/min
    B: np.ndarray  # (4,)
    C: np.ndarray  # (4,), 1/mg
    u_o: float  # mg/min
    x_o: np.ndarray  # mg
    y_o: float
    patient: Patient

    def x_ss(self, u):
        """Steady state of the model for rate u (mg/min), eq. (4)."""
        return steady_state_x(self.A, self.B, u)

    def u_for_y(self, y):
        """Steady-state rate (mg/min) for marker y under the nominal nonlinear PD (eqs. 4-5)."""
        p = self.patient
        x4 = hill_inverse(y, p.x50, p.gamma, p.e0, p.emax)
        gain4 = -np.linalg.solve(self.A, self.B)[3]
        return x4 / gain4

    def setpoint(self, y_sp):
        """(x_sp, u_sp): steady state of the nominal model for set point y_sp."""
        u_sp = self.u_for_y(y_sp)
        return self.x_ss(u_sp), u_sp

    def state_space(self):
        """The perturbation model as a python-control state-space system (time in min)."""
        import control

        return control.ss(self.A, self.B.reshape(4, 1), self.C.reshape(1, 4), 0.0)


def linearise(p: Patient, u_o: float) -> LinearModel:
    """Linearise the PK-PD model of patient p at steady-state rate u_o (mg/min)."""
    a, b = pk_matrices(p)
    x_o = steady_state_x(a, b, u_o)
    y_o = float(hill(x_o[3], p.x50, p.gamma, p.e0, p.emax))
    c = np.array([0.0, 0.0, 0.0, float(hill_slope(x_o[3], p.x50, p.gamma, p.emax))])
    return LinearModel(a, b, c, float(u_o), x_o, y_o, p)


def zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation over dt (min).

    Works on one system (4x4, 4) or stacked lanes (n, 4, 4), (n, 4); b may
    also be a matrix (n, 4, m) of several inputs.  Returns (Ad, Bd) with
    x[k+1] = Ad x[k] + Bd u[k] for u held constant over the step.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    vec_b = b.ndim == a.ndim - 1
    if vec_b:
        b = b[..., None]
    n, m = a.shape[-1], b.shape[-1]
    lead = a.shape[:-2]
    big = np.zeros(lead + (n + m, n + m))
    big[..., :n, :n] = a * dt
    big[..., :n, n:] = b * dt
    e = _expm(big)
    ad = e[..., :n, :n]
    bd = e[..., :n, n:]
    return ad, (bd[..., 0] if vec_b else bd)


def _expm(m: np.ndarray) -> np.ndarray:
    if m.ndim == 2:
        return scipy.linalg.expm(m)
    return np.stack([scipy.linalg.expm(x) for x in m.reshape((-1,) + m.shape[-2:])]).reshape(m.shape)


@functools.lru_cache(maxsize=256)
def _zoh_cached(key: bytes, shape: tuple, dt: float):
    a = np.frombuffer(key[: 8 * shape[0] * shape[0]]).reshape(shape[0], shape[0])
    b = np.frombuffer(key[8 * shape[0] * shape[0]:])
    return zoh(a, b, dt)


def zoh_cached(a: np.ndarray, b: np.ndarray, dt: float):
    """zoh() for one system, memoised on (A, B, dt): the daemon's irregular steps repeat."""
    a = np.ascontiguousarray(a, dtype=float)
    b = np.ascontiguousarray(b, dtype=float)
    return _zoh_cached(a.tobytes() + b.tobytes(), a.shape, float(dt))


class Plant:
    """The nonlinear patient plant for n lanes, integrated exactly.

    State x (n, 4) in mg.  Between rate changes the PK is linear with
    piecewise-constant u, so `advance(u, dt)` is exact for any dt (min).
    The marker is y = hill(d * x4): the effect-site disturbance d (default 1)
    scales x4 as an output disturbance (docs/reproduction.md, ambiguity 4, reading
    "output"); `scale_x4` applies the other reading (a jump of the state).
    """

    def __init__(self, patients: list[Patient]):
        self.patients = list(patients)
        mats = [pk_matrices(p) for p in self.patients]
        self.A = np.stack([m[0] for m in mats])
        self.B = np.stack([m[1] for m in mats])
        self.x50 = np.array([p.x50 for p in self.patients])
        self.gamma = np.array([p.gamma for p in self.patients])
        self.e0 = np.array([p.e0 for p in self.patients])
        self.emax = np.array([p.emax for p in self.patients])
        self.u_max = np.array([p.u_max for p in self.patients])
        self._unit_pd = bool(np.all(self.e0 == 0.0) and np.all(self.emax == 1.0))
        self._xt = np.zeros((4, len(self.patients)))  # lanes last: each compartment is a contiguous row
        self._disc: dict[float, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def n(self) -> int:
        return len(self.patients)

    @property
    def x(self) -> np.ndarray:
        """State (n, 4) in mg (a view: writing to it changes the plant)."""
        return self._xt.T

    def _discretised(self, dt: float):
        """(Ad, Bd) for step dt (min), cached per dt, lanes last: Ad (4, 4, n), Bd (4, n)."""
        if len(self._disc) > 64:
            self._disc.clear()
        ad, bd = zoh(self.A, self.B, dt)
        d = self._disc[dt] = (np.ascontiguousarray(ad.transpose(1, 2, 0)), np.ascontiguousarray(bd.T))
        return d

    def advance(self, u, dt: float) -> None:
        """Integrate over dt (min) with rate u (mg/min, shape (n,)) held constant."""
        if dt <= 0.0:
            return
        d = self._disc.get(dt) or self._discretised(dt)
        self._xt = np.einsum("ijn,jn->in", d[0], self._xt) + d[1] * np.asarray(u, dtype=float)

    def output(self, d=1.0):
        """True marker y (n,) with effect-site output disturbance factor d."""
        x4 = d * self._xt[3]
        if self._unit_pd:  # E0 = 0, Emax = 1 (the paper): the same formula with fewer operations
            r = np.power(np.maximum(x4, 0.0) / self.x50, self.gamma)
            return r / (1.0 + r)
        return hill(x4, self.x50, self.gamma, self.e0, self.emax)

    def scale_x4(self, factor) -> None:
        """Multiply the effect-site amount (state-jump reading of the disturbance)."""
        self._xt[3] *= factor
