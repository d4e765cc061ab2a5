"""BIS Vista "Vista Binary" serial protocol: pure codec and an async MarkerSource driver.

Implemented from the public facts in shared/docs/PROTOCOLS.md only (no reader's code was
used).  Framing, checksum, message ids, units and the invalid sentinel follow those facts;
the byte layout of the processed-variables body, the period field of the 0x73 request and
the ACK/NAK payload are the project's own definitions, documented in
docs/protocols_bisvista.md.

Packet (all integers little-endian)::

    BA AB | u16 seq | u16 payload length N | u16 type (1 data, 2 ACK, 3 NAK)
          | payload (N bytes) | u16 checksum = sum(payload) & 0xFFFF

Data payload: u32 routing id, u32 message id, u16 message seq, u16 body length, body.

The codec (everything above ``BISVistaMonitor``) is pure: no I/O, no clocks, no logging.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import struct
import threading
import time
from collections.abc import Callable, Iterable

from claddaemon.devices import DeviceDisconnected, DeviceError, DeviceTimeout, MarkerSample, MarkerSource

log = logging.getLogger("claddaemon.adapters.bisvista")

# --------------------------------------------------------------------------- constants

SYNC = b"\xba\xab"
L1_HEADER = struct.Struct("<2sHHH")  # sync, seq, payload length, type
L1_HEADER_SIZE = L1_HEADER.size  # 8
CHECKSUM_SIZE = 2
FRAME_OVERHEAD = L1_HEADER_SIZE + CHECKSUM_SIZE  # 10

TYPE_DATA = 1
TYPE_ACK = 2
TYPE_NAK = 3
PACKET_TYPES = (TYPE_DATA, TYPE_ACK, TYPE_NAK)

DATA_HEADER = struct.Struct("<IIHH")  # routing id, message id, message seq, body length
DATA_HEADER_SIZE = DATA_HEADER.size  # 12

ROUTING_ID = 4  # requests use routing id 4 (public fact); we also use it for replies

MSG_RAW_EEG = 0x32
MSG_PROCESSED = 0x34
MSG_PROCESSED_SPECTRA = 0x35
MSG_REQUEST_PROCESSED = 0x73
MSG_STOP_PROCESSED = 0x74
MSG_REQUEST_RAW_EEG = 0x6F
MSG_STOP_RAW_EEG = 0x70
KNOWN_MESSAGES = (
    MSG_RAW_EEG, MSG_PROCESSED, MSG_PROCESSED_SPECTRA, MSG_REQUEST_PROCESSED,
    MSG_STOP_PROCESSED, MSG_REQUEST_RAW_EEG, MSG_STOP_RAW_EEG,
)

PERIOD_ONCE = 0
PERIODS_S = (PERIOD_ONCE, 1, 5, 60, 300)  # 0 = send once

INVALID_MAX = -3277  # any raw field value <= this means "invalid / not available"
INVALID_RAW = -32768  # the sentinel our encoder writes

MAX_PAYLOAD = 4096  # longest payload the stream decoder waits for (bytes)
MAX_ACK_PAYLOAD = 16  # ACK/NAK payload we tolerate (we send none)

# Our processed-variables body (message 0x34): an 8-byte extension header, then one or more
# 20-byte trend blocks (one per channel set; readers use the first).
PV_EXT = struct.Struct("<Ii")  # ext flags (bit 0: t_ms valid), t_ms (session time, ms)
PV_BLOCK = struct.Struct("<hhhhhHii")  # bsr, sef95, bis, total power, emg, reserved, sqi, artifacts
PV_EXT_SIZE = PV_EXT.size  # 8
PV_BLOCK_SIZE = PV_BLOCK.size  # 20
PV_BODY_SIZE = PV_EXT_SIZE + PV_BLOCK_SIZE  # 28
EXT_HAS_TIME = 0x1

REQUEST_BODY = struct.Struct("<BH")  # arg (0 variables, 1 with spectra), period (s, 0 = once)

MARKERS = ("bsr", "bis")

_I16 = (-32768, 32767)
_I32 = (-(2**31), 2**31 - 1)


# --------------------------------------------------------------------------- errors


class CodecError(ValueError):
    """A packet or message that cannot be decoded (raised by the whole-buffer decoders)."""


class ChecksumError(CodecError):
    """The checksum of a complete packet does not match its payload."""


class MessageError(CodecError):
    """A packet with a good checksum whose data payload or message body is malformed."""


# --------------------------------------------------------------------------- L1 packets


@dataclasses.dataclass(frozen=True, slots=True)
class Packet:
    """One L1 packet.  seq: link sequence (u16); ptype: 1 data, 2 ACK, 3 NAK.

    offset: stream position of its first byte (set by StreamDecoder; not compared).
    """

    seq: int
    ptype: int
    payload: bytes = b""
    offset: int = dataclasses.field(default=-1, compare=False)

    @property
    def size(self) -> int:
        return FRAME_OVERHEAD + len(self.payload)


def checksum(payload: bytes) -> int:
    """Sum of the payload bytes & 0xFFFF."""
    return sum(payload) & 0xFFFF


def encode_packet(seq: int, ptype: int, payload: bytes = b"") -> bytes:
    """Frame a payload: sync, L1 header, payload, checksum."""
    if not 0 <= seq <= 0xFFFF:
        raise ValueError(f"seq {seq} not a u16")
    if ptype not in PACKET_TYPES:
        raise ValueError(f"packet type {ptype} not 1, 2 or 3")
    if len(payload) > 0xFFFF:
        raise ValueError("payload longer than 65535 bytes")
    return (L1_HEADER.pack(SYNC, seq, len(payload), ptype) + bytes(payload)
            + struct.pack("<H", checksum(payload)))


def decode_packet(frame: bytes) -> Packet:
    """Decode exactly one complete packet; raise CodecError/ChecksumError otherwise."""
    if len(frame) < FRAME_OVERHEAD:
        raise CodecError(f"packet too short ({len(frame)} bytes)")
    sync, seq, length, ptype = L1_HEADER.unpack_from(frame)
    if sync != SYNC:
        raise CodecError("no BA AB sync")
    if ptype not in PACKET_TYPES:
        raise CodecError(f"packet type {ptype} not 1, 2 or 3")
    if len(frame) != FRAME_OVERHEAD + length:
        raise CodecError(f"length field says {length} payload bytes, frame has {len(frame) - FRAME_OVERHEAD}")
    payload = bytes(frame[L1_HEADER_SIZE:L1_HEADER_SIZE + length])
    (received,) = struct.unpack_from("<H", frame, L1_HEADER_SIZE + length)
    if received != checksum(payload):
        raise ChecksumError(f"checksum {received:#06x} != {checksum(payload):#06x}")
    return Packet(seq, ptype, payload)


def encode_ack(seq: int) -> bytes:
    """ACK for the packet with link sequence `seq` (our choice: empty payload)."""
    return encode_packet(seq, TYPE_ACK)


def encode_nak(seq: int) -> bytes:
    """NAK for the packet with link sequence `seq` (our choice: empty payload)."""
    return encode_packet(seq, TYPE_NAK)


# --------------------------------------------------------------------------- data payload


@dataclasses.dataclass(frozen=True, slots=True)
class DataMessage:
    """The payload of a data packet: routing id, message id, message seq (u16), body."""

    routing_id: int
    message_id: int
    seq: int
    body: bytes = b""


def encode_data(msg: DataMessage) -> bytes:
    """Data payload bytes for `msg`."""
    if len(msg.body) > 0xFFFF - DATA_HEADER_SIZE:
        raise ValueError("body too long")
    try:
        head = DATA_HEADER.pack(msg.routing_id, msg.message_id, msg.seq, len(msg.body))
    except struct.error as e:
        raise ValueError(f"data header field out of range: {e}") from None
    return head + bytes(msg.body)


def decode_data(payload: bytes) -> DataMessage:
    """Split a data payload; raise MessageError when its length field disagrees."""
    if len(payload) < DATA_HEADER_SIZE:
        raise MessageError(f"data payload too short ({len(payload)} bytes)")
    routing_id, message_id, seq, length = DATA_HEADER.unpack_from(payload)
    if length != len(payload) - DATA_HEADER_SIZE:
        raise MessageError(f"body length field {length} != {len(payload) - DATA_HEADER_SIZE}")
    return DataMessage(routing_id, message_id, seq, bytes(payload[DATA_HEADER_SIZE:]))


# --------------------------------------------------------------------------- messages


def is_invalid_raw(raw: int) -> bool:
    """True for the 'invalid / not available' sentinel (raw value <= -3277)."""
    return raw <= INVALID_MAX


def _scaled(raw: int, scale: float) -> float:
    return math.nan if is_invalid_raw(raw) else raw * scale


@dataclasses.dataclass(frozen=True, slots=True)
class ProcessedVariables:
    """Message 0x34 (our layout), raw integers as on the wire.

    bsr: 0.1 %; sef95: 0.01 Hz; bis: 0.1; total_power, emg: 0.01 dB (all int16);
    sqi: 0-1000 (0.1 %, int32); artifacts: int32 flags; any value <= -3277 is invalid
    (not applied to artifacts).  t_ms: session time of the sample in ms (our extension,
    None when absent).
    """

    bsr: int = INVALID_RAW
    sef95: int = INVALID_RAW
    bis: int = INVALID_RAW
    total_power: int = INVALID_RAW
    emg: int = INVALID_RAW
    sqi: int = INVALID_RAW
    artifacts: int = 0
    t_ms: int | None = None

    @property
    def bsr_pct(self) -> float:
        """Burst suppression ratio (%), NaN when invalid."""
        return _scaled(self.bsr, 0.1)

    @property
    def bis_index(self) -> float:
        """BIS (0-100), NaN when invalid."""
        return _scaled(self.bis, 0.1)

    @property
    def sef95_hz(self) -> float:
        return _scaled(self.sef95, 0.01)

    @property
    def total_power_db(self) -> float:
        return _scaled(self.total_power, 0.01)

    @property
    def emg_db(self) -> float:
        return _scaled(self.emg, 0.01)

    @property
    def sqi_pct(self) -> float:
        """Signal quality (%), NaN when invalid."""
        return _scaled(self.sqi, 0.1)

    @property
    def t_min(self) -> float | None:
        """Session time carried by our extension (min), or None."""
        return None if self.t_ms is None else self.t_ms / 60000.0


def encode_processed_vars(pv: ProcessedVariables) -> bytes:
    """Body of message 0x34 in our layout (28 bytes, one trend block)."""
    if pv.t_ms is None:
        ext = PV_EXT.pack(0, 0)
    else:
        if not _I32[0] <= pv.t_ms <= _I32[1]:
            raise ValueError(f"t_ms {pv.t_ms} not an int32")
        ext = PV_EXT.pack(EXT_HAS_TIME, pv.t_ms)
    try:
        block = PV_BLOCK.pack(pv.bsr, pv.sef95, pv.bis, pv.total_power, pv.emg, 0, pv.sqi, pv.artifacts)
    except struct.error as e:
        raise ValueError(f"processed-variable field out of range: {e}") from None
    return ext + block


def decode_processed_vars(body: bytes) -> ProcessedVariables:
    """Decode a 0x34 body: 8-byte extension + k >= 1 trend blocks; the first block is used.

    Reserved bits and bytes are ignored (forward compatible).
    """
    n = len(body) - PV_EXT_SIZE
    if n < PV_BLOCK_SIZE or n % PV_BLOCK_SIZE:
        raise MessageError(f"processed-variables body of {len(body)} bytes is not 8 + k*20, k >= 1")
    flags, t_ms = PV_EXT.unpack_from(body)
    bsr, sef95, bis, tp, emg, _reserved, sqi, art = PV_BLOCK.unpack_from(body, PV_EXT_SIZE)
    return ProcessedVariables(bsr, sef95, bis, tp, emg, sqi, art, t_ms if flags & EXT_HAS_TIME else None)


@dataclasses.dataclass(frozen=True, slots=True)
class RequestProcessed:
    """Message 0x73.  arg: 0 variables only, 1 with spectra; period_s: 1, 5, 60, 300, 0 = once,
    None = the short 1-byte form (no period field; our emulator then sends every 1 s)."""

    arg: int = 0
    period_s: int | None = 1


@dataclasses.dataclass(frozen=True, slots=True)
class StopProcessed:
    """Message 0x74 (empty body)."""


@dataclasses.dataclass(frozen=True, slots=True)
class UnknownMessage:
    """Any other message id: kept as the raw body."""

    message_id: int
    body: bytes


def encode_request(req: RequestProcessed) -> bytes:
    """Body of 0x73: u8 arg, then (our definition) u16 period in s (0 = once)."""
    if req.arg not in (0, 1):
        raise ValueError(f"request arg {req.arg} not 0 or 1")
    if req.period_s is None:
        return bytes([req.arg])
    if req.period_s not in PERIODS_S:
        raise ValueError(f"period {req.period_s} s not one of {PERIODS_S}")
    return REQUEST_BODY.pack(req.arg, req.period_s)


def decode_request(body: bytes) -> RequestProcessed:
    if len(body) == 1:
        arg, period = body[0], None
    elif len(body) == REQUEST_BODY.size:
        arg, period = REQUEST_BODY.unpack(body)
        if period not in PERIODS_S:
            raise MessageError(f"request period {period} s not one of {PERIODS_S}")
    else:
        raise MessageError(f"request body of {len(body)} bytes (want 1 or 3)")
    if arg not in (0, 1):
        raise MessageError(f"request arg {arg} not 0 or 1")
    return RequestProcessed(arg, period)


Message = ProcessedVariables | RequestProcessed | StopProcessed | UnknownMessage


def encode_message(msg: Message) -> tuple[int, bytes]:
    """(message id, body) for a typed message."""
    if isinstance(msg, ProcessedVariables):
        return MSG_PROCESSED, encode_processed_vars(msg)
    if isinstance(msg, RequestProcessed):
        return MSG_REQUEST_PROCESSED, encode_request(msg)
    if isinstance(msg, StopProcessed):
        return MSG_STOP_PROCESSED, b""
    if isinstance(msg, UnknownMessage):
        return msg.message_id, msg.body
    raise TypeError(f"not a message: {msg!r}")


def decode_message(data: DataMessage) -> Message:
    """Typed message from a data payload; raise MessageError for a malformed body."""
    mid = data.message_id
    if mid == MSG_PROCESSED:
        return decode_processed_vars(data.body)
    if mid == MSG_REQUEST_PROCESSED:
        return decode_request(data.body)
    if mid == MSG_STOP_PROCESSED:
        if data.body:
            raise MessageError(f"stop message with {len(data.body)} body bytes")
        return StopProcessed()
    return UnknownMessage(mid, data.body)


def build_data_packet(link_seq: int, msg_seq: int, msg: Message, routing_id: int = ROUTING_ID) -> bytes:
    """A complete data packet carrying `msg` (link seq and message seq are u16)."""
    mid, body = encode_message(msg)
    return encode_packet(link_seq, TYPE_DATA, encode_data(DataMessage(routing_id, mid, msg_seq, body)))


def parse_data_packet(pkt: Packet) -> tuple[DataMessage, Message]:
    """(data header, typed message) of a data packet; raise MessageError."""
    if pkt.ptype != TYPE_DATA:
        raise MessageError(f"packet type {pkt.ptype} is not data")
    data = decode_data(pkt.payload)
    return data, decode_message(data)


# --------------------------------------------------------------------------- stream decoder


@dataclasses.dataclass(frozen=True, slots=True)
class StreamError:
    """Base of the typed errors the stream decoder yields (never raises).

    offset: stream position of the first byte concerned; size: bytes consumed by it.
    """

    offset: int
    size: int


@dataclasses.dataclass(frozen=True, slots=True)
class Garbage(StreamError):
    """Bytes that do not start a plausible packet (including false `BA AB` splits with an
    impossible header)."""

    data: bytes = b""


@dataclasses.dataclass(frozen=True, slots=True)
class BadChecksum(StreamError):
    """A complete packet by its length field whose checksum does not match.

    No sync occurs inside it, so all `size` bytes were consumed.
    """

    seq: int = 0
    ptype: int = 0
    expected: int = 0
    received: int = 0


@dataclasses.dataclass(frozen=True, slots=True)
class Truncated(StreamError):
    """A packet start that never completed: its claimed span failed the checksum and holds a
    later sync (so it was probably cut short by the next packet), or the stream ended or
    stalled inside it.  Only the bytes up to the next sync were consumed."""

    seq: int = -1
    reason: str = ""


Event = Packet | Garbage | BadChecksum | Truncated


class StreamDecoder:
    """Incremental decoder: feed() arbitrary chunks, get packets and typed errors.

    Splits on `BA AB`; a candidate header must be plausible (type 1-3, payload <=
    max_payload, data payload >= 12 bytes whose inner length field agrees, ACK/NAK payload
    <= 16) and the checksum must match.  A rejected candidate consumes only up to the next
    sync inside it, so a real packet that it overlapped is still found (resynchronisation).
    A candidate waits until its claimed length has arrived; abandon() gives it up (use it
    when the stream stalls), flush() at end of stream.  Every input byte ends up in exactly
    one event, except a trailing partial packet still pending.
    """

    def __init__(self, max_payload: int = MAX_PAYLOAD, check_inner_length: bool = True):
        self.max_payload = max_payload
        self.check_inner_length = check_inner_length
        self._buf = bytearray()
        self._offset = 0  # stream position of _buf[0]
        self._garbage = bytearray()
        self._garbage_at = 0

    @property
    def pending(self) -> int:
        """Bytes buffered for a packet that has started but not completed."""
        return len(self._buf)

    @property
    def position(self) -> int:
        """Total bytes fed so far."""
        return self._offset + len(self._buf)

    def feed(self, chunk: bytes) -> list[Event]:
        """Add bytes; return the events they complete, in stream order."""
        self._buf += chunk
        out: list[Event] = []
        self._scan(out, final=False)
        self._emit_garbage(out)
        return out

    def abandon(self) -> list[Event]:
        """Give up the pending candidate packet (stream stalled inside it) and rescan."""
        out: list[Event] = []
        if self._buf[:2] == SYNC:
            self._reject_pending(out, "stalled")
            self._scan(out, final=False)
        elif self._buf:
            self._add_garbage(len(self._buf))
        self._emit_garbage(out)
        return out

    def flush(self) -> list[Event]:
        """End of stream: resolve every pending byte into events."""
        out: list[Event] = []
        self._scan(out, final=True)
        self._emit_garbage(out)
        return out

    # -- internals

    def _consume(self, n: int) -> bytes:
        data = bytes(self._buf[:n])
        del self._buf[:n]
        self._offset += n
        return data

    def _add_garbage(self, n: int) -> None:
        if not self._garbage:
            self._garbage_at = self._offset
        self._garbage += self._consume(n)

    def _emit_garbage(self, out: list[Event]) -> None:
        if self._garbage:
            g = bytes(self._garbage)
            out.append(Garbage(self._garbage_at, len(g), g))
            self._garbage.clear()

    def _reject_pending(self, out: list[Event], reason: str) -> None:
        """The candidate at _buf[0] failed: consume up to the next sync inside it."""
        buf = self._buf
        j = buf.find(SYNC, 2)
        if j < 0:
            j = len(buf) - 1 if buf[-1] == 0xBA and len(buf) > 2 else len(buf)
        seq = struct.unpack_from("<H", buf, 2)[0] if len(buf) >= 4 else -1
        self._emit_garbage(out)
        at = self._offset
        self._consume(j)
        out.append(Truncated(at, j, seq, reason))

    def _scan(self, out: list[Event], final: bool) -> None:
        buf = self._buf
        while buf:
            i = buf.find(SYNC)
            if i < 0:
                keep = 1 if buf[-1] == 0xBA and not final else 0
                if len(buf) - keep:
                    self._add_garbage(len(buf) - keep)
                return
            if i:
                self._add_garbage(i)
            if len(buf) < L1_HEADER_SIZE:
                if final:
                    self._reject_pending(out, "end of stream in header")
                    continue
                return
            _, seq, length, ptype = L1_HEADER.unpack_from(buf)
            if not self._plausible(length, ptype):
                self._add_garbage(2)  # a sync cannot start at the next byte (0xAB)
                continue
            total = FRAME_OVERHEAD + length
            if len(buf) < total:
                if final:
                    self._reject_pending(out, "end of stream")
                    continue
                return
            received = buf[total - 2] | (buf[total - 1] << 8)
            expected = sum(memoryview(buf)[L1_HEADER_SIZE:total - 2]) & 0xFFFF
            if received == expected:
                self._emit_garbage(out)
                at = self._offset
                frame = self._consume(total)
                out.append(Packet(seq, ptype, frame[L1_HEADER_SIZE:total - 2], at))
                continue
            # checksum failed: a later sync inside the span may start the real packet
            j = buf.find(SYNC, 2, total + 1)
            self._emit_garbage(out)
            at = self._offset
            if j < 0:
                # keep a last 0xBA that may begin the next sync
                n = total - 1 if (buf[total - 1] == 0xBA and len(buf) == total and not final) else total
                self._consume(n)
                out.append(BadChecksum(at, n, seq, ptype, expected, received))
            else:
                self._consume(j)
                out.append(Truncated(at, j, seq, "checksum failed, sync inside span"))

    def _plausible(self, length: int, ptype: int) -> bool:
        if ptype == TYPE_DATA:
            if length < DATA_HEADER_SIZE or length > self.max_payload:
                return False
            if self.check_inner_length and len(self._buf) >= L1_HEADER_SIZE + DATA_HEADER_SIZE:
                inner = struct.unpack_from("<H", self._buf, L1_HEADER_SIZE + 10)[0]
                return inner == length - DATA_HEADER_SIZE
            return True
        if ptype in (TYPE_ACK, TYPE_NAK):
            return length <= MAX_ACK_PAYLOAD
        return False


def decode_stream(data: bytes, **kw) -> list[Event]:
    """All events of a complete byte string (feed + flush)."""
    dec = StreamDecoder(**kw)
    return dec.feed(data) + dec.flush()


# --------------------------------------------------------------------------- marker mapping


def marker_from_vars(pv: ProcessedVariables, marker: str = "bsr") -> tuple[float, str]:
    """(y, status) from processed variables.

    marker "bsr": y = BSR% / 100;  "bis": y = 1 - BIS/100.  Sentinel -> (NaN, "invalid");
    a value outside 0-100 -> (NaN, "out_of_range").
    """
    raw = _marker_raw(pv, marker)
    if is_invalid_raw(raw):
        return math.nan, "invalid"
    if not 0 <= raw <= 1000:
        return math.nan, "out_of_range"
    return (raw / 1000.0 if marker == "bsr" else 1.0 - raw / 1000.0), "ok"


def quality_from_vars(pv: ProcessedVariables) -> float:
    """Signal quality in % (0-100) from SQI (0.1 % steps); 0 when SQI is invalid."""
    if is_invalid_raw(pv.sqi):
        return 0.0
    return min(max(pv.sqi / 10.0, 0.0), 100.0)


def _marker_raw(pv: ProcessedVariables, marker: str) -> int:
    if marker == "bsr":
        return pv.bsr
    if marker == "bis":
        return pv.bis
    raise ValueError(f"marker {marker!r} not one of {MARKERS}")


def vars_from_marker(y: float, quality: float = 100.0, marker: str = "bsr",
                     t_min: float | None = None, artifacts: int = 0) -> ProcessedVariables:
    """Inverse of marker_from_vars (used by the emulator): y -> BSR or BIS at 0.1 resolution.

    NaN y or quality -> the sentinel; y is clipped to [0, 1].  The field the marker does not
    use is filled from the same y with the other mapping; SEF95, total power and EMG get
    fixed plausible values (12 Hz, 60 dB, 30 dB).  t_min -> our t_ms extension.
    """
    if marker not in MARKERS:
        raise ValueError(f"marker {marker!r} not one of {MARKERS}")
    if math.isfinite(y):
        yc = min(max(y, 0.0), 1.0)
        bsr, bis = round(yc * 1000), round((1.0 - yc) * 1000)
    else:
        bsr = bis = INVALID_RAW
    sqi = round(min(max(quality, 0.0), 100.0) * 10) if math.isfinite(quality) else INVALID_RAW
    t_ms = None if t_min is None else round(t_min * 60000.0)
    return ProcessedVariables(bsr=bsr, sef95=1200, bis=bis, total_power=6000, emg=3000,
                              sqi=sqi, artifacts=artifacts, t_ms=t_ms)


class SeqUnwrapper:
    """Turns the device's u16 message sequence into a monotonic int.

    The first value is taken as is.  Forward steps (mod 2**16, < 2**15) advance; a step back
    of <= `late_window` is a late or duplicate sample (returns None: drop it); a larger step
    back is a device restart: the count continues at last + 1 (counted in `restarts`).
    """

    def __init__(self, late_window: int = 256):
        self.late_window = late_window
        self.last: int | None = None
        self.last_raw: int | None = None
        self.restarts = 0

    def __call__(self, raw: int) -> int | None:
        raw &= 0xFFFF
        if self.last is None or self.last_raw is None:
            self.last = self.last_raw = raw
            return raw
        d = (raw - self.last_raw) & 0xFFFF
        if d == 0:
            return None
        if d >= 0x8000:
            if 0x10000 - d <= self.late_window:
                return None
            self.restarts += 1
            d = 1
        self.last_raw = raw
        self.last += d
        return self.last


# --------------------------------------------------------------------------- async driver


def _default_clock() -> Callable[[], float]:
    t0 = time.monotonic()
    return lambda: (time.monotonic() - t0) / 60.0


class BISVistaMonitor(MarkerSource):
    """BIS Vista on a serial port, as a MarkerSource.

    A reader thread owns the port (blocking pyserial reads with a short timeout, all writes,
    reconnection with back-off); it hands samples to the event loop with
    loop.call_soon_threadsafe, where they are stamped with `now_min()` and published.  The
    loop never blocks on the port.

    port: serial device or a stable symlink to it; baud: 57600 (8N1); marker: "bsr"
    (y = BSR%/100) or "bis" (y = 1 - BIS/100); period_s: requested period (1, 5, 60 or 300 s).
    now_min: the daemon's clock (session time, min), called on the loop thread; default
    monotonic minutes since construction.  use_device_time: stamp with our t_ms extension when
    a packet carries it.  min_quality_pct: if set, samples below it get status "low_quality".
    stale_after_s: no sample for this long (wall s) -> re-send the request (default
    3 * period_s + 2).  open_timeout_s: open() waits this long for the request's ACK or a
    first sample (require_answer).  reconnect_min_s/reconnect_max_s: back-off bounds.
    read_timeout_s: pyserial read timeout.  stall_s: give up a partial packet after this long
    without completing.  send_acks: ACK each valid data packet, NAK bad ones.  on_sample:
    optional callback for every new sample (loop thread).
    """

    def __init__(self, port: str, baud: int = 57600, marker: str = "bsr", period_s: int = 1, *,
                 now_min: Callable[[], float] | None = None, use_device_time: bool = False,
                 min_quality_pct: float | None = None, stale_after_s: float | None = None,
                 open_timeout_s: float = 2.0, require_answer: bool = True,
                 reconnect_min_s: float = 0.2, reconnect_max_s: float = 5.0,
                 read_timeout_s: float = 0.05, stall_s: float = 1.0, send_acks: bool = True,
                 max_payload: int = MAX_PAYLOAD,
                 on_sample: Callable[[MarkerSample], None] | None = None):
        if marker not in MARKERS:
            raise ValueError(f"marker {marker!r} not one of {MARKERS}")
        if period_s not in PERIODS_S or period_s == PERIOD_ONCE:
            raise ValueError(f"period_s {period_s} not one of 1, 5, 60, 300")
        self.port = port
        self.baud = baud
        self.marker = marker
        self.period_s = period_s
        self.now_min = now_min or _default_clock()
        self.use_device_time = use_device_time
        self.min_quality_pct = min_quality_pct
        self.stale_after_s = 3.0 * period_s + 2.0 if stale_after_s is None else stale_after_s
        self.open_timeout_s = open_timeout_s
        self.require_answer = require_answer
        self.reconnect_min_s = reconnect_min_s
        self.reconnect_max_s = reconnect_max_s
        self.read_timeout_s = read_timeout_s
        self.stall_s = stall_s
        self.send_acks = send_acks
        self.max_payload = max_payload
        self.on_sample = on_sample
        self.stats: dict[str, int] = dict.fromkeys(
            ("packets", "samples", "acks_rx", "naks_rx", "acks_tx", "naks_tx", "bad_checksum",
             "truncated", "garbage_bytes", "bad_message", "late_or_duplicate", "other_messages",
             "connects", "disconnects", "open_failures", "requests_tx", "seq_restarts",
             "internal_errors"), 0)
        self._latest: MarkerSample | None = None
        self._latest_vars: ProcessedVariables | None = None
        self._waiters: list[tuple[int, asyncio.Future]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._ser = None
        self._answered: asyncio.Event | None = None
        self._nak_for_request = False
        self._link_seq = 0
        self._msg_seq = 0
        self._request_seqs: set[int] = set()
        self._unwrap = SeqUnwrapper()
        self._last_rx_wall: float | None = None
        self.connected = False

    # -- MarkerSource

    async def open(self) -> None:
        """Open the port, start the reader, request periodic processed variables.

        Raises DeviceDisconnected if the port cannot be opened, DeviceTimeout if the monitor
        neither ACKs the request nor sends a sample within open_timeout_s, DeviceError if it
        NAKs the request.
        """
        if self._thread is not None:
            return
        self._loop = asyncio.get_running_loop()
        self._answered = asyncio.Event()
        self._nak_for_request = False
        self._stop.clear()
        try:
            self._ser = await asyncio.to_thread(self._open_port)
        except Exception as e:  # serial.SerialException, OSError, ValueError
            raise DeviceDisconnected(f"BIS Vista: cannot open serial port {self.port!r}: {e}") from e
        self.connected = True
        self.stats["connects"] += 1
        log.info("BIS Vista connected on %s (%d baud, marker %s, period %d s)",
                 self.port, self.baud, self.marker, self.period_s)
        self._thread = threading.Thread(target=self._run, name=f"bisvista-{self.port}", daemon=True)
        self._thread.start()
        if not self.require_answer:
            return
        try:
            await asyncio.wait_for(self._answered.wait(), self.open_timeout_s)
        except asyncio.TimeoutError:
            await self.close()
            raise DeviceTimeout(
                f"BIS Vista on {self.port!r}: no ACK and no data within {self.open_timeout_s} s "
                "(check cable, baud rate and that the monitor's serial output is set to "
                "Vista Binary)") from None
        if self._nak_for_request:
            await self.close()
            raise DeviceError(f"BIS Vista on {self.port!r} rejected the request (NAK)")

    async def close(self) -> None:
        """Send stop (best effort), stop the reader, close the port.  Safe to call twice."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stop.set()
        await asyncio.to_thread(thread.join, 5.0)
        for _, fut in self._waiters:
            if not fut.done():
                fut.set_result(False)
        self._waiters.clear()
        log.info("BIS Vista on %s closed", self.port)

    def latest(self) -> MarkerSample | None:
        """The most recent sample, or None before the first.

        While the link is down (port lost, reconnecting, or closed) the last sample is
        returned with status "disconnected" (same t, seq and value), so a validator flags it
        at once instead of after its staleness limit.
        """
        s = self._latest
        if s is not None and not self.connected:
            return dataclasses.replace(s, status="disconnected")
        return s

    def latest_vars(self) -> ProcessedVariables | None:
        """The raw processed variables of the most recent sample (all fields, artifacts)."""
        return self._latest_vars

    async def wait_seq(self, seq: int, timeout: float) -> bool:
        """Wait (wall s) for the sample with device sequence >= seq; False on time-out."""
        if self._latest is not None and self._latest.seq >= seq:
            return True
        fut = asyncio.get_running_loop().create_future()
        entry = (seq, fut)
        self._waiters.append(entry)
        try:
            return await asyncio.wait_for(fut, timeout)
        except asyncio.TimeoutError:
            return False
        finally:
            if entry in self._waiters:
                self._waiters.remove(entry)

    def age_s(self) -> float | None:
        """Wall-clock seconds since the latest sample arrived (None before the first)."""
        return None if self._last_rx_wall is None else time.monotonic() - self._last_rx_wall

    # -- loop side

    def _deliver(self, pv: ProcessedVariables, seq: int) -> None:
        value, status = marker_from_vars(pv, self.marker)
        quality = quality_from_vars(pv)
        if status == "ok" and self.min_quality_pct is not None and quality < self.min_quality_pct:
            status = "low_quality"
        t = pv.t_min if (self.use_device_time and pv.t_ms is not None) else self.now_min()
        self._latest_vars = pv
        self._latest = MarkerSample(t=t, value=value, quality=quality, status=status, seq=seq)
        self._last_rx_wall = time.monotonic()
        if self._answered is not None:
            self._answered.set()
        for s, fut in list(self._waiters):
            if s <= seq and not fut.done():
                fut.set_result(True)
        if self.on_sample is not None:
            try:
                self.on_sample(self._latest)
            except Exception:
                log.exception("BIS Vista: on_sample callback failed")

    def _request_answered(self, nak: bool) -> None:
        if nak:
            self._nak_for_request = True
        if self._answered is not None:
            self._answered.set()

    def _call_loop(self, fn, *args) -> None:
        with contextlib.suppress(RuntimeError):  # loop closed
            self._loop.call_soon_threadsafe(fn, *args)

    # -- reader thread

    def _open_port(self):
        import serial

        ser = serial.Serial(self.port, self.baud, bytesize=8, parity="N", stopbits=1,
                            timeout=self.read_timeout_s, write_timeout=1.0,
                            xonxoff=False, rtscts=False, dsrdtr=False, exclusive=True)
        with contextlib.suppress(Exception):
            ser.reset_input_buffer()
        return ser

    def _write(self, data: bytes) -> None:
        import serial

        try:
            self._ser.write(data)
        except serial.SerialTimeoutException:
            log.debug("BIS Vista: write timed out on %s", self.port)

    def _send_request(self) -> None:
        seq = self._link_seq
        self._link_seq = (self._link_seq + 1) & 0xFFFF
        self._request_seqs = {seq}
        pkt = build_data_packet(seq, self._msg_seq, RequestProcessed(0, self.period_s))
        self._msg_seq = (self._msg_seq + 1) & 0xFFFF
        self._write(pkt)
        self.stats["requests_tx"] += 1

    def _send_stop(self) -> None:
        seq = self._link_seq
        self._link_seq = (self._link_seq + 1) & 0xFFFF
        self._write(build_data_packet(seq, self._msg_seq, StopProcessed()))
        self._msg_seq = (self._msg_seq + 1) & 0xFFFF

    def _run(self) -> None:
        import serial

        dec = StreamDecoder(max_payload=self.max_payload)
        backoff = self.reconnect_min_s
        last_request = 0.0
        last_progress = time.monotonic()  # last valid sample or (re)request
        silence_logged = False
        pending_start, pending_since = 0, time.monotonic()
        need_request = True
        attempts, last_open_error, lost_at = 0, None, None
        while not self._stop.is_set():
            if self._ser is None:
                try:
                    self._ser = self._open_port()
                except Exception as e:
                    self.stats["open_failures"] += 1
                    attempts += 1
                    why = str(e)
                    if why != last_open_error:  # one line per distinct failure, not per retry
                        log.warning("BIS Vista: cannot open %s (%s); retrying with back-off "
                                    "%g-%g s", self.port, why, self.reconnect_min_s,
                                    self.reconnect_max_s)
                        last_open_error = why
                    else:
                        log.debug("BIS Vista: still cannot open %s (attempt %d)", self.port, attempts)
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2.0, self.reconnect_max_s)
                    continue
                self.connected = True
                self.stats["connects"] += 1
                log.info("BIS Vista: reconnected on %s after %d failed attempt(s), %.1f s; "
                            "re-sending the request", self.port, attempts,
                            time.monotonic() - (lost_at or time.monotonic()))
                attempts, last_open_error, lost_at = 0, None, None
                backoff = self.reconnect_min_s
                dec = StreamDecoder(max_payload=self.max_payload)
                need_request = True
            try:
                now = time.monotonic()
                silent = (now - last_progress > self.stale_after_s
                          and now - last_request > self.stale_after_s)
                if need_request or silent:
                    if not need_request and not silence_logged:
                        log.warning("BIS Vista on %s: no valid sample for %.1f s; re-sending the request",
                                    self.port, now - last_progress)
                        silence_logged = True
                    self._send_request()
                    last_request = now
                    if need_request:
                        last_progress = now
                    need_request = False
                n = self._ser.in_waiting
                data = self._ser.read(max(1, min(n, 4096)))
            except (serial.SerialException, OSError) as e:
                self._drop_port(f"{type(e).__name__}: {e}")
                lost_at = time.monotonic()
                continue
            now = time.monotonic()
            events = dec.feed(data) if data else []
            # a candidate packet that has not completed for stall_s (no byte consumed) is
            # given up, so a false header claiming a long length cannot hold real packets back
            start = dec.position - dec.pending
            if not dec.pending or start != pending_start:
                pending_start, pending_since = start, now
            elif now - pending_since > self.stall_s:
                events += dec.abandon()
                pending_start, pending_since = dec.position - dec.pending, now
            try:
                for ev in events:
                    if self._handle(ev):
                        last_progress = now
                        silence_logged = False
            except (serial.SerialException, OSError) as e:
                self._drop_port(f"{type(e).__name__}: {e}")
                lost_at = time.monotonic()
            except Exception:  # a bug must not kill the reader silently
                self.stats["internal_errors"] += 1
                log.exception("BIS Vista on %s: unexpected error while handling a packet", self.port)
        # stopping
        if self._ser is not None:
            with contextlib.suppress(Exception):
                self._send_stop()
            with contextlib.suppress(Exception):
                self._ser.close()
            self._ser = None
        self.connected = False

    def _drop_port(self, why: str) -> None:
        log.warning("BIS Vista: lost %s (%s); reconnecting", self.port, why)
        self.stats["disconnects"] += 1
        self.connected = False
        with contextlib.suppress(Exception):
            self._ser.close()
        self._ser = None

    def _handle(self, ev: Event) -> bool:
        """Act on one decoder event; True when it was a new valid sample."""
        st = self.stats
        if isinstance(ev, Garbage):
            st["garbage_bytes"] += ev.size
            return False
        if isinstance(ev, BadChecksum):
            st["bad_checksum"] += 1
            log.debug("BIS Vista: bad checksum (seq %d)", ev.seq)
            if self.send_acks and ev.ptype == TYPE_DATA:
                self._write(encode_nak(ev.seq))
                st["naks_tx"] += 1
            return False
        if isinstance(ev, Truncated):
            st["truncated"] += 1
            return False
        st["packets"] += 1
        if ev.ptype in (TYPE_ACK, TYPE_NAK):
            st["acks_rx" if ev.ptype == TYPE_ACK else "naks_rx"] += 1
            if ev.seq in self._request_seqs:
                self._request_seqs.discard(ev.seq)
                self._call_loop(self._request_answered, ev.ptype == TYPE_NAK)
                if ev.ptype == TYPE_NAK:
                    log.warning("BIS Vista on %s: the monitor NAKed the request", self.port)
            return False
        try:
            data, msg = parse_data_packet(ev)
        except MessageError as e:
            st["bad_message"] += 1
            log.debug("BIS Vista: malformed message: %s", e)
            if self.send_acks:
                self._write(encode_nak(ev.seq))
                st["naks_tx"] += 1
            return False
        if self.send_acks:
            self._write(encode_ack(ev.seq))
            st["acks_tx"] += 1
        if not isinstance(msg, ProcessedVariables):
            st["other_messages"] += 1
            return False
        restarts = self._unwrap.restarts
        seq = self._unwrap(data.seq)
        if self._unwrap.restarts != restarts:
            st["seq_restarts"] += 1
            log.warning("BIS Vista on %s: device sequence went back to %d; counting on", self.port, data.seq)
        if seq is None:
            st["late_or_duplicate"] += 1
            return False
        st["samples"] += 1
        self._call_loop(self._deliver, msg, seq)
        return True


def iter_packets(events: Iterable[Event]) -> list[Packet]:
    """The packets among decoder events."""
    return [e for e in events if isinstance(e, Packet)]
