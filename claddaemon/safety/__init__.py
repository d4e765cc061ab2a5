"""Safety supervisor of the CLAD controller (IEC 60601-1-10 style), pure logic.

Units: session time in min, rates in mg/min, doses in mg, marker y and set
points dimensionless in [0, 1].  See docs/safety.md for the hazard table.
"""

from .alarms import ALARM_SPECS, Alarm, AlarmKind, AlarmManager, Priority
from .config import SafetyConfig
from .limits import limit_rate_scalar
from .marker import MarkerCondition, MarkerValidator, MarkerVerdict
from .events import AlarmEvent, ModeChange, SupervisorEvent
from .supervisor import AUTOMATIC, COMMANDS, Decision, Mode, SafetySupervisor, TickContext

__all__ = [
    "ALARM_SPECS",
    "AUTOMATIC",
    "COMMANDS",
    "Alarm",
    "AlarmKind",
    "AlarmEvent",
    "AlarmManager",
    "Decision",
    "MarkerCondition",
    "MarkerValidator",
    "MarkerVerdict",
    "Mode",
    "ModeChange",
    "Priority",
    "SafetyConfig",
    "SafetySupervisor",
    "SupervisorEvent",
    "TickContext",
    "limit_rate_scalar",
]
