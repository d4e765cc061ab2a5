"""What the safety supervisor reports: typed events (times in min).

Every event is a frozen dataclass with a `type` tag; `to_dict()` gives the
JSON form the session record stores (docs/record.md), e.g. a mode change as
{"t", "type": "mode", "from", "to", "reason"}.  The loop turns each event
into one record/telemetry event with `level`, `kind` and `message`
(`claddaemon.loop.daemon.ControlLoop`), so these names are the contract
between the supervisor and everything after it.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar


@dataclasses.dataclass(frozen=True, slots=True)
class SupervisorEvent:
    """Base of every supervisor event: session time t (min)."""

    t: float
    type: ClassVar[str] = "event"

    def fields(self) -> dict[str, Any]:
        """The event's fields without t and type, as recorded."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "t"}

    def to_dict(self) -> dict[str, Any]:
        """The recorded (JSON) form: {"t", "type", **fields}."""
        return {"t": float(self.t), "type": self.type, **self.fields()}

    # how the loop records it
    def level(self) -> str:
        return "INFO"

    def kind(self) -> str:
        return self.type

    def message(self) -> str:
        return str(self.fields())


@dataclasses.dataclass(frozen=True, slots=True)
class AlarmEvent(SupervisorEvent):
    """An alarm transition: event in raised | reraised | condition_cleared | acknowledged | cleared."""

    event: str
    alarm: str  # the alarm kind (recorded as "kind")
    priority: str
    text: str  # the alarm's message (recorded as "message")
    type: ClassVar[str] = "alarm"

    def fields(self) -> dict[str, Any]:
        return {"event": self.event, "kind": self.alarm, "priority": self.priority, "message": self.text}

    def level(self) -> str:
        return f"ALARM_{self.priority.upper()}" if self.event == "raised" else "INFO"

    def kind(self) -> str:
        return f"alarm_{self.alarm}"

    def message(self) -> str:
        return f"{self.alarm} {self.event}: {self.text}".strip()


@dataclasses.dataclass(frozen=True, slots=True)
class ModeChange(SupervisorEvent):
    """The supervisor's mode changed from `old` to `new` (Mode values) for `reason`."""

    old: str
    new: str
    reason: str
    type: ClassVar[str] = "mode"

    def fields(self) -> dict[str, Any]:
        return {"from": self.old, "to": self.new, "reason": self.reason}

    def message(self) -> str:
        return f"{self.old} -> {self.new}: {self.reason}"


@dataclasses.dataclass(frozen=True, slots=True)
class CommandEvent(SupervisorEvent):
    """An operator command (or induction call), accepted or refused, with the reason."""

    command: str  # recorded as "kind"
    value: Any
    accepted: bool
    reason: str
    type: ClassVar[str] = "command"

    def fields(self) -> dict[str, Any]:
        return {"kind": self.command, "value": self.value, "accepted": self.accepted, "reason": self.reason}


@dataclasses.dataclass(frozen=True, slots=True)
class LimitEvent(SupervisorEvent):
    """A limit engaged or lifted (limit: e.g. "umax_time")."""

    limit: str
    action: str
    type: ClassVar[str] = "limit"


@dataclasses.dataclass(frozen=True, slots=True)
class FeedforwardError(SupervisorEvent):
    """The fallback feedforward raised or returned a non-finite rate; the fallback cap is used."""

    error: str
    type: ClassVar[str] = "feedforward_error"


@dataclasses.dataclass(frozen=True, slots=True)
class ExitEvent(SupervisorEvent):
    """Session end: the exit policy (stop | hold) and the rate left on the pump (mg/min)."""

    policy: str
    rate: float
    type: ClassVar[str] = "exit"


@dataclasses.dataclass(frozen=True, slots=True)
class RestoreEvent(SupervisorEvent):
    """The supervisor was rebuilt from a recorded state (mode and rate as recorded)."""

    mode: str
    rate: float
    type: ClassVar[str] = "restore"


@dataclasses.dataclass(frozen=True, slots=True)
class DoseGap(SupervisorEvent):
    """Time no decision covered (skipped ticks, a stalled process, daemon down time), accounted at the
    rate in force before this tick's decision: from t_from to t (min), rate (mg/min), dose (mg)."""

    t_from: float
    minutes: float
    rate: float
    dose_mg: float
    dose_total_mg: float
    type: ClassVar[str] = "dose_gap"

    def level(self) -> str:
        return "WARN"

    def message(self) -> str:
        return (f"{self.minutes:.3g} min without a tick (stall, skipped ticks or down time): {self.dose_mg:.4g} mg "
                f"at {self.rate:.4g} mg/min accounted, session dose {self.dose_total_mg:.4g} mg")
