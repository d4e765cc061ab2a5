"""New Era NE-1000 syringe pump (also WPI Aladdin, Landgraf LA) over RS-232.

Two layers:

* a pure codec (no I/O): request encoding, reply decoding, safe-mode packets
  (CRC-16/XMODEM), the pump's 4-digit number format, rate units, status and
  alarm characters, error replies mapped to typed exceptions, and streaming
  decoders that resynchronise on garbage;
* :class:`NE1000Pump`, an asyncio :class:`claddaemon.devices.Pump` whose serial I/O
  runs in one dedicated worker thread.

Implemented from the protocol facts in shared/docs/PROTOCOLS.md only; our own
choices where those facts are silent are documented in
docs/protocols_ne1000.md and marked "(our choice)" below.

Units: pump rates in mL/min unless a name says otherwise (``*_mg_min``), the
controller's rates in mg/min, volumes in mL, diameters in mm, times in s
(wall) or min (session clock) as named.
"""

from __future__ import annotations

import asyncio
import binascii
import contextlib
import dataclasses
import logging
import math
import queue
import re
import select
import threading
import time
from decimal import ROUND_HALF_EVEN, Decimal
from fractions import Fraction
from typing import Callable, Iterable, Union

from claddaemon.devices import (
    DeviceDisconnected,
    DeviceError,
    DeviceTimeout,
    Pump,
    PumpAlarm,
    PumpStatus,
)

log = logging.getLogger("claddaemon.adapters.ne1000")

# ---------------------------------------------------------------------------
# Constants
# ---------------------------------------------------------------------------

STX = 0x02
ETX = 0x03
CR = 0x0D

#: Status characters of a reply (the pump's state after the command).
STATUS_CHARS = {
    "I": "infusing",
    "W": "withdrawing",
    "X": "purging",
    "S": "stopped",
    "P": "paused",
    "T": "sleeping (pause phase)",
    "U": "waiting for trigger",
    "A": "alarm",
}
#: Status characters for which the plunger is moving.
MOVING = frozenset("IWX")

#: Alarm codes (reply status ``A``, data ``?<code>``).
ALARM_CODES = {
    "R": "pump reset (power was interrupted)",
    "S": "motor stalled (occlusion or end of syringe)",
    "T": "safe-mode communications time-out",
    "E": "processor error",
    "O": "pumping out of range",
}

#: Rate units: value sent = rate in mL/min * factor.
RATE_UNITS = {"MM": 1, "MH": 60, "UM": 1000, "UH": 60000}
RATE_UNIT_NAMES = {"MM": "mL/min", "MH": "mL/h", "UM": "uL/min", "UH": "uL/h"}
#: Tie-break order when two units give the same resolution (our choice):
#: mL/h first, the unit clinicians read.
_UNIT_PREFERENCE = ("MH", "MM", "UH", "UM")
#: Volume units: value = volume in mL * factor.
VOLUME_UNITS = {"ML": 1, "UL": 1000}

MAX_NUMBER = 9999  # largest representable value (4 digits)
DIAMETER_RANGE_MM = (0.1, 80.0)
SAFE_RANGE_S = (1, 255)

#: Safe-mode length byte = len(data) + 4 (length byte, 2 CRC bytes, ETX).
SAFE_OVERHEAD = 4
#: Minimum data bytes in a reply: 2 address digits + status char.
MIN_REPLY_DATA = 3
#: Minimum data bytes in a request: 1 address digit (status poll).
MIN_REQUEST_DATA = 1
#: Longest basic-mode reply body we accept before declaring the frame bad (our choice).
MAX_BASIC_BODY = 64
#: Longest basic-mode request line the emulator accepts (our choice).
MAX_REQUEST_LINE = 64


# ---------------------------------------------------------------------------
# Exceptions
# ---------------------------------------------------------------------------


class PumpCommandError(DeviceError):
    """The pump answered a command with an error reply; ``code`` is e.g. ``"?OOR"``."""

    code = "?"
    meaning = "unrecognised command"

    def __init__(self, message: str = "", code: str | None = None):
        if code is not None:
            self.code = code
        super().__init__(message or f"pump error {self.code} ({self.meaning})")


class PumpUnknownCommand(PumpCommandError):
    """``?``: the pump did not recognise the command."""

    code, meaning = "?", "unrecognised command"


class PumpNotApplicable(PumpCommandError):
    """``?NA``: the command is not applicable now (e.g. DIA while running)."""

    code, meaning = "?NA", "not applicable now"


class PumpOutOfRange(PumpCommandError):
    """``?OOR``: a value is out of range (rate too high for the syringe, ...)."""

    code, meaning = "?OOR", "out of range"


class PumpCommError(PumpCommandError):
    """``?COM``: the pump received an invalid packet (bad checksum / framing)."""

    code, meaning = "?COM", "invalid packet"


class PumpIgnored(PumpCommandError):
    """``?IGN``: the pump ignored the command (e.g. a phase is running)."""

    code, meaning = "?IGN", "command ignored"


ERROR_REPLIES: dict[str, type[PumpCommandError]] = {
    cls.code: cls
    for cls in (PumpUnknownCommand, PumpNotApplicable, PumpOutOfRange, PumpCommError, PumpIgnored)
}


class RateMismatch(DeviceError):
    """The rate read back differs from the rate sent by more than the number format allows.

    ``requested`` and ``readback`` are :class:`RateSetting`; the pump is left
    running at ``readback`` (the caller's fall-back policy decides what next).
    """

    def __init__(self, requested: "RateSetting", readback: "RateSetting"):
        super().__init__(
            f"pump applied {readback.text} ({readback.ml_per_min:.6g} mL/min) "
            f"but {requested.text} ({requested.ml_per_min:.6g} mL/min) was sent"
        )
        self.requested = requested
        self.readback = readback


class NE1000ProtocolError(DeviceError):
    """Bytes on the line that are not a valid frame; ``data`` holds the offending bytes."""

    def __init__(self, message: str, data: bytes = b""):
        super().__init__(f"{message} ({len(data)} bytes: {bytes(data[:24])!r}{'...' if len(data) > 24 else ''})")
        self.data = bytes(data)


class GarbageBytes(NE1000ProtocolError):
    """Bytes outside any frame (no STX / no CR where one was expected)."""


class BadCRC(NE1000ProtocolError):
    """A safe-mode packet whose CRC-16 does not match its data."""


class TruncatedFrame(NE1000ProtocolError):
    """A frame that was cut off (a new frame started, or the stream ended)."""


class MalformedFrame(NE1000ProtocolError):
    """A frame whose structure is wrong (length byte, ETX position, over-long)."""


class MalformedReply(NE1000ProtocolError):
    """A well-framed reply whose content is not valid reply syntax."""


class MalformedRequest(NE1000ProtocolError):
    """A well-framed request whose content is not valid request syntax."""


# ---------------------------------------------------------------------------
# Numbers
# ---------------------------------------------------------------------------

_NUM_RE = re.compile(r"(\d+)(?:\.(\d*))?\Z")


def _decimals_for(value: Decimal) -> int:
    """Decimals used for a value of this magnitude (4 significant-ish digits, <= 3 decimals)."""
    int_digits = max(1, len(str(int(value))))
    return max(0, min(3, 4 - int_digits))


