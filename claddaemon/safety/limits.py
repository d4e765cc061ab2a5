"""Infusion-rate limiting (a pure function of Python floats).

Units: rates in mg/min, doses in mg, dt in min.
"""

from __future__ import annotations

import math


def limit_rate_scalar(
    u_c: float,
    u_max: float,
    u_prev: float | None = None,
    max_step: float | None = None,
    dose_room: float | None = None,
    dt: float | None = None,
) -> float:
    """Limit a requested rate u_c (mg/min) to what may be commanded; the supervisor calls this every tick.

    Applied in this order:

    1. Non-finite u_c (NaN, +-inf) never passes: it is replaced by u_prev when
       given (hold the last rate), else by 0.  A non-finite u_prev counts as 0.
    2. Step limit |u - u_prev| <= max_step (mg/min per tick), only when both
       u_prev and max_step are given.
    3. Hard limits, which win over the step limit (they may force a larger
       decrease, never an increase): 0 <= u <= u_max (the actuator saturation)
       and u * dt <= dose_room (mg still allowed; needs dt > 0 min).
       A NaN or negative u_max or dose_room counts as 0 (fail safe); a dose_room
       of +inf means no dose limit.

    Returns a float.
    Raises ValueError for a negative or NaN max_step, or dose_room without a
    positive finite dt.
    """
    u = float(u_c)
    if u_prev is not None:
        up = float(u_prev)
        if not math.isfinite(up):
            up = 0.0
        if not math.isfinite(u):
            u = up
        if max_step is not None:
            step = float(max_step)
            if not step >= 0.0:
                raise ValueError(f"max_step must be >= 0 mg/min per tick, got {max_step!r}")
            u = min(max(u, up - step), up + step)
    elif not math.isfinite(u):
        u = 0.0
    hi = float(u_max)
    hi = hi if hi > 0.0 else 0.0
    if dose_room is not None:
        d = float(dt) if dt is not None else math.nan
        if not (math.isfinite(d) and d > 0.0):
            raise ValueError(f"dose_room needs a finite dt > 0 min, got dt={dt!r}")
        room = float(dose_room)
        room = room if room > 0.0 else 0.0
        hi = min(hi, room / d)
    return min(max(u, 0.0), hi)
