"""A BIS Vista emulator speaking our "Vista Binary" definition on a pseudo-terminal.

The simulated patient behind it decides what is sent and when: the primary API is
``publish(y, quality, t_min)``, called by the simulated monitor every T_y of simulated time;
the emulator maps y back to BSR (or BIS) with the same marker convention as the driver and
sends a 0x34 packet if the host has requested processed variables (0x73) and not stopped
them (0x74).  Alternatively ``sample_fn() -> (y, quality_pct[, t_min])`` is polled at the
requested period (times ``period_scale``) in wall time.

The port is a stable symlink (``port``) re-pointed at each new pty: ``vanish()`` closes the
pty and removes the link (the driver's reads fail with SerialException, its re-opens fail),
``reappear()`` makes a new pty and re-points the link (the driver re-opens the same path and
re-sends its request; a reappeared emulator has forgotten the old request).

One I/O thread does everything (select on the pty master and a wake-up pipe); publish() and
the fault setters only enqueue, so they never block the caller's event loop.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import random
import select
import shutil
import struct
import tempfile
import threading
import time
import tty
from collections.abc import Callable

from adapters import bisvista as bv

FAULTS = ("dropout", "invalid", "bad_checksum", "bit_error", "truncate", "garbage",
          "false_header", "long_false_header", "false_split")


class BISVistaEmulator:
    """Emulated BIS Vista on a pty.

    marker: "bsr" or "bis" (how y maps to the packet, as in the driver); link_path: the stable
    port path (default: a symlink in a fresh temp dir); sample_fn: optional polled source;
    period_scale: wall seconds per requested second in sample_fn mode; send_timestamps: put
    t_min into our t_ms extension; ack_requests: ACK valid host data packets (NAK bad ones);
    retransmit_on_nak: resend a sample packet (clean copy) when the host NAKs it; seed: RNG
    seed of the protocol faults.
    """

    def __init__(self, marker: str = "bsr", link_path: str | None = None, *,
                 sample_fn: Callable[[], tuple] | None = None, period_scale: float = 1.0,
                 send_timestamps: bool = True, ack_requests: bool = True,
                 retransmit_on_nak: bool = False, seed: int = 0):
        if marker not in bv.MARKERS:
            raise ValueError(f"marker {marker!r} not one of {bv.MARKERS}")
        self.marker = marker
        self._tmpdir = None
        if link_path is None:
            self._tmpdir = tempfile.mkdtemp(prefix="bisvista-")
            link_path = os.path.join(self._tmpdir, "bisvista")
        self.port = link_path
        self.sample_fn = sample_fn
        self.period_scale = period_scale
        self.send_timestamps = send_timestamps
        self.ack_requests = ack_requests
        self.retransmit_on_nak = retransmit_on_nak
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._out: collections.deque = collections.deque()  # (due, kind, item)
        self._ctl: collections.deque = collections.deque()  # (fn, done event)
        self._faults: dict[str, int] = dict.fromkeys(FAULTS, 0)
        self.frozen = False
        self.low_sqi: float | None = None
        self.delay_s = 0.0
        self.silent = False
        self.streaming = False
        self.request_arg = 0
        self.period_s: int | None = None
        self._seq = 0
        self._link_seq = 0
        self._last_sent: tuple[float, float] | None = None
        self._latest: tuple[int, float, float, float | None] | None = None
        self._sent_clean: collections.OrderedDict[int, bytes] = collections.OrderedDict()
        self._next_tick: float | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self.device_path: str | None = None
        self._thread: threading.Thread | None = None
        self._running = False
        self._wake_r, self._wake_w = os.pipe()
        os.set_blocking(self._wake_w, False)
        self._dec = bv.StreamDecoder()
        self.stats: dict[str, int] = dict.fromkeys(
            ("packets_tx", "samples_tx", "published", "unrequested", "dropped", "silenced",
             "faults", "requests_rx", "stops_rx", "acks_rx", "naks_rx", "bad_rx",
             "retransmits", "tx_overflow", "vanish", "reappear"), 0)

    # -- lifecycle

    def start(self) -> str:
        """Create the pty and the port link, start the I/O thread; return the port path."""
        if self._thread is not None:
            return self.port
        self._make_pty()
        self._running = True
        self._thread = threading.Thread(target=self._run, name="bisvista-emulator", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        """Stop the thread, close the pty, remove the link.  Safe to call twice."""
        if self._thread is None:
            return
        self._running = False
        self._wake()
        self._thread.join(5.0)
        self._thread = None
        self._close_pty()
        wake_r, wake_w, self._wake_r, self._wake_w = self._wake_r, self._wake_w, None, None
        for fd in (wake_r, wake_w):
            with contextlib.suppress(OSError):
                os.close(fd)
        if self._tmpdir:
            shutil.rmtree(self._tmpdir, ignore_errors=True)

    def __enter__(self) -> BISVistaEmulator:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- the simulated monitor's API

    def publish(self, y: float, quality: float = 100.0, t_min: float | None = None,
                seq: int | None = None) -> int:
        """Offer one sample: y marker (dimensionless), quality (%), t_min session time (min).

        Returns its sequence number (ours, counting every published sample from 0, or `seq`
        if given); it is sent (low 16 bits on the wire) only while the host streams.
        """
        with self._lock:
            if seq is None:
                seq = self._seq
            self._seq = seq + 1
            self.stats["published"] += 1
            self._latest = (seq, y, quality, t_min)
            if self.streaming:
                self._out.append((time.monotonic() + self.delay_s, "sample", (seq, y, quality, t_min)))
            else:
                self.stats["unrequested"] += 1
        self._wake()
        return seq

    @property
    def next_seq(self) -> int:
        """The sequence number the next publish() will get."""
        return self._seq

    def wait_streaming(self, timeout: float = 2.0, value: bool = True) -> bool:
        """Block until the host has requested (value=True) or stopped the stream."""
        with self._cond:
            return self._cond.wait_for(lambda: self.streaming == value, timeout)

    def wait_stat(self, name: str, at_least: int, timeout: float = 2.0) -> bool:
        """Block until stats[name] >= at_least."""
        with self._cond:
            return self._cond.wait_for(lambda: self.stats[name] >= at_least, timeout)

    # -- faults

    def inject(self, fault: str, n: int = 1) -> None:
        """Apply `fault` to the next n sample packets.

        Marker faults: "dropout" (not sent; its seq is used up), "invalid" (marker field carries
        the sentinel -32768).  Protocol faults: "bad_checksum" (checksum + 1), "bit_error" (one
        random bit flipped after the 8-byte header), "truncate" (only the first 2..len-1
        bytes sent), "garbage" (1-40 random bytes before it), "false_header" (a plausible fake
        header, type 1 with consistent inner length, claiming 40 payload bytes but only 20
        bytes long, before it: overlaps the real packet), "long_false_header" (the same but
        claiming 1000 payload bytes: the host waits for them until it gives the candidate up),
        "false_split" (our extension header
        inside the payload is overwritten with `BA AB` + a plausible L1 header; the packet
        stays valid, without timestamp).
        """
        if fault not in FAULTS:
            raise ValueError(f"fault {fault!r} not one of {FAULTS}")
        with self._lock:
            self._faults[fault] += n

    def set_frozen(self, on: bool) -> None:
        """Frozen value: keep sending the last sent y and quality (seq and time advance)."""
        self.frozen = on

    def set_low_sqi(self, quality_pct: float | None) -> None:
        """Override the SQI of every sample (%), None to stop."""
        self.low_sqi = quality_pct

    def set_delay(self, delay_s: float) -> None:
        """Slow replies: delay every outgoing packet (samples and ACKs) by delay_s."""
        self.delay_s = delay_s

    def set_silent(self, on: bool) -> None:
        """Silence: send nothing at all (samples, ACKs) while on; requests are still seen."""
        self.silent = on

    def vanish(self, timeout: float = 2.0) -> None:
        """The port disappears: the pty closes and the link is removed."""
        self._control(self._do_vanish, timeout)

    def reappear(self, timeout: float = 2.0) -> str:
        """A new pty behind the same link; the stream is off until the host requests again."""
        self._control(self._do_reappear, timeout)
        return self.port

    # -- internals: pty

    def _make_pty(self) -> None:
        m, s = os.openpty()
        tty.setraw(m)
        tty.setraw(s)
        os.set_blocking(m, False)
        self._master, self._slave = m, s  # we keep the slave open: no EIO while the host is away
        self.device_path = os.ttyname(s)
        tmp = self.port + ".new"
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        os.symlink(self.device_path, tmp)
        os.replace(tmp, self.port)
        self._dec = bv.StreamDecoder()

    def _close_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.port)

    def _do_vanish(self) -> None:
        self._close_pty()
        with self._lock:
            self.streaming = False
            self._out.clear()
        self.stats["vanish"] += 1

    def _do_reappear(self) -> None:
        if self._master is None:
            self._make_pty()
        self.streaming = False
        self.stats["reappear"] += 1

    def _control(self, fn, timeout: float) -> None:
        done = threading.Event()
        with self._lock:
            self._ctl.append((fn, done))
        self._wake()
        if not done.wait(timeout):
            raise TimeoutError("emulator thread did not answer")

    def _wake(self) -> None:
        if self._wake_w is None:
            return
        with contextlib.suppress(BlockingIOError, OSError):
            os.write(self._wake_w, b"x")

    # -- internals: I/O thread

    def _run(self) -> None:
        while self._running:
            now = time.monotonic()
            timeout = 0.2
            with self._lock:
                if self._out:
                    timeout = min(timeout, max(0.0, self._out[0][0] - now))
            if self._next_tick is not None:
                timeout = min(timeout, max(0.0, self._next_tick - now))
            fds = [self._wake_r] + ([self._master] if self._master is not None else [])
            try:
                readable, _, _ = select.select(fds, [], [], timeout)
            except (OSError, ValueError):
                readable = []
            if self._wake_r in readable:
                with contextlib.suppress(OSError):
                    os.read(self._wake_r, 4096)
            while True:
                with self._lock:
                    if not self._ctl:
                        break
                    fn, done = self._ctl.popleft()
                fn()
                done.set()
            if self._master is not None and self._master in readable:
                self._read_host()
            self._tick()
            self._send_due()
            with self._cond:
                self._cond.notify_all()

    def _read_host(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except BlockingIOError:
            return
        except OSError:
            return  # EIO: no slave open; we keep ours open, so this is transient
        for ev in self._dec.feed(data):
            if isinstance(ev, bv.Packet):
                self._on_packet(ev)
            elif isinstance(ev, bv.BadChecksum):
                self.stats["bad_rx"] += 1
                if self.ack_requests and ev.ptype == bv.TYPE_DATA:
                    self._queue_raw(bv.encode_nak(ev.seq))
            else:
                self.stats["bad_rx"] += 1

    def _on_packet(self, pkt: bv.Packet) -> None:
        if pkt.ptype == bv.TYPE_ACK:
            self.stats["acks_rx"] += 1
            return
        if pkt.ptype == bv.TYPE_NAK:
            self.stats["naks_rx"] += 1
            clean = self._sent_clean.get(pkt.seq)
            if self.retransmit_on_nak and clean is not None:
                self.stats["retransmits"] += 1
                del self._sent_clean[pkt.seq]
                self._queue_raw(clean)
            return
        try:
            _, msg = bv.parse_data_packet(pkt)
        except bv.MessageError:
            self.stats["bad_rx"] += 1
            if self.ack_requests:
                self._queue_raw(bv.encode_nak(pkt.seq))
            return
        if isinstance(msg, bv.RequestProcessed):
            self.stats["requests_rx"] += 1
            self.request_arg = msg.arg
            self.period_s = 1 if msg.period_s is None else msg.period_s
            if self.ack_requests:
                self._queue_raw(bv.encode_ack(pkt.seq))
            if self.period_s == bv.PERIOD_ONCE:
                self.streaming = False
                self._next_tick = None
                if self.sample_fn is not None:
                    self._queue_polled()
                elif self._latest is not None:
                    with self._lock:
                        self._out.append((time.monotonic() + self.delay_s, "sample", self._latest))
            else:
                self.streaming = True
                if self.sample_fn is not None:
                    self._next_tick = time.monotonic()
        elif isinstance(msg, bv.StopProcessed):
            self.stats["stops_rx"] += 1
            self.streaming = False
            self._next_tick = None
            if self.ack_requests:
                self._queue_raw(bv.encode_ack(pkt.seq))
        else:
            self.stats["bad_rx"] += 1
            if self.ack_requests:
                self._queue_raw(bv.encode_nak(pkt.seq))

    def _queue_raw(self, data: bytes) -> None:
        with self._lock:
            self._out.append((time.monotonic() + self.delay_s, "raw", data))

    def _queue_polled(self) -> None:
        r = tuple(self.sample_fn())
        y, q = float(r[0]), float(r[1])
        t = r[2] if len(r) > 2 else None
        with self._lock:
            seq = self._seq
            self._seq += 1
            self._latest = (seq, y, q, t)
            self._out.append((time.monotonic() + self.delay_s, "sample", (seq, y, q, t)))

    def _tick(self) -> None:
        if self._next_tick is None or not self.streaming or self.sample_fn is None:
            return
        now = time.monotonic()
        if now >= self._next_tick:
            self._queue_polled()
            step = max(self.period_s or 1, 1) * self.period_scale
            self._next_tick += step
            if self._next_tick < now:  # overrun: skip to the next deadline
                self._next_tick = now + step

    def _send_due(self) -> None:
        while True:
            with self._lock:
                if not self._out or self._out[0][0] > time.monotonic():
                    return
                _, kind, item = self._out.popleft()
            if self.silent or self._master is None:
                self.stats["silenced"] += 1
                continue
            if kind == "raw":
                self._write(item)
            else:
                self._send_sample(*item)

    def _take(self, fault: str) -> bool:
        with self._lock:
            if self._faults[fault] > 0:
                self._faults[fault] -= 1
                self.stats["faults"] += 1
                return True
        return False

    def _send_sample(self, seq: int, y: float, quality: float, t_min: float | None) -> None:
        if self._take("dropout"):
            self.stats["dropped"] += 1
            return
        if self.frozen and self._last_sent is not None:
            y, quality = self._last_sent
        self._last_sent = (y, quality)
        if self._take("invalid"):
            y = math.nan
        if self.low_sqi is not None:
            quality = self.low_sqi
        pv = bv.vars_from_marker(y, quality, self.marker, t_min if self.send_timestamps else None)
        link_seq = self._link_seq
        self._link_seq = (self._link_seq + 1) & 0xFFFF
        pkt = bv.build_data_packet(link_seq, seq & 0xFFFF, pv)
        if self._take("false_split"):
            payload = bytearray(pkt[bv.L1_HEADER_SIZE:-2])
            # ext flags = BA AB <u16>, t_ms = <u16 len 40> <u16 type 1>: bit 0 of 0xBA is 0,
            # so the packet carries no timestamp and stays valid; the planted header also
            # passes the inner-length check (reserved word = 28)
            payload[12:20] = bv.SYNC + struct.pack("<HHH", self._rng.randrange(65536), 40, bv.TYPE_DATA)
            payload[30:32] = struct.pack("<H", 28)  # reserved word = a consistent inner length
            pkt = bv.encode_packet(link_seq, bv.TYPE_DATA, bytes(payload))
        clean = pkt
        wire = bytearray(pkt)
        if self._take("bad_checksum"):
            wire[-2] = (wire[-2] + 1) & 0xFF
        if self._take("bit_error"):
            i = self._rng.randrange(bv.L1_HEADER_SIZE, len(wire))
            wire[i] ^= 1 << self._rng.randrange(8)
        if self._take("truncate"):
            wire = wire[:self._rng.randrange(2, len(wire))]
        prefix = b""
        if self._take("garbage"):
            prefix += bytes(self._rng.randrange(256) for _ in range(self._rng.randrange(1, 41)))
        if self._take("false_header"):
            prefix += (struct.pack("<2sHHH", bv.SYNC, self._rng.randrange(65536), 40, bv.TYPE_DATA)
                       + bv.DATA_HEADER.pack(bv.ROUTING_ID, bv.MSG_PROCESSED, seq & 0xFFFF, 28))
        if self._take("long_false_header"):
            prefix += (struct.pack("<2sHHH", bv.SYNC, self._rng.randrange(65536), 1000, bv.TYPE_DATA)
                       + bv.DATA_HEADER.pack(bv.ROUTING_ID, bv.MSG_PROCESSED, seq & 0xFFFF, 988))
        self._sent_clean[link_seq] = clean
        while len(self._sent_clean) > 32:
            self._sent_clean.popitem(last=False)
        self._write(prefix + bytes(wire))
        self.stats["samples_tx"] += 1

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self._master, view)
            except BlockingIOError:
                self.stats["tx_overflow"] += 1  # host not reading: the rest is lost
                return
            except OSError:
                return
            view = view[n:]
        self.stats["packets_tx"] += 1