def format_number(value: float) -> str:
    """Format a non-negative value as the nearest number the pump can represent.

    At most 4 digits plus a decimal point and at most 3 decimals, e.g.
    ``0.123``, ``9.999``, ``12.35``, ``780.0``, ``1234``.  Rounds to nearest
    (half-even on exact binary ties).  Zero is ``0.000``.  Raises ValueError
    for negative, non-finite or too-large (> 9999.5) values.
    """
    if not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"not a representable pump number: {value!r}")
    if value >= MAX_NUMBER + 1:  # also keeps Decimal.quantize within its precision
        raise ValueError(f"{value!r} exceeds the pump's 4-digit number format (max {MAX_NUMBER})")
    d = Decimal(value)
    for places in (3, 2, 1, 0):
        q = d.quantize(Decimal(1).scaleb(-places), rounding=ROUND_HALF_EVEN)
        s = f"{q:f}"
        if sum(c.isdigit() for c in s) <= 4:
            return s
    raise ValueError(f"{value!r} exceeds the pump's 4-digit number format (max {MAX_NUMBER})")


def is_representable(text: str) -> bool:
    """True if ``text`` is a number in the pump's format (<= 4 digits, <= 3 decimals)."""
    m = _NUM_RE.match(text)
    if not m:
        return False
    dec = m.group(2) or ""
    return len(m.group(1)) + len(dec) <= 4 and len(dec) <= 3


def parse_number(text: str, strict: bool = False) -> float:
    """Parse a pump number (``12.34``); ``strict`` also enforces the 4-digit format.

    Replies are parsed leniently (up to 8 digits) so that a firmware that
    prints one digit more is not rejected; what we send is always strict.
    """
    m = _NUM_RE.match(text)
    if not m or (strict and not is_representable(text)) or len(text.replace(".", "")) > 8:
        raise ValueError(f"not a pump number: {text!r}")
    return float(text)


def number_quantum(value: float) -> Fraction:
    """Step size of the pump's number format at this magnitude (0.001, 0.01, 0.1 or 1)."""
    return Fraction(1, 10 ** _decimals_for(Decimal(value)))


# ---------------------------------------------------------------------------
# Rates
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True)
class RateSetting:
    """A rate as the pump sees it: ``value`` (number text) in ``units`` (MM/MH/UM/UH)."""

    value: str
    units: str

    @property
    def text(self) -> str:
        """The RAT argument, e.g. ``"47.70MH"``."""
        return f"{self.value}{self.units}"

    @property
    def ml_per_min(self) -> float:
        """The rate in mL/min."""
        return float(Fraction(self.value) / RATE_UNITS[self.units])

    @property
    def quantum_ml_per_min(self) -> float:
        """Resolution of this setting (one step of the number format) in mL/min."""
        return float(number_quantum(float(self.value)) / RATE_UNITS[self.units])


def quantise_rate(ml_per_min: float, units: str | None = None) -> RateSetting:
    """The representable rate nearest to ``ml_per_min`` in the units with the finest resolution.

    For each unit that can hold the value (<= 9999 after rounding) the step
    size of the 4-digit format is converted back to mL/min; the smallest step
    wins, ties go to mL/h, mL/min, uL/h, uL/min in that order (our choice).
    ``units`` ("MM", "MH", "UM", "UH") pins the unit instead.  Raises
    ValueError for negative/non-finite rates or rates no unit can hold.
    """
    if not math.isfinite(ml_per_min) or ml_per_min < 0:
        raise ValueError(f"invalid rate {ml_per_min!r} mL/min")
    if units is not None and units not in RATE_UNITS:
        raise ValueError(f"unknown rate units {units!r}")
    best: tuple[Fraction, int, RateSetting] | None = None
    for rank, units in enumerate(_UNIT_PREFERENCE if units is None else (units,)):
        factor = RATE_UNITS[units]
        try:
            text = format_number(ml_per_min * factor)
        except ValueError:
            continue
        step = number_quantum(float(text)) / factor
        cand = (step, rank, RateSetting(text, units))
        if best is None or cand[:2] < best[:2]:
            best = cand
    if best is None:
        raise ValueError(f"rate {ml_per_min!r} mL/min exceeds every unit's range")
    return best[2]


_RATE_RE = re.compile(r"([\d.]+)(MM|MH|UM|UH)\Z")


def parse_rate(text: str) -> RateSetting:
    """Parse ``<number><MM|MH|UM|UH>`` (the RAT argument and the RAT query reply)."""
    m = _RATE_RE.match(text)
    if not m:
        raise ValueError(f"not a rate: {text!r}")
    parse_number(m.group(1))
    return RateSetting(m.group(1), m.group(2))


def rates_match(sent: RateSetting, readback: RateSetting) -> bool:
    """True if ``readback`` equals ``sent`` within the rounding of both number formats."""
    tol = (sent.quantum_ml_per_min + readback.quantum_ml_per_min) / 2
    return abs(sent.ml_per_min - readback.ml_per_min) <= tol * (1 + 1e-9) + 1e-15


def mg_min_to_ml_min(rate_mg_min: float, concentration_mg_ml: float) -> float:
    """Drug rate (mg/min) -> volume rate (mL/min) at a concentration (mg/mL)."""
    if not concentration_mg_ml > 0:
        raise ValueError(f"concentration must be > 0 mg/mL, got {concentration_mg_ml!r}")
    return rate_mg_min / concentration_mg_ml


def ml_min_to_mg_min(rate_ml_min: float, concentration_mg_ml: float) -> float:
    """Volume rate (mL/min) -> drug rate (mg/min)."""
    return rate_ml_min * concentration_mg_ml


def rate_setting_for_mg_min(rate_mg_min: float, concentration_mg_ml: float = 10.0,
                            units: str | None = None) -> RateSetting:
    """The RAT setting for a drug rate (mg/min) at a concentration (mg/mL); see quantise_rate."""
    return quantise_rate(mg_min_to_ml_min(rate_mg_min, concentration_mg_ml), units)


def format_diameter(mm: float) -> str:
    """DIA argument for a syringe inner diameter (0.1-80 mm)."""
    if not (DIAMETER_RANGE_MM[0] <= mm <= DIAMETER_RANGE_MM[1]):
        raise ValueError(f"syringe diameter {mm!r} mm outside {DIAMETER_RANGE_MM} mm")
    return format_number(mm)


# ---------------------------------------------------------------------------
# Reply payloads
# ---------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True)
class Dispensed:
    """DIS reply: infused and withdrawn volume in ``units`` (ML or UL)."""

    infused: float
    withdrawn: float
    units: str

    @property
    def infused_ml(self) -> float:
        return self.infused / VOLUME_UNITS[self.units]

    @property
    def withdrawn_ml(self) -> float:
        return self.withdrawn / VOLUME_UNITS[self.units]


_DIS_RE = re.compile(r"I([\d.]+)W([\d.]+)(UL|ML)\Z")


def parse_dis(data: str) -> Dispensed:
    """Parse ``I<inf>W<wdr><UL|ML>``."""
    m = _DIS_RE.match(data)
    if not m:
        raise ValueError(f"not a DIS reply: {data!r}")
    return Dispensed(parse_number(m.group(1)), parse_number(m.group(2)), m.group(3))


def format_dis(infused: float, withdrawn: float, units: str) -> str:
    """Inverse of :func:`parse_dis` (volumes already in ``units``)."""
    return f"I{format_number(infused)}W{format_number(withdrawn)}{units}"


@dataclasses.dataclass(frozen=True, slots=True)
class Version:
    """VER reply ``NE<model>V<firmware>``."""

    model: str
    firmware: str

    @property
    def text(self) -> str:
        return f"NE{self.model}V{self.firmware}"


_VER_RE = re.compile(r"NE([0-9A-Z]{1,8})V(\d{1,3}(?:\.\d{1,4}){0,2})\Z")


def parse_ver(data: str) -> Version:
    """Parse ``NE<model>V<maj>.<min>``, e.g. ``NE1000V3.93``."""
    m = _VER_RE.match(data)
    if not m:
        raise ValueError(f"not a VER reply: {data!r}")
    return Version(m.group(1), m.group(2))


