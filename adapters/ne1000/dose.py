"""Volume delivered in a session from the NE-1000's dispensed counter (no I/O).

The pump's ``DIS`` infused counter is not monotonic over a session: ``DIA``
(and, in our emulator's model, a power cycle) resets it, and ``CLD INF``
clears it.  :class:`DeliveredVolume` turns its readings into one monotonic
volume: a reading below the previous one is a reset, and the volume counted
before it is carried.  The driver reads the counter right before and right
after every command that may reset it (DIA, at each (re)connect), while the
pump is stopped, so no delivered volume falls between two readings.

Units: mL.
"""

from __future__ import annotations

import threading


class DeliveredVolume:
    """Monotonic infused volume (mL) since :meth:`start`, from counter readings."""

    def __init__(self):
        self._lock = threading.Lock()
        self._carried = 0.0  # mL counted before the last reset, minus the reading at start
        self._last: float | None = None
        self.resets = 0  #: counter resets detected

    def start(self, reading_ml: float) -> None:
        """Begin the session at this counter reading (0 mL delivered)."""
        with self._lock:
            self._carried, self._last, self.resets = -float(reading_ml), float(reading_ml), 0

    def observe(self, reading_ml: float) -> bool:
        """Take a counter reading (mL); return True if it shows a reset (the reading went down)."""
        reading_ml = float(reading_ml)
        with self._lock:
            if self._last is None:
                self._carried, self._last = -reading_ml, reading_ml
                return False
            reset = reading_ml < self._last
            if reset:
                self._carried += self._last
                self.resets += 1
            self._last = reading_ml
            return reset

    @property
    def ml(self) -> float:
        """Volume delivered since start (mL), never decreasing."""
        with self._lock:
            return 0.0 if self._last is None else max(0.0, self._carried + self._last)
