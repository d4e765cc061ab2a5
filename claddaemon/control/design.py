"""Controller designs and their construction for lanes.

A ControllerDesign names one of the paper's controllers (PID; LQG with rho;
ILQG with rho and K_I).  `build_controllers` turns a list of per-lane designs
into as few vectorised controller objects as possible (one PID, one LQG
family), the same classes the daemon uses for its single lane.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from ..model import NOMINAL, LinearModel, Patient, linearise
from .estimators import FilterpyKF, SteadyStateKF
from .lqg import LQGController
from .lqg_design import LQGDesign, design_lqg
from .pid import PIDController

KINDS = ("pid", "lqg", "ilqg")


@dataclasses.dataclass(frozen=True)
class ControllerDesign:
    """kind: pid | lqg | ilqg; rho: LQR state weight on x4 (lqg/ilqg); KI: ILQG integral gain."""

    kind: str
    rho: float | None = None
    KI: float = 0.0

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"controller kind {self.kind!r} is not one of {KINDS}")
        if self.kind == "pid" and (self.rho is not None or self.KI):
            raise ValueError("pid takes no rho or KI (its gains come from the tuner)")
        if self.kind in ("lqg", "ilqg") and not (self.rho and self.rho > 0):
            raise ValueError(f"{self.kind} needs rho > 0, got {self.rho}")
        if self.kind == "lqg" and self.KI:
            raise ValueError("lqg has KI = 0; use kind 'ilqg' for integral action")
        if self.kind == "ilqg" and not self.KI > 0:
            raise ValueError(f"ilqg needs KI > 0, got {self.KI}")

    @property
    def label(self) -> str:
        if self.kind == "pid":
            return "pid"
        s = f"{self.kind} rho={self.rho:g}"
        return s + (f" KI={self.KI:g}" if self.kind == "ilqg" else "")


PAPER_DESIGNS = (
    ControllerDesign("pid"),
    ControllerDesign("lqg", rho=1e13),
    ControllerDesign("lqg", rho=1e6),
    ControllerDesign("ilqg", rho=1e13, KI=10.0),
    ControllerDesign("ilqg", rho=1e6, KI=1.0),
)
DEFAULT_DESIGNS = {"pid": PAPER_DESIGNS[0], "lqg": PAPER_DESIGNS[1], "ilqg": PAPER_DESIGNS[3]}


@dataclasses.dataclass(frozen=True)
class DesignBasis:
    """What every design is based on: the nominal patient linearised at u_o = frac x u_max."""

    nominal: Patient = NOMINAL
    u_o_frac: float = 0.1
    q_reading: str = "scalar"
    noise_model: str = "continuous"
    Tf_factor: float = 5.0  # T_f = Tf_factor x T_u (Sec. 3.1)
    kf_input: str = "applied-integral"  # estimator input, see LQGController.propagate
    feedthrough: bool = False  # LQG output from the posterior (True) or prior (False, paper) estimate
    # PID crossover (rad/min).  None: our tuner's automatic "balanced" choice
    # (wc ~ 1.5 rad/min, Ms ~ 1.4), which amplifies V = 1e-4 noise into
    # bang-bang saturation.  0.2 rad/min reproduces the paper's PID rows
    # (docs/reproduction.md), so it is the default.
    pid_wc: float | None = 0.2
    # integrator anti-windup of PID and ILQG: "clamp" is the paper's (Sec. 3.1);
    # "none" and "conditional" exist to study its effect (docs/reproduction.md)
    anti_windup: str = "clamp"

    @functools.cached_property
    def model(self) -> LinearModel:
        return linearise(self.nominal, self.u_o_frac * self.nominal.u_max)

    @property
    def u_max(self) -> float:
        return self.nominal.u_max


@functools.lru_cache(maxsize=64)
def pid_tuning(basis: DesignBasis, Tu: float):
    """PID gains from our pidtune on the nominal linear model (Tu in min).

    The zero-order hold is in the loop as a delay T_u/2 and the derivative
    filter T_f = 5 T_u is part of the design (docs/reproduction.md, ambiguity 6).
    """
    from .pidtune import pidtune

    return pidtune(basis.model.state_space(), "PID", wc=basis.pid_wc, delay=Tu / 2.0, Tf=basis.Tf_factor * Tu)


@functools.lru_cache(maxsize=256)
def lqg_design(basis: DesignBasis, rho: float, KI: float, V: float, T_update: float) -> LQGDesign:
    return design_lqg(basis.model, basis.u_max, rho, KI, V, T_update, basis.q_reading, basis.noise_model)


def build_controllers(designs: list[ControllerDesign], Tu: float, Ty: float, V, u_max,
                      basis: DesignBasis = DesignBasis(), estimator: str = "steady"):
    """Controllers for lanes with the given per-lane designs and noise intensities V.

    Returns [(controller, lane index)] where the index is a slice when the
    lanes of a family are contiguous.  estimator: "steady" (vectorised,
    fixed gain) or "filterpy" (one lane; irregular/missing samples).
    """
    u_max = np.broadcast_to(np.asarray(u_max, dtype=float), (len(designs),))
    V = np.broadcast_to(np.asarray(V, dtype=float), (len(designs),))
    T_update = max(Tu, Ty)
    out = []
    pid_lanes = [i for i, d in enumerate(designs) if d.kind == "pid"]
    lqg_lanes = [i for i, d in enumerate(designs) if d.kind != "pid"]
    if pid_lanes:
        t = pid_tuning(basis, Tu)
        ctrl = PIDController(t.Kp, t.Ki, t.Kd, t.Tf, basis.model.u_o, u_max[pid_lanes], basis.anti_windup)
        out.append((ctrl, _index(pid_lanes)))
    if lqg_lanes:
        ds = [lqg_design(basis, designs[i].rho, designs[i].KI, float(V[i]), T_update) for i in lqg_lanes]
        Kc = np.stack([d.Kc for d in ds])
        KI = np.array([d.KI for d in ds])
        if estimator == "steady":
            est = SteadyStateKF(basis.model, np.stack([d.L for d in ds]))
        elif estimator == "filterpy":
            if len(ds) != 1:
                raise ValueError("the filterpy estimator runs one lane")
            est = FilterpyKF(basis.model, ds[0].W, ds[0].Rd, ds[0].P_prior)
        else:
            raise ValueError(f"estimator must be 'steady' or 'filterpy', not {estimator!r}")
        out.append((LQGController(basis.model, Kc, KI, est, u_max[lqg_lanes], basis.kf_input, basis.feedthrough,
                                  basis.anti_windup), _index(lqg_lanes)))
    return out


def _index(lanes: list[int]):
    if lanes == list(range(lanes[0], lanes[-1] + 1)):
        return slice(lanes[0], lanes[-1] + 1)
    return np.array(lanes)


def design_report(basis: DesignBasis, Tu: float, V: float, Ty: float | None = None) -> dict:
    """Designed gains for design.json: PID gains/margins, LQR and Kalman gains."""
    Ty = Tu if Ty is None else Ty
    rep = {"Tu_min": Tu, "Ty_min": Ty, "V": V, "u_o": basis.model.u_o, "y_o": basis.model.y_o,
           "C": basis.model.C.tolist(), "pid": pid_tuning(basis, Tu).as_dict(), "lqg": []}
    for d in PAPER_DESIGNS[1:]:
        rep["lqg"].append({"kind": d.kind, **lqg_design(basis, d.rho, d.KI, V, max(Tu, Ty)).as_dict()})
    return rep