# ---------------------------------------------------------------------------
# Requests
# ---------------------------------------------------------------------------

_CMD_RE = re.compile(r"[A-Z]{3}\Z")
_ARG_RE = re.compile(r"[ -~]*\Z")  # printable ASCII


@dataclasses.dataclass(frozen=True, slots=True)
class Request:
    """A host -> pump command: ``address`` 0-99, ``command`` 3 letters or "" (status poll)."""

    address: int
    command: str = ""
    args: str = ""

    def __post_init__(self):
        if not (isinstance(self.address, int) and 0 <= self.address <= 99):
            raise ValueError(f"pump address must be 0-99, got {self.address!r}")
        if self.command and not _CMD_RE.match(self.command):
            raise ValueError(f"command must be 3 upper-case letters, got {self.command!r}")
        if not self.command and self.args:
            raise ValueError("arguments without a command")
        if not _ARG_RE.match(self.args) or len(self.args) > 40:
            raise ValueError(f"arguments must be printable ASCII (<= 40), got {self.args!r}")

    @property
    def payload(self) -> bytes:
        """``<addr><CMD><args>`` without terminator (the safe-mode data)."""
        return f"{self.address}{self.command}{self.args}".encode("ascii")

    def encode(self, safe: bool = False) -> bytes:
        """Basic mode ``<addr><CMD><args>\\r``, or a safe-mode packet around the payload."""
        return encode_safe_packet(self.payload) if safe else self.payload + b"\r"


def encode_request(address: int, command: str = "", args: str = "", safe: bool = False) -> bytes:
    """Encode one command (see :class:`Request`)."""
    return Request(address, command, args).encode(safe)


_REQ_RE = re.compile(r"(\d{0,2})([A-Za-z]{3})?(.*)\Z", re.S)


def parse_request(payload: bytes) -> Request:
    """Parse a request payload (without CR / safe framing); the emulator's side.

    A missing address means address 0 (our choice); the command is
    case-insensitive; spaces between command and arguments are dropped.
    """
    try:
        text = payload.decode("ascii")
    except UnicodeDecodeError:
        raise MalformedRequest("request is not ASCII", payload) from None
    m = _REQ_RE.match(text)
    if not m or not _ARG_RE.match(text) or len(text) > MAX_REQUEST_LINE:
        raise MalformedRequest("not a request", payload)
    addr = int(m.group(1)) if m.group(1) else 0
    cmd = (m.group(2) or "").upper()
    args = m.group(3).replace(" ", "").upper()
    if not cmd and args:
        raise MalformedRequest("not a command", payload)
    try:
        return Request(addr, cmd, args)
    except ValueError as e:  # e.g. over-long arguments
        raise MalformedRequest(str(e), payload) from None


# ---------------------------------------------------------------------------
# Replies
# ---------------------------------------------------------------------------

_NUM = r"\d{1,8}(?:\.\d{1,4})?"
_REPLY_DATA_RE = re.compile(
    "|".join(
        [
            r"",  # acknowledgement / status only
            r"\?(?:NA|OOR|COM|IGN)?",  # error
            _NUM,  # numeric query (DIA, SAF, ...)
            _NUM + r"(?:MM|MH|UM|UH)",  # RAT query
            _NUM + r"(?:UL|ML)",  # VOL query
            r"UL|ML",  # VOL units query
            r"INF|WDR",  # DIR query
            r"I" + _NUM + r"W" + _NUM + r"(?:UL|ML)",  # DIS
            r"NE[0-9A-Z]{1,8}V\d{1,3}(?:\.\d{1,4}){0,2}",  # VER
        ]
    ).join(("(?:", r")\Z"))
)
_ALARM_DATA_RE = re.compile(r"\?[RSTEO]\Z")


@dataclasses.dataclass(frozen=True, slots=True)
class Reply:
    """A pump -> host reply: ``address`` 0-99, ``status`` char, ``data`` text, ``safe`` framing."""

    address: int
    status: str
    data: str = ""
    safe: bool = False

    @property
    def alarm(self) -> str | None:
        """Alarm code (R/S/T/E/O) if this is an alarm reply."""
        return self.data[1] if self.status == "A" else None

    @property
    def error(self) -> str | None:
        """Error code (``?``, ``?NA``, ...) if this is an error reply."""
        return self.data if self.status != "A" and self.data.startswith("?") else None

    @property
    def moving(self) -> bool:
        """True if the plunger moves (infusing, withdrawing, purging)."""
        return self.status in MOVING

    @property
    def body(self) -> bytes:
        return f"{self.address:02d}{self.status}{self.data}".encode("ascii")

    def encode(self) -> bytes:
        """The frame as the pump sends it (basic ``STX body ETX`` or a safe packet)."""
        return encode_safe_packet(self.body) if self.safe else bytes([STX]) + self.body + bytes([ETX])


def validate_reply(address: int, status: str, data: str) -> None:
    """Raise ValueError unless (address, status, data) is valid reply syntax."""
    if not (0 <= address <= 99):
        raise ValueError(f"reply address {address!r} not 0-99")
    if status not in STATUS_CHARS:
        raise ValueError(f"unknown status char {status!r}")
    if status == "A":
        if not _ALARM_DATA_RE.match(data):
            raise ValueError(f"alarm reply with data {data!r}")
    elif not _REPLY_DATA_RE.match(data):
        raise ValueError(f"unknown reply data {data!r}")


def encode_reply(address: int, status: str, data: str = "", safe: bool = False) -> bytes:
    """Encode a reply (the emulator's side)."""
    validate_reply(address, status, data)
    return Reply(address, status, data, safe).encode()


def parse_reply_body(body: bytes, safe: bool = False) -> Reply:
    """Parse ``<2-digit addr><status><data>``; raise MalformedReply if not valid reply syntax.

    The data must match the reply grammar (acknowledgement, error, alarm,
    number, rate, volume, DIS, VER, DIR): a command such as ``12STP`` is
    therefore never mistaken for a reply.
    """
    if len(body) < MIN_REPLY_DATA:
        raise MalformedReply("reply too short", body)
    try:
        text = body.decode("ascii")
    except UnicodeDecodeError:
        raise MalformedReply("reply is not ASCII", body) from None
    if not (text[0].isdigit() and text[1].isdigit()) or not text[:2].isascii():
        raise MalformedReply("reply address is not 2 digits", body)
    address, status, data = int(text[:2]), text[2], text[3:]
    try:
        validate_reply(address, status, data)
    except ValueError as e:
        raise MalformedReply(str(e), body) from None
    return Reply(address, status, data, safe)


def decode_reply(frame: bytes, safe: bool = False) -> Reply:
    """Decode exactly one complete reply frame; raise an NE1000ProtocolError subclass."""
    frame = bytes(frame)
    if safe:
        return parse_reply_body(decode_safe_packet(frame, MIN_REPLY_DATA), safe=True)
    if len(frame) < 2 or frame[0] != STX or frame[-1] != ETX:
        raise MalformedFrame("basic reply must be STX ... ETX", frame)
    body = frame[1:-1]
    if STX in body or ETX in body:
        raise MalformedFrame("STX/ETX inside a basic reply", frame)
    return parse_reply_body(body)


def raise_for_reply(reply: Reply, what: str = "command") -> Reply:
    """Raise PumpAlarm for an alarm reply, a PumpCommandError subclass for an error reply."""
    if reply.alarm is not None:
        raise PumpAlarm(reply.alarm, f"pump alarm {reply.alarm}: {ALARM_CODES.get(reply.alarm, '?')} (reply to {what})")
    if reply.error is not None:
        cls = ERROR_REPLIES.get(reply.error, PumpCommandError)
        raise cls(f"pump rejected {what}: {reply.error} ({cls.meaning})", code=reply.error)
    return reply


