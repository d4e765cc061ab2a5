"""The session schedule (shared by study and daemon) and the study's control step.

`SessionPlan` turns a Scenario and a Timing into per-tick arrays (time,
set point, induction flag); the daemon and the study engine both run from it.
`control_step` is the study's tick for many lanes (the paper's saturation
block, induction open loop).  The daemon's tick (claddaemon.loop.daemon) uses
the same controllers but adds marker validation, the safety supervisor and
the pump read-back; tests/test_daemon.py
(test_embedded_lockstep_session_equals_study_session) holds the two equal to
1e-9 on a lock-step session.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np

from .control.base import Controller
from .scenario import Scenario


def saturate(u_c, u_max):
    """The paper's saturation block (Sec. 2.6): u in [0, u_max]; NaN -> 0 (pump off)."""
    return np.fmin(np.fmax(u_c, 0.0), u_max)  # fmax drops NaN in favour of 0


@dataclasses.dataclass(frozen=True)
class Timing:
    """Pump update period T_u and monitor sample period T_y (s), noise intensity V."""

    Tu_s: float = 5.0
    Ty_s: float | None = None
    V: float = 1e-6

    def __post_init__(self):
        for name in ("Tu_s", "Ty_s"):
            v = getattr(self, name)
            if v is not None and not (v > 0 and math.isfinite(v) and abs(v * 1000 - round(v * 1000)) < 1e-9):
                raise ValueError(f"{name} = {v}: must be a positive number of whole milliseconds")
        if not (self.V >= 0 and math.isfinite(self.V)):
            raise ValueError(f"V = {self.V}: must be >= 0")

    @property
    def ty_s(self) -> float:
        return self.Tu_s if self.Ty_s is None else self.Ty_s

    @property
    def Tu(self) -> float:
        """T_u in min."""
        return self.Tu_s / 60.0

    @property
    def Ty(self) -> float:
        """T_y in min."""
        return self.ty_s / 60.0

    @property
    def base_ms(self) -> int:
        """Integration step (ms): the gcd of T_u and T_y."""
        return math.gcd(round(self.Tu_s * 1000), round(self.ty_s * 1000))


class SessionPlan:
    """Per-tick schedule for a scenario at a timing (tick k at t_k = k T_u)."""

    def __init__(self, scenario: Scenario, timing: Timing):
        self.scenario = scenario
        self.timing = timing
        tu_ms = round(timing.Tu_s * 1000)
        self.n_ticks = int(round(scenario.duration_min * 60000 / tu_ms))
        k = np.arange(self.n_ticks)
        self.t = k * tu_ms / 60000.0
        self.y_sp = np.array([scenario.setpoint(t) for t in self.t])
        self.induction = self.t < scenario.induction_min
        ck = np.flatnonzero(~self.induction)
        self.first_closed = int(ck[0]) if ck.size else self.n_ticks
        self.base_ms = timing.base_ms
        self.steps_per_tick = tu_ms // self.base_ms
        self.steps_per_sample = round(timing.ty_s * 1000) // self.base_ms
        self.n_steps = self.n_ticks * self.steps_per_tick
        self.n_samples = self.n_steps // self.steps_per_sample + 1

    def step_time(self, step: int) -> float:
        """Time (min) of integration step `step` (exact for whole ms)."""
        return step * self.base_ms / 60000.0

    def disturbance(self, t: float) -> float:
        return self.scenario.disturbance(t, self.timing.Tu)

    def state_jumps(self) -> dict[int, float]:
        """step -> factor on x4, for disturbance_mode 'state'."""
        out: dict[int, float] = {}
        if self.scenario.disturbance_mode != "state":
            return out
        for d in self.scenario.disturbances:
            a, b = d.window(self.timing.Tu)
            sa, sb = (int(math.ceil(v * 60000 / self.base_ms - 1e-9)) for v in (a, b))
            out[sa] = out.get(sa, 1.0) * d.factor
            out[sb] = out.get(sb, 1.0) / d.factor
        return out

    def output_factor(self, t: float) -> float:
        return self.disturbance(t) if self.scenario.disturbance_mode == "output" else 1.0


def control_step(ctrl: Controller, plan: SessionPlan, k: int, y, fresh: bool, u_max,
                 induction_rate, limit: Callable = saturate):
    """One control tick k for all lanes of `ctrl`: returns (u_c, u).

    During induction the controller observes (its estimator and derivative
    filter track) but the pump runs open loop at `induction_rate`; at the
    first closed-loop tick the controller is engaged (integrators from zero).
    """
    if k == plan.first_closed:
        ctrl.engage()
    u_c = ctrl.update(y, plan.y_sp[k], fresh)
    if plan.induction[k]:
        u = np.broadcast_to(np.asarray(induction_rate, dtype=float), u_c.shape).copy()
    else:
        u = limit(u_c, u_max)
    return u_c, u
