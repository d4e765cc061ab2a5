"""The shared serial-port layer: every serial driver opens its port here.

``open_port`` opens a pyserial port with explicit line settings (8N1, no handshake by
default, exclusive).  It is also the one place a byte capture hooks in
(``claddaemon.capture``): while a capture is installed, the returned port is a thin
wrapper that records every byte read and written, with its time, and otherwise behaves
as the pyserial object.  Protocol code never sees the difference.
"""

from __future__ import annotations

import contextlib

#: the active capture (claddaemon.capture.Capture) or None; set with install_capture()
_capture = None


def install_capture(capture) -> None:
    """Route every port opened from now on through `capture` (None: stop capturing)."""
    global _capture
    _capture = capture


def active_capture():
    """The installed capture, or None."""
    return _capture


def open_port(path: str, baud: int, *, device: str = "", bytesize: int = 8, parity: str = "N",
              stopbits: int = 1, timeout: float | None = 0.05, write_timeout: float | None = 1.0,
              exclusive: bool | None = True):
    """Open `path` at `baud` (8N1, no XON/XOFF, RTS/CTS or DSR/DTR handshake); the input
    buffer is flushed.  device: a label for the capture ("pump", "monitor"); exclusive: lock
    the port against a second opener (None: pyserial's default)."""
    import serial

    ser = serial.Serial(path, baud, bytesize=bytesize, parity=parity, stopbits=stopbits,
                        timeout=timeout, write_timeout=write_timeout, xonxoff=False,
                        rtscts=False, dsrdtr=False, exclusive=exclusive)
    with contextlib.suppress(Exception):
        ser.reset_input_buffer()
    cap = _capture
    return ser if cap is None else cap.wrap(ser, device or path, path, baud)