# ---------------------------------------------------------------------------
# Safe-mode packets
# ---------------------------------------------------------------------------


def crc16_xmodem(data: bytes) -> int:
    """CRC-16/XMODEM (poly 0x1021, init 0): ``binascii.crc_hqx(data, 0)``."""
    return binascii.crc_hqx(bytes(data), 0)


def encode_safe_packet(data: bytes) -> bytes:
    """``STX, len(data)+4, data, CRC-16 big-endian, ETX``; data 1..251 bytes."""
    data = bytes(data)
    if not 0 < len(data) <= 255 - SAFE_OVERHEAD:
        raise ValueError(f"safe-mode data must be 1..{255 - SAFE_OVERHEAD} bytes, got {len(data)}")
    return bytes([STX, len(data) + SAFE_OVERHEAD]) + data + crc16_xmodem(data).to_bytes(2, "big") + bytes([ETX])


def _check_safe(buf: bytes | bytearray, i: int, min_data: int) -> tuple[str, int]:
    """Classify a safe packet candidate at buf[i] (== STX).

    Returns (kind, end): kind "ok", "incomplete", "length", "etx", "crc"; end
    is the index after the candidate packet (for "ok"/"crc"/"etx").
    """
    if len(buf) < i + 2:
        return "incomplete", 0
    length = buf[i + 1]
    if length < SAFE_OVERHEAD + min_data:
        return "length", i + 2
    end = i + 1 + length
    if len(buf) < end:
        return "incomplete", 0
    if buf[end - 1] != ETX:
        return "etx", end
    data = bytes(buf[i + 2 : end - 3])
    if crc16_xmodem(data) != int.from_bytes(buf[end - 3 : end - 1], "big"):
        return "crc", end
    return "ok", end


def decode_safe_packet(packet: bytes, min_data: int = 1) -> bytes:
    """Return the data of exactly one complete safe packet; raise NE1000ProtocolError."""
    packet = bytes(packet)
    if not packet or packet[0] != STX:
        raise MalformedFrame("safe packet must start with STX", packet)
    kind, end = _check_safe(packet, 0, min_data)
    if kind == "incomplete":
        raise TruncatedFrame("safe packet shorter than its length byte", packet)
    if kind == "crc":
        raise BadCRC("safe packet CRC mismatch", packet)
    if kind != "ok" or end != len(packet):
        raise MalformedFrame(f"bad safe packet ({kind})", packet)
    return packet[2:-3]


def _scan_safe(buf: bytearray, min_data: int, final: bool) -> tuple[list, int]:
    """Scan ``buf`` for safe packets.

    Returns ([("frame", data) | error, ...], consumed).  A rejected candidate
    (bad length byte, no ETX where the length says, bad CRC) costs only its
    STX byte: scanning resumes at the next STX, and the rejected bytes are
    reported as one error.  An incomplete candidate is kept (waiting for more
    bytes) unless a complete valid packet starts after it - packets never
    overlap, so the earlier one was cut off - or ``final`` is set.
    """
    out: list = []
    pos = 0  # bytes before pos are consumed
    junk_from: int | None = None  # start of a run of rejected bytes
    junk_kind = ""

    def close_junk(upto: int) -> None:
        nonlocal junk_from
        if junk_from is not None and upto > junk_from:
            cls, msg = _SAFE_JUNK[junk_kind]
            out.append(cls(msg, bytes(buf[junk_from:upto])))
        junk_from = None

    while True:
        i = buf.find(STX, pos)
        if i < 0:
            if len(buf) > pos and junk_from is None:
                out.append(GarbageBytes("bytes outside a safe packet", bytes(buf[pos:])))
            close_junk(len(buf))
            return out, len(buf)
        if i > pos and junk_from is None:
            out.append(GarbageBytes("bytes outside a safe packet", bytes(buf[pos:i])))
        kind, end = _check_safe(buf, i, min_data)
        if kind == "ok":
            close_junk(i)
            out.append(("frame", bytes(buf[i + 2 : end - 3])))
            pos = end
            continue
        if kind == "incomplete":
            k = buf.find(STX, i + 1)
            while k >= 0 and _check_safe(buf, k, min_data)[0] != "ok":
                k = buf.find(STX, k + 1)
            if k < 0 and not final:
                close_junk(i)
                return out, i  # wait for the rest of this packet
            if junk_from is None:
                junk_from, junk_kind = i, "incomplete"
            if k < 0:
                close_junk(len(buf))
                return out, len(buf)
            pos = k
            continue
        if junk_from is None:
            junk_from, junk_kind = i, kind
        pos = i + 1


_SAFE_JUNK = {
    "crc": (BadCRC, "safe packet with bad CRC"),
    "length": (MalformedFrame, "safe packet with impossible length byte"),
    "etx": (MalformedFrame, "safe packet without ETX where its length says"),
    "incomplete": (TruncatedFrame, "safe packet cut off"),
}


def _scan_basic_replies(buf: bytearray, final: bool) -> tuple[list, int]:
    """Scan for ``STX body ETX`` frames; returns ([("frame", body) | error], consumed)."""
    out: list = []
    pos = 0
    while True:
        i = buf.find(STX, pos)
        if i < 0:
            if len(buf) > pos:
                out.append(GarbageBytes("bytes outside a reply frame", bytes(buf[pos:])))
            return out, len(buf)
        if i > pos:
            out.append(GarbageBytes("bytes outside a reply frame", bytes(buf[pos:i])))
        e = buf.find(ETX, i + 1)
        s = buf.find(STX, i + 1)
        if s >= 0 and (e < 0 or s < e):
            out.append(TruncatedFrame("reply frame cut off by a new STX", bytes(buf[i:s])))
            pos = s
            continue
        if e < 0:
            if len(buf) - i > MAX_BASIC_BODY + 1:
                out.append(MalformedFrame("over-long reply frame", bytes(buf[i:])))
                return out, len(buf)
            if final:
                out.append(TruncatedFrame("reply frame cut off", bytes(buf[i:])))
                return out, len(buf)
            return out, i
        if e - i - 1 > MAX_BASIC_BODY:
            out.append(MalformedFrame("over-long reply frame", bytes(buf[i : e + 1])))
        else:
            out.append(("frame", bytes(buf[i + 1 : e])))
        pos = e + 1


Decoded = Union[Reply, NE1000ProtocolError]


class ReplyDecoder:
    """Streaming reply decoder: feed arbitrary byte chunks, get replies or typed errors.

    ``safe`` selects the framing (basic ``STX body ETX`` or safe packets) and
    may be switched between transactions (the buffer is cleared).  Never
    raises on input: every byte ends up in a :class:`Reply` or an
    :class:`NE1000ProtocolError` instance (returned, not raised), and the
    decoder resynchronises at the next STX.  Call :meth:`flush` when the line
    has been quiet (time-out) to report a pending partial frame.
    """

    def __init__(self, safe: bool = False):
        self._buf = bytearray()
        self._safe = bool(safe)

    @property
    def safe(self) -> bool:
        return self._safe

    @safe.setter
    def safe(self, value: bool) -> None:
        self._safe = bool(value)
        self._buf.clear()

    def reset(self) -> None:
        """Drop buffered bytes."""
        self._buf.clear()

    @property
    def pending(self) -> int:
        """Bytes buffered in an incomplete frame."""
        return len(self._buf)

    def feed(self, chunk: bytes) -> list[Decoded]:
        """Add bytes; return the replies and errors they complete, in order."""
        self._buf += chunk
        return self._decode(final=False)

    def flush(self) -> list[Decoded]:
        """Report whatever is buffered as a truncated frame / garbage and clear."""
        return self._decode(final=True)

    def _decode(self, final: bool) -> list[Decoded]:
        if self._safe:
            items, used = _scan_safe(self._buf, MIN_REPLY_DATA, final)
        else:
            items, used = _scan_basic_replies(self._buf, final)
        del self._buf[:used]
        if final:
            self._buf.clear()
        if len(self._buf) > 1024:  # cannot happen with the scanners above; belt and braces
            items.append(MalformedFrame("decoder buffer overflow", bytes(self._buf)))
            self._buf.clear()
        out: list[Decoded] = []
        for item in items:
            if isinstance(item, tuple):
                try:
                    out.append(parse_reply_body(item[1], self._safe))
                except NE1000ProtocolError as e:
                    out.append(e)
            else:
                out.append(item)
        return out


