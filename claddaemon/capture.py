"""Byte capture of serial links (`--capture FILE`): every byte in both directions, timed.

The capture hooks the shared port layer (claddaemon/serial_port.py): while installed, every
port a driver opens is wrapped so that each read and write is recorded; the protocol code is
untouched.  File format, JSON Lines (one object per line, flushed at once so a crash loses
nothing already on the line)::

    {"capture": 1, "started_utc": "2026-12-15T19:00:00.000000Z", "unix": 1797..., "note": "..."}
    {"t": 0.0123, "dev": "monitor", "event": "open", "port": "/dev/ttyUSB1", "baud": 57600}
    {"t": 0.0125, "dev": "monitor", "dir": "tx", "hex": "baab0000..."}
    {"t": 0.0410, "dev": "monitor", "dir": "rx", "hex": "baab0100..."}
    {"t": 9.8000, "dev": "monitor", "event": "close"}

t: seconds since the capture started (monotonic clock); dev: "pump" | "monitor" (or the
port path); dir: "tx" host -> device, "rx" device -> host; hex: the bytes of one read or
write call.  ``read_capture`` parses it back; ``claddaemon devices replay`` decodes it.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from . import serial_port

FORMAT_VERSION = 1


class CaptureError(Exception):
    """The capture file cannot be written, or a file is not a capture."""


class Capture:
    """A capture file being written (thread-safe: each link's reader thread records)."""

    def __init__(self, path: str | Path, note: str = ""):
        self.path = Path(path)
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        except OSError as e:
            raise CaptureError(f"cannot write the capture file {str(self.path)!r}: {e.strerror}") from None
        self._f = os.fdopen(fd, "w", encoding="ascii", buffering=1)
        self._lock = threading.Lock()
        self._t0 = time.monotonic()
        self.records = 0
        self.bytes = {"tx": 0, "rx": 0}
        now = _dt.datetime.now(_dt.timezone.utc)
        self._line({"capture": FORMAT_VERSION, "started_utc": now.strftime("%Y-%m-%dT%H:%M:%S.%fZ"),
                    "unix": now.timestamp(), "note": note})

    def _line(self, obj: dict) -> None:
        with self._lock:
            if self._f is None:
                return
            self._f.write(json.dumps(obj, separators=(",", ":")) + "\n")
            self.records += 1

    def _t(self) -> float:
        return round(time.monotonic() - self._t0, 6)

    def record(self, dev: str, direction: str, data: bytes) -> None:
        """Bytes of one read ("rx") or write ("tx") on `dev`."""
        if data:
            self.bytes[direction] += len(data)
            self._line({"t": self._t(), "dev": dev, "dir": direction, "hex": bytes(data).hex()})

    def event(self, dev: str, event: str, **fields) -> None:
        """A link event ("open", "close", "error") on `dev`."""
        self._line({"t": self._t(), "dev": dev, "event": event, **fields})

    def wrap(self, ser, dev: str, port: str, baud: int) -> "CapturedPort":
        """The port as the driver sees it, recording through this capture."""
        self.event(dev, "open", port=port, baud=baud)
        return CapturedPort(ser, self, dev)

    def close(self) -> None:
        with self._lock:
            f, self._f = self._f, None
        if f is not None:
            f.close()

    def __enter__(self) -> "Capture":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class CapturedPort:
    """A pyserial port whose read() and write() are recorded; everything else passes through."""

    def __init__(self, ser, capture: Capture, dev: str):
        self._ser = ser
        self._cap = capture
        self._dev = dev

    def read(self, size: int = 1) -> bytes:
        try:
            data = self._ser.read(size)
        except Exception as e:
            self._cap.event(self._dev, "error", error=f"{type(e).__name__}: {e}")
            raise
        self._cap.record(self._dev, "rx", data)
        return data

    def write(self, data) -> int | None:
        try:
            n = self._ser.write(data)
        except Exception as e:
            self._cap.event(self._dev, "error", error=f"{type(e).__name__}: {e}")
            raise
        self._cap.record(self._dev, "tx", bytes(data))
        return n

    def close(self) -> None:
        self._cap.event(self._dev, "close")
        self._ser.close()

    def __getattr__(self, name):
        return getattr(self._ser, name)


@contextlib.contextmanager
def capturing(path: str | Path | None, note: str = "") -> Iterator[Capture | None]:
    """Install a capture to `path` for the ports opened inside the block (None: no capture)."""
    if not path:
        yield None
        return
    cap = Capture(path, note)
    previous = serial_port.active_capture()
    serial_port.install_capture(cap)
    try:
        yield cap
    finally:
        serial_port.install_capture(previous)
        cap.close()


def read_capture(path: str | Path) -> tuple[dict, list[dict]]:
    """(header, records) of a capture file; CaptureError naming the line if it is not one."""
    try:
        lines = Path(path).read_text(encoding="ascii").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise CaptureError(f"cannot read the capture {str(path)!r}: {e}") from None
    if not lines:
        raise CaptureError(f"{path}: empty file, not a capture")
    recs = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
            if not isinstance(obj, dict):
                raise ValueError("not an object")
            if "hex" in obj:
                obj["data"] = bytes.fromhex(obj["hex"])
                if obj.get("dir") not in ("tx", "rx"):
                    raise ValueError(f"dir {obj.get('dir')!r} not tx or rx")
        except ValueError as e:
            if n == len(lines) and n > 1:  # a line cut by a crash: keep what came before
                break
            raise CaptureError(f"{path}:{n}: not a capture line ({e})") from None
        recs.append(obj)
    header = recs[0] if recs else {}
    if header.get("capture") != FORMAT_VERSION:
        raise CaptureError(f"{path}: no capture header (format {FORMAT_VERSION}) on line 1")
    return header, recs[1:]