class RequestDecoder:
    """Streaming request decoder (the pump's side): basic ``...\\r`` lines or safe packets.

    In safe mode only safe packets count and stray bytes are reported as
    garbage; in basic mode a control byte (STX/ETX/...) discards the partial
    line (our choice: a basic-mode pump ignores stray safe packets).  Returns
    :class:`Request` or :class:`NE1000ProtocolError` instances, never raises.
    """

    def __init__(self, safe: bool = False):
        self._buf = bytearray()
        self._safe = bool(safe)

    @property
    def safe(self) -> bool:
        return self._safe

    @safe.setter
    def safe(self, value: bool) -> None:
        self._safe = bool(value)
        self._buf.clear()

    def feed(self, chunk: bytes) -> list[Union[Request, NE1000ProtocolError]]:
        self._buf += chunk
        out: list = []
        if self._safe:
            items, used = _scan_safe(self._buf, MIN_REQUEST_DATA, final=False)
            del self._buf[:used]
            for item in items:
                if isinstance(item, tuple):
                    try:
                        out.append(parse_request(item[1]))
                    except NE1000ProtocolError as e:
                        out.append(e)
                else:
                    out.append(item)
            return out
        while True:
            j = self._buf.find(CR)
            if j < 0:
                break
            line = bytes(self._buf[:j])
            del self._buf[: j + 1]
            # a control byte discards everything before it
            cut = max((k for k, b in enumerate(line) if b < 0x20 or b > 0x7E), default=-1)
            if cut >= 0:
                out.append(GarbageBytes("control bytes in a request line", line[: cut + 1]))
                line = line[cut + 1 :]
            if not line:
                continue
            try:
                out.append(parse_request(line))
            except NE1000ProtocolError as e:
                out.append(e)
        if len(self._buf) > MAX_REQUEST_LINE:
            out.append(GarbageBytes("over-long request line", bytes(self._buf)))
            self._buf.clear()
        return out


# ---------------------------------------------------------------------------
# Async driver
# ---------------------------------------------------------------------------

# reply kinds a command expects (used to discard stale replies after a time-out)
EXPECT_ACK = "ack"
EXPECT_RATE = "rate"
EXPECT_DIS = "dis"
EXPECT_VER = "ver"
EXPECT_NUMBER = "number"
EXPECT_DIR = "dir"
EXPECT_VOLUME = "volume"
_EXPECT_RE = {
    EXPECT_DIR: re.compile(r"(?:INF|WDR)\Z"),
    EXPECT_VOLUME: re.compile(_NUM + r"(?:UL|ML)\Z|(?:UL|ML)\Z"),
    EXPECT_ACK: re.compile(r"\Z"),
    EXPECT_RATE: _RATE_RE,
    EXPECT_DIS: _DIS_RE,
    EXPECT_VER: _VER_RE,
    EXPECT_NUMBER: re.compile(_NUM + r"\Z"),
}


def _reply_fits(reply: Reply, expect: str) -> bool:
    if reply.alarm is not None or reply.error is not None:
        return True
    return bool(_EXPECT_RE[expect].match(reply.data))


class _Req:
    """One queued request for the I/O thread."""

    __slots__ = ("request", "expect", "future", "loop", "abandoned", "attempts")

    def __init__(self, request: Request, expect: str, future, loop, attempts: int):
        self.request, self.expect, self.future, self.loop = request, expect, future, loop
        self.abandoned = False
        self.attempts = attempts

    def _settle(self, result=None, exc: BaseException | None = None) -> None:
        def done(fut=self.future):
            if not fut.done():
                fut.set_exception(exc) if exc is not None else fut.set_result(result)

        with contextlib.suppress(RuntimeError):  # loop closed
            self.loop.call_soon_threadsafe(done)


_CLOSED, _CONNECTING, _CONNECTED, _DISCONNECTED = "closed", "connecting", "connected", "disconnected"


class NE1000Pump(Pump):
    """NE-1000 syringe pump commanded in mg/min.

    Args:
        port: serial device path (a stable path: /dev/serial/by-id/..., or the
            emulator's symlink); reopened by the same path after it vanishes.
        baud: 19200 (factory default); 8N1.
        address: pump address 0-99.
        concentration_mg_ml: drug concentration (mg/mL); 10 = propofol 1 %.
        syringe_diameter_mm: syringe inner diameter (mm, 0.1-80), sent with
            DIA and read back at every (re)connect.  Default 26.59 mm is a
            common 60 mL syringe: set it from the configuration.
        safe_mode_s: safe-mode time-out n (1-255 s); the driver polls every
            n/2 s.  0 = basic mode (no framing checks, no keep-alive).
        timeout_s: wall time to wait for one reply (s).
        retries: extra attempts after a time-out, a corrupt reply or ``?COM``.
        reconnect_backoff_s: waits between reopen attempts (last one repeats).
        clear_volume_on_open: clear the dispensed counters (CLD) at the first
            open(), so volume_ml counts from the session start; not on reconnects.
        clock: session time (min) for PumpStatus.t; default min since open().
        rate_units: pin the RAT units ("MH", "MM", "UM", "UH"); default None
            picks the finest-resolution unit per rate (see quantise_rate).

    Threading (our choice): one dedicated I/O thread owns the pyserial port and
    runs every request/reply exchange, retries and the reconnect back-off;
    coroutines queue requests and await futures that the thread resolves via
    ``loop.call_soon_threadsafe``.  Unlike per-call ``asyncio.to_thread`` this
    serialises port access without a lock, never occupies the loop's shared
    executor with a blocking read or a back-off sleep, and notices a vanished
    port while idle.  The safe-mode keep-alive, however, is an asyncio task on
    the caller's loop: if the control loop hangs, the keep-alives stop and the
    pump raises its time-out alarm T and stops - the point of safe mode.
    """

    def __init__(
        self,
        port: str,
        baud: int = 19200,
        address: int = 0,
        *,
        concentration_mg_ml: float = 10.0,
        syringe_diameter_mm: float = 26.59,
        safe_mode_s: int = 10,
        timeout_s: float = 0.5,
        retries: int = 2,
        reconnect_backoff_s: Iterable[float] = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0),
        clear_volume_on_open: bool = True,
        clock: Callable[[], float] | None = None,
        rate_units: str | None = None,
    ):
        if rate_units is not None and rate_units not in RATE_UNITS:
            raise ValueError(f"rate_units must be one of {sorted(RATE_UNITS)}, got {rate_units!r}")
        self.rate_units = rate_units
        if not 0 <= address <= 99:
            raise ValueError(f"address must be 0-99, got {address!r}")
        if not concentration_mg_ml > 0:
            raise ValueError(f"concentration must be > 0 mg/mL, got {concentration_mg_ml!r}")
        if safe_mode_s != 0 and not (SAFE_RANGE_S[0] <= safe_mode_s <= SAFE_RANGE_S[1]):
            raise ValueError(f"safe_mode_s must be 0 or 1-255, got {safe_mode_s!r}")
        if int(safe_mode_s) != safe_mode_s:
            raise ValueError("safe_mode_s must be a whole number of seconds")
        self.port = port
        self.baud = int(baud)
        self.address = int(address)
        self.concentration_mg_ml = float(concentration_mg_ml)
        self.syringe_diameter_mm = float(syringe_diameter_mm)
        self._dia_text = format_diameter(self.syringe_diameter_mm)
        self.safe_mode_s = int(safe_mode_s)
        self.timeout_s = float(timeout_s)
        self.retries = max(0, int(retries))
        self.reconnect_backoff_s = tuple(float(x) for x in reconnect_backoff_s) or (1.0,)
        self.clear_volume_on_open = clear_volume_on_open
        self._clock = clock
        self._t_open = 0.0

        self.version: Version | None = None  #: VER reply of the connected pump
        self.last_setting: RateSetting | None = None  #: last rate read back

        self._state = _CLOSED
        self._state_lock = threading.Lock()
        self._alarm_lock = threading.Lock()
        self._pending_alarm: str | None = None
        self._queue: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._stop_evt = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._op_lock: asyncio.Lock | None = None
        self._keepalive_task: asyncio.Task | None = None
        self._connected_evt = threading.Event()

        # owned by the I/O thread
        self._ser = None
        self._safe_active = False
        self._decoder = ReplyDecoder()
        self._dirty = False
        self._needs_config = False
        self._first_config_done = False
        self._last_ok_mono = 0.0
        self._last_status = "S"
        self.keepalives_sent = 0  #: keep-alive polls sent (diagnostics)
        self.link_losses = 0  #: times the port was lost (diagnostics, link monitoring)
        self.reconnects = 0  #: successful reconnections after a loss

    # -- public state -----------------------------------------------------

    @property
    def connected(self) -> bool:
        """True while the port is open and the pump answered."""
        return self._state == _CONNECTED

    @property
    def safe_mode_active(self) -> bool:
        return self._safe_active

    def _now(self) -> float:
        return self._clock() if self._clock else (time.monotonic() - self._t_open) / 60.0

    def _tag(self) -> str:
        return f"NE-1000 {self.port} addr {self.address}"

    # -- Pump interface ----------------------------------------------------

    async def open(self) -> None:
        """Open the port, find the pump (basic or safe framing), send VER, DIR INF, DIA, SAF.

        Raises DeviceDisconnected if the port cannot be opened, DeviceTimeout
        if nothing answers (wrong address, baud rate or cable).
        """
        if self._state != _CLOSED:
            return
        self._loop = asyncio.get_running_loop()
        self._op_lock = asyncio.Lock()
        self._stop_evt.clear()
        self._t_open = time.monotonic()
        self._state = _CONNECTING
        ready = self._loop.create_future()
        self._thread = threading.Thread(target=self._run, args=(ready,), name=f"ne1000-{self.port}", daemon=True)
        self._thread.start()
        try:
            await ready
        except BaseException:
            self._state = _CLOSED
            await asyncio.to_thread(self._thread.join, 5.0)
            self._thread = None
            raise
        if self.safe_mode_s:
            self._keepalive_task = asyncio.ensure_future(self._keepalive())

    async def close(self) -> None:
        """Stop the keep-alive and the I/O thread, close the port; safe to call twice.

        Does not stop the pump.  A stopped pump in safe mode is taken out of
        safe mode (SAF 0) so that it does not alarm; a running one is left in
        safe mode and raises alarm T (and stops) n s later: a pump is never
        left infusing without a host.
        """
        if self._state == _CLOSED and self._thread is None:
            return
        if self._keepalive_task is not None:
            self._keepalive_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._keepalive_task
            self._keepalive_task = None
        if self._state == _CONNECTED and self._safe_active and self._last_status not in MOVING:
            # leaving safe mode is best effort: if it fails, the pump's own safe-mode
            # time-out still stops it once the keep-alive has ended
            with contextlib.suppress(DeviceError):
                r = await self._call("", expect=EXPECT_ACK)
                if not r.moving and r.alarm is None:
                    await self._call("SAF", "0", expect=EXPECT_ACK)
        self._state = _CLOSED
        self._stop_evt.set()
        self._queue.put(None)
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 5.0)
            self._thread = None

    async def set_rate(self, rate: float) -> PumpStatus:
        """Command ``rate`` (mg/min); RUN if not infusing; read RAT back and confirm.

        The rate is rounded to the pump's number format (see quantise_rate);
        0 (or a rate that rounds to 0) stops the pump, as stop().  Raises
        PumpAlarm if an alarm is pending or the pump answers with one (the
        command was not executed; the pump has stopped), a PumpCommandError
        subclass for an error reply, RateMismatch if the read-back differs
        beyond rounding after one re-send (the pump keeps the read-back
        rate), DeviceTimeout, DeviceDisconnected.
        """
        rate = float(rate)
        if not math.isfinite(rate) or rate < 0:
            raise ValueError(f"rate must be finite and >= 0 mg/min, got {rate!r}")
        try:
            setting = rate_setting_for_mg_min(rate, self.concentration_mg_ml, self.rate_units)
        except ValueError as e:
            raise PumpOutOfRange(f"{self._tag()}: {rate} mg/min cannot be sent: {e}") from None
        async with self._lock():
            self._deliver_pending_alarm()
            if setting.ml_per_min == 0:
                return await self._stop_locked()
            r = self._check(await self._call("RAT", setting.text), f"RAT {setting.text}")
            if r.status != "I":
                r = await self._call("RUN")
                if not (r.error == "?IGN" and r.status == "I"):
                    self._check(r, "RUN")
                if r.status == "W":
                    await self._call("STP")
                    raise DeviceError(f"{self._tag()}: pump started withdrawing instead of infusing; stopped it")
                if r.status != "I":
                    raise DeviceError(f"{self._tag()}: pump did not start infusing after RUN (status {r.status!r})")
            readback = await self._read_rate()
            if not rates_match(setting, readback):
                log.warning("%s: read back %s after RAT %s; re-sending", self._tag(), readback.text, setting.text)
                self._check(await self._call("RAT", setting.text), f"RAT {setting.text}")
                readback = await self._read_rate()
                if not rates_match(setting, readback):
                    raise RateMismatch(setting, readback)
            dis = await self._read_dis()
            return PumpStatus(
                rate=ml_min_to_mg_min(readback.ml_per_min, self.concentration_mg_ml),
                volume_ml=dis.infused_ml,
                running=True,
                alarm=self._take_pending_alarm(),  # one a concurrent keep-alive saw, if any
                t=self._now(),
            )

    async def stop(self) -> PumpStatus:
        """STP and confirm the pump is not moving.

        The fall-back command: an alarm is reported in the returned status's
        ``alarm`` (the pump has stopped anyway), not raised.
        """
        async with self._lock():
            return await self._stop_locked()

    async def status(self) -> PumpStatus:
        """Status poll + RAT + DIS.  ``rate`` is 0 unless the plunger moves.

        An alarm the pump reported since the last call (also to a keep-alive
        poll) is returned once in ``alarm`` (not raised).
        """
        async with self._lock():
            r = await self._call("", expect=EXPECT_ACK)
            if r.alarm is not None:  # reported once by the pump, which has stopped: poll again
                r = await self._call("", expect=EXPECT_ACK)
            self._check(r, "status poll")
            setting = await self._read_rate()
            dis = await self._read_dis()
            return PumpStatus(
                rate=ml_min_to_mg_min(setting.ml_per_min, self.concentration_mg_ml) if r.moving else 0.0,
                volume_ml=dis.infused_ml,
                running=r.moving,
                alarm=self._take_pending_alarm(),
                t=self._now(),
            )

    async def command(self, command: str, args: str = "", expect: str = "ack") -> Reply:
        """Send one raw command (diagnostics); returns the Reply, raises for error/alarm replies.

        ``expect`` is the reply kind: "ack", "rate", "dis", "ver", "number", "dir", "volume".
        """
        async with self._lock():
            return self._check(await self._call(command, args, expect), f"{command} {args}".strip())

    # -- helpers (event loop side) ------------------------------------------

    def _lock(self) -> asyncio.Lock:
        if self._op_lock is None:
            raise DeviceDisconnected(f"{self._tag()}: not open")
        return self._op_lock

    def _check(self, reply: Reply, what: str) -> Reply:
        """raise_for_reply; an alarm raised here counts as delivered to the caller."""
        if reply.alarm is not None:
            self._take_pending_alarm()
        return raise_for_reply(reply, what)

    async def _stop_locked(self) -> PumpStatus:
        r = None
        for _ in range(3):
            r = await self._call("STP")
            if r.alarm is not None:  # reported once, the pump stopped: STP again to confirm
                continue
            if r.error == "?IGN" and not r.moving:
                break
            self._check(r, "STP")
            if not r.moving:
                break
        if r is None or r.moving or r.alarm is not None:
            raise DeviceError(f"{self._tag()}: pump did not stop (status {r.status if r else '?'!r})")
        dis = await self._read_dis()
        return PumpStatus(rate=0.0, volume_ml=dis.infused_ml, running=False,
                          alarm=self._take_pending_alarm(), t=self._now())

    async def _read_rate(self) -> RateSetting:
        r = self._check(await self._call("RAT", expect=EXPECT_RATE), "RAT query")
        setting = parse_rate(r.data)
        self.last_setting = setting
        return setting

    async def _read_dis(self) -> Dispensed:
        r = self._check(await self._call("DIS", expect=EXPECT_DIS), "DIS")
        return parse_dis(r.data)

    def _take_pending_alarm(self) -> str | None:
        with self._alarm_lock:
            code, self._pending_alarm = self._pending_alarm, None
        return code

    def _deliver_pending_alarm(self) -> None:
        code = self._take_pending_alarm()
        if code is not None:
            raise PumpAlarm(code, f"pump alarm {code}: {ALARM_CODES.get(code, '?')} (reported to an earlier poll)")

    async def _call(self, command: str = "", args: str = "", expect: str = EXPECT_ACK) -> Reply:
        """Queue one exchange for the I/O thread and await its Reply."""
        if self._state != _CONNECTED:
            why = "not open" if self._state == _CLOSED else "link down, reconnecting"
            raise DeviceDisconnected(f"{self._tag()}: {why}")
        fut = self._loop.create_future()
        req = _Req(Request(self.address, command, args), expect, fut, self._loop, self.retries + 1)
        self._queue.put(req)
        try:
            return await asyncio.wait_for(fut, self._backstop_s)
        except asyncio.TimeoutError:
            raise DeviceTimeout(
                f"{self._tag()}: I/O thread did not finish {command or 'status poll'} in {self._backstop_s:.1f} s"
            ) from None
        finally:
            req.abandoned = True

    @property
    def _backstop_s(self) -> float:
        """Upper bound for one queued exchange incl. a re-probe and re-configuration (s)."""
        return (self.retries + 1) * 2 * self.timeout_s * 10 + 2.0

    async def _keepalive(self) -> None:
        """Poll the status every safe_mode_s/2 s unless other traffic kept the link alive."""
        period = self.safe_mode_s / 2.0
        while True:
            wait = self._last_ok_mono + period - time.monotonic()
            if wait > 0:
                await asyncio.sleep(wait)
                continue
            if self._state == _CONNECTED and self._op_lock is not None and not self._op_lock.locked():
                try:
                    self.keepalives_sent += 1
                    await self._call("", expect=EXPECT_ACK)
                except DeviceError:
                    pass  # the I/O thread logged it
            await asyncio.sleep(min(period, max(0.05, period / 4)))

    # -- I/O thread ---------------------------------------------------------

    def _set_state(self, state: str) -> None:
        with self._state_lock:
            if self._state != _CLOSED:
                self._state = state

    def _run(self, ready) -> None:
        loop = self._loop

        def settle(exc=None):
            def done():
                if not ready.done():
                    ready.set_exception(exc) if exc else ready.set_result(None)

            loop.call_soon_threadsafe(done)

        try:
            self._connect()
        except BaseException as e:  # noqa: BLE001 - reported to open()
            err = e if isinstance(e, DeviceError) else DeviceDisconnected(f"{self._tag()}: cannot open: {e}")
            log.error("%s: open failed: %s", self._tag(), err)
            settle(err)
            return
        self._set_state(_CONNECTED)
        log.info("%s: connected (%s, %s)", self._tag(), self.version.text if self.version else "?",
                 f"safe mode {self.safe_mode_s} s" if self._safe_active else "basic mode")
        settle()
        try:
            while not self._stop_evt.is_set():
                if self._ser is None:
                    self._reconnect_loop()
                    continue
                try:
                    req = self._queue.get(timeout=0.05)
                except queue.Empty:
                    try:
                        self._idle_check()
                    except Exception as e:  # noqa: BLE001
                        self._lost(e)
                    continue
                if req is None or req.abandoned:
                    continue
                try:
                    if self._needs_config:
                        self._reconfigure()
                    reply = self._exchange(req.request, req.expect, req.attempts)
                    req._settle(reply)
                except DeviceTimeout as e:
                    self._needs_config = True  # silent pump: it may come back in another framing
                    req._settle(exc=e)
                except DeviceError as e:
                    req._settle(exc=e)
                except Exception as e:  # noqa: BLE001 - SerialException, OSError: the port is gone
                    self._lost(e)
                    req._settle(exc=DeviceDisconnected(f"{self._tag()}: link lost ({type(e).__name__}: {e})"))
        finally:
            self._close_port()
            self._fail_queued("closed")

    def _fail_queued(self, why: str) -> None:
        while True:
            try:
                req = self._queue.get_nowait()
            except queue.Empty:
                return
            if req is not None:
                req._settle(exc=DeviceDisconnected(f"{self._tag()}: {why}"))

    def _close_port(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()

    def _lost(self, exc: BaseException) -> None:
        self._close_port()
        self._set_state(_DISCONNECTED)
        self.link_losses += 1
        log.error("%s: link lost (%s: %s); reconnecting", self._tag(), type(exc).__name__, exc)
        self._fail_queued("link lost, reconnecting")

    def _reconnect_loop(self) -> None:
        attempt = 0
        while not self._stop_evt.is_set():
            delay = self.reconnect_backoff_s[min(attempt, len(self.reconnect_backoff_s) - 1)]
            deadline = time.monotonic() + delay
            while time.monotonic() < deadline and not self._stop_evt.is_set():
                with contextlib.suppress(queue.Empty):  # fail requests queued while down, promptly
                    req = self._queue.get(timeout=min(0.05, max(0.0, deadline - time.monotonic())))
                    if req is not None:
                        req._settle(exc=DeviceDisconnected(f"{self._tag()}: link down, reconnecting"))
            if self._stop_evt.is_set():
                return
            attempt += 1
            try:
                self._connect()
            except Exception as e:  # noqa: BLE001
                nxt = self.reconnect_backoff_s[min(attempt, len(self.reconnect_backoff_s) - 1)]
                why = str(e).removeprefix(self._tag() + ": ")
                log.warning("%s: reconnect attempt %d failed: %s; next try in %.1f s", self._tag(), attempt, why, nxt)
                continue
            self.reconnects += 1
            self._set_state(_CONNECTED)
            log.info("%s: reconnected after %d attempt(s) (%s)", self._tag(), attempt,
                     f"safe mode {self.safe_mode_s} s" if self._safe_active else "basic mode")
            return

    def _connect(self) -> None:
        """Open the port, detect the framing the pump is in, configure it (thread side)."""
        import serial  # pyserial

        self._close_port()
        try:
            ser = serial.Serial(self.port, self.baud, bytesize=8, parity="N", stopbits=1,
                                timeout=0.02, write_timeout=max(1.0, self.timeout_s))
        except (serial.SerialException, OSError, ValueError) as e:
            raise DeviceDisconnected(f"{self._tag()}: cannot open port: {e}") from None
        self._ser = ser
        try:
            ser.reset_input_buffer()
            self._probe()
            self._configure()
        except BaseException:
            self._close_port()
            raise

    def _probe(self) -> None:
        """Find out whether the pump expects basic or safe framing (status poll in each).

        The framing last used is tried first: a pump that was in safe mode before a
        reconnect almost always still is, so this saves one reply time-out per reconnect.
        """
        poll = Request(self.address)
        for safe in (self._safe_active, not self._safe_active):
            self._safe_active = safe
            self._decoder.safe = safe
            try:
                self._exchange(poll, EXPECT_ACK, attempts=1, log_failures=False)
                return
            except (DeviceTimeout, NE1000ProtocolError, PumpCommError):
                self._dirty = True
        raise DeviceTimeout(
            f"{self._tag()}: no reply to a status poll in basic or safe framing within "
            f"{self.timeout_s} s (check address, baud rate {self.baud}, cable)"
        )

    def _config_cmd(self, command: str, args: str = "", expect: str = EXPECT_ACK, allow: tuple = ()) -> Reply:
        """One configuration exchange; an alarm reply means "not executed": send once more."""
        what = f"{command} {args}".strip()
        for _ in range(2):
            r = self._exchange(Request(self.address, command, args), expect, self.retries + 1)
            if r.alarm is None:
                break
        if r.error in allow:
            return r
        return raise_for_reply(r, what)

    def _configure(self) -> None:
        """VER, DIR INF, DIA (+ read-backs), CLD on the first open, SAF n / SAF 0 (thread side).

        While the pump is infusing DIR and DIA answer ?NA; then the read-backs
        decide (a running pump with the wrong diameter or direction is an error).
        """
        self._needs_config = True
        self.version = parse_ver(self._config_cmd("VER", expect=EXPECT_VER).data)
        self._config_cmd("DIR", "INF", allow=("?NA",))
        direction = self._config_cmd("DIR", expect=EXPECT_DIR).data
        if direction != "INF":
            raise DeviceError(f"{self._tag()}: pump direction is {direction}, not INF")
        self._config_cmd("DIA", self._dia_text, allow=("?NA",))
        dia = parse_number(self._config_cmd("DIA", expect=EXPECT_NUMBER).data)
        if abs(dia - float(self._dia_text)) > 1e-9:
            raise DeviceError(f"{self._tag()}: syringe diameter reads back {dia} mm, configured {self._dia_text} mm")
        if self.clear_volume_on_open and not self._first_config_done:
            self._config_cmd("CLD", "INF")
            self._config_cmd("CLD", "WDR")
        want = self.safe_mode_s
        if want or self._safe_active:
            self._config_cmd("SAF", str(want))  # the reply is framed like the request (our choice)
            self._safe_active = bool(want)
            self._decoder.safe = self._safe_active
        self._first_config_done = True
        self._needs_config = False

    def _reconfigure(self) -> None:
        """Probe the framing again and re-send the configuration (after time-outs or alarm R)."""
        self._probe()
        self._configure()

    def _idle_check(self) -> None:
        """Notice a vanished port while idle (EIO on the fd); discard unsolicited bytes."""
        ser = self._ser
        if ser is None:
            return
        r, _, _ = select.select([ser.fileno()], [], [], 0)
        if r:
            ser.read(ser.in_waiting or 1)  # raises SerialException on a dead port

    def _drain(self) -> None:
        """After a failed exchange, wait until the line is quiet so a late reply is not mistaken."""
        ser = self._ser
        quiet_until = time.monotonic() + min(0.1, self.timeout_s / 2)
        hard = time.monotonic() + self.timeout_s
        while time.monotonic() < hard:
            data = ser.read(ser.in_waiting or 1)
            if data:
                quiet_until = time.monotonic() + min(0.1, self.timeout_s / 2)
            elif time.monotonic() >= quiet_until:
                break
        ser.reset_input_buffer()
        self._decoder.reset()
        self._dirty = False

    def _note_reply(self, reply: Reply) -> None:
        self._last_ok_mono = time.monotonic()
        if reply.alarm is not None:
            log.warning("%s: pump alarm %s: %s", self._tag(), reply.alarm, ALARM_CODES.get(reply.alarm, "?"))
            with self._alarm_lock:
                self._pending_alarm = reply.alarm
            self._last_status = "S"
            if reply.alarm == "R":
                self._needs_config = True  # the pump restarted: re-send DIA / SAF
        else:
            self._last_status = reply.status

    def _exchange(self, request: Request, expect: str, attempts: int, log_failures: bool = True) -> Reply:
        """Send ``request``, return the first fitting Reply; retry on time-out/corruption/?COM."""
        ser = self._ser
        if ser is None:
            raise DeviceDisconnected(f"{self._tag()}: link down")
        frame = request.encode(self._safe_active)
        what = request.command or "status poll"
        last: DeviceError | None = None
        for attempt in range(1, attempts + 1):
            if self._dirty:
                self._drain()
            ser.reset_input_buffer()
            self._decoder.reset()
            ser.write(frame)
            ser.flush()
            try:
                reply = self._read_reply(expect)
            except (DeviceTimeout, NE1000ProtocolError) as e:
                last = e
                self._dirty = True
            else:
                self._note_reply(reply)
                if reply.error != "?COM":
                    return reply
                last = PumpCommError(f"pump reported an invalid packet (?COM) for {what}")
            if log_failures:
                log.warning("%s: %s attempt %d/%d failed: %s", self._tag(), what, attempt, attempts, last)
        assert last is not None
        if isinstance(last, NE1000ProtocolError):
            raise type(last)(f"{self._tag()}: {what}: corrupt reply after {attempts} attempt(s)", last.data)
        raise last

    def _read_reply(self, expect: str) -> Reply:
        ser = self._ser
        deadline = time.monotonic() + self.timeout_s
        error: NE1000ProtocolError | None = None
        while True:
            data = ser.read(ser.in_waiting or 1)
            items = self._decoder.feed(data) if data else []
            if not data and time.monotonic() >= deadline:
                items = self._decoder.flush()
            for item in items:
                if isinstance(item, Reply):
                    if item.address == self.address and _reply_fits(item, expect):
                        return item
                elif not isinstance(item, GarbageBytes):
                    error = item
            if error is not None and self._decoder.pending == 0:
                raise error  # a corrupt reply: retry at once rather than wait
            if time.monotonic() >= deadline:
                if error is not None:
                    raise error
                raise DeviceTimeout(f"{self._tag()}: no reply within {self.timeout_s} s")
