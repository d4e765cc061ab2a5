"""NE-1000 link: one pump's serial port, owned by a dedicated I/O thread.

:class:`PumpLink` runs every request/reply exchange (retries, stale-reply
filtering, the framing of each mode), the ``SAF`` mode switch, reconnection
with back-off and idle port checks.  The pump's configuration is not its
business: after it has found the pump (``SAF n``) it calls the owner's
``configure(link, first)`` hook in the same thread.

Coroutines queue requests (:meth:`PumpLink.call`) and await futures the
thread resolves via ``loop.call_soon_threadsafe``: port access is serialised
without a lock, a blocking read or a back-off sleep never occupies the
loop's executor, and a vanished port is noticed while idle.

Units: times in s (wall, monotonic).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import queue
import select
import threading
import time
from typing import Callable, Iterable

from claddaemon.devices import DeviceDisconnected, DeviceError, DeviceTimeout, PumpAlarm

from .codec import (
    ALARM_CODES,
    EXPECT_ACK,
    GarbageBytes,
    NE1000ProtocolError,
    PumpCommError,
    Reply,
    ReplyDecoder,
    Request,
    raise_for_reply,
    reply_fits,
)

log = logging.getLogger("claddaemon.adapters.ne1000")

CLOSED, CONNECTING, CONNECTED, DISCONNECTED = "closed", "connecting", "connected", "disconnected"


class _Req:
    """One queued job for the I/O thread: an exchange, or a mode switch (``mode`` = n of SAF n)."""

    __slots__ = ("request", "expect", "future", "loop", "abandoned", "attempts", "mode")

    def __init__(self, request: Request | None, expect: str, future, loop, attempts: int, mode: int | None = None):
        self.request, self.expect, self.future, self.loop = request, expect, future, loop
        self.abandoned = False
        self.attempts = attempts
        self.mode = mode

    def settle(self, result=None, exc: BaseException | None = None) -> None:
        def done(fut=self.future):
            if not fut.done():
                fut.set_exception(exc) if exc is not None else fut.set_result(result)

        with contextlib.suppress(RuntimeError):  # loop closed
            self.loop.call_soon_threadsafe(done)


class PumpLink:
    """The serial link to one NE-1000 (see module doc).

    Args:
        port, baud, address: the serial device path, 8N1 baud rate, pump address 0-99.
        safe_mode_s: n of ``SAF n`` sent at every (re)connect (0 = basic mode).
        timeout_s: wall time to wait for one reply (s); retries: extra attempts.
        reconnect_backoff_s: waits between reopen attempts (the last one repeats).
        configure: ``configure(link, first)``, called in the I/O thread after ``SAF n``
            on every (re)connect; ``first`` on the first one.  It may raise DeviceError.
        on_event: ``on_event(level, kind, message)`` (from the I/O thread) for device events.
    """

    def __init__(self, port: str, baud: int, address: int, *, safe_mode_s: int, timeout_s: float,
                 retries: int, reconnect_backoff_s: Iterable[float],
                 configure: Callable[["PumpLink", bool], None],
                 on_event: Callable[[str, str, str], None]):
        self.port, self.baud, self.address = port, int(baud), int(address)
        self.safe_mode_s = int(safe_mode_s)
        self.timeout_s = float(timeout_s)
        self.retries = max(0, int(retries))
        self.reconnect_backoff_s = tuple(float(x) for x in reconnect_backoff_s) or (1.0,)
        self._configure_hook = configure
        self._on_event = on_event

        self.state = CLOSED
        self._state_lock = threading.Lock()
        self._alarm_lock = threading.Lock()
        self._pending_alarm: str | None = None
        self._queue: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._stop_evt = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None

        # owned by the I/O thread
        self._ser = None
        self.safe_active = False  #: framing in use (True: safe packets)
        self.decoder = ReplyDecoder()
        self._dirty = False
        self._needs_config = False
        self._configured_once = False
        self.last_ok_mono = 0.0  #: monotonic time of the last valid reply
        self.last_status = "S"  #: status char of the last reply ("S" after an alarm)
        self.link_losses = 0  #: times the port was lost
        self.reconnects = 0  #: successful reconnections after a loss
        self.reply_timeouts = 0  #: replies that did not come within timeout_s

    def tag(self) -> str:
        return f"NE-1000 {self.port} addr {self.address}"

    # -- loop side -------------------------------------------------------------

    async def start(self) -> None:
        """Start the I/O thread; return once the pump is found and configured (or raise)."""
        self._loop = asyncio.get_running_loop()
        self._stop_evt.clear()
        self.state = CONNECTING
        ready = self._loop.create_future()
        self._thread = threading.Thread(target=self._run, args=(ready,), name=f"ne1000-{self.port}", daemon=True)
        self._thread.start()
        try:
            await ready
        except BaseException:
            self.state = CLOSED
            await asyncio.to_thread(self._thread.join, 5.0)
            self._thread = None
            raise

    async def stop(self) -> None:
        """Stop the I/O thread and close the port."""
        self.state = CLOSED
        self._stop_evt.set()
        self._queue.put(None)
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, 5.0)
            self._thread = None

    @property
    def running(self) -> bool:
        return self._thread is not None

    async def call(self, command: str = "", args: str = "", expect: str = EXPECT_ACK, *,
                   mode: int | None = None) -> Reply:
        """Queue one exchange (or, with ``mode``, the switch ``SAF mode``) and await its Reply."""
        if self.state != CONNECTED:
            why = "not open" if self.state == CLOSED else "link down, reconnecting"
            raise DeviceDisconnected(f"{self.tag()}: {why}")
        fut = self._loop.create_future()
        request = None if mode is not None else Request(self.address, command, args)
        req = _Req(request, expect, fut, self._loop, self.retries + 1, mode)
        self._queue.put(req)
        try:
            return await asyncio.wait_for(fut, self._backstop_s)
        except asyncio.TimeoutError:
            raise DeviceTimeout(
                f"{self.tag()}: I/O thread did not finish {command or 'status poll'} in {self._backstop_s:.1f} s"
            ) from None
        finally:
            req.abandoned = True

    @property
    def _backstop_s(self) -> float:
        """Upper bound for one queued exchange incl. a re-probe and re-configuration (s)."""
        return (self.retries + 1) * 2 * self.timeout_s * 12 + 2.0

    def take_pending_alarm(self) -> str | None:
        """The alarm code a reply reported since the last call (once), or None."""
        with self._alarm_lock:
            code, self._pending_alarm = self._pending_alarm, None
        return code

    # -- I/O thread: life cycle ----------------------------------------------------

    def _set_state(self, state: str) -> None:
        with self._state_lock:
            if self.state != CLOSED:
                self.state = state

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
            err = e if isinstance(e, DeviceError) else DeviceDisconnected(f"{self.tag()}: cannot open: {e}")
            log.error("%s: open failed: %s", self.tag(), err)
            settle(err)
            return
        self._set_state(CONNECTED)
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
                self._serve(req)
        finally:
            self._close_port()
            self._fail_queued("closed")

    def _serve(self, req: _Req) -> None:
        try:
            if self._needs_config:
                self._reconfigure()
            if req.mode is not None:
                reply = self.enter_mode(req.mode)
            else:
                reply = self.exchange(req.request, req.expect, req.attempts)
            req.settle(reply)
        except DeviceTimeout as e:
            self._needs_config = True  # silent pump: it may come back in another framing
            req.settle(exc=e)
        except DeviceError as e:
            req.settle(exc=e)
        except Exception as e:  # noqa: BLE001 - SerialException, OSError: the port is gone
            self._lost(e)
            req.settle(exc=DeviceDisconnected(f"{self.tag()}: link lost ({type(e).__name__}: {e})"))

    def _fail_queued(self, why: str) -> None:
        while True:
            try:
                req = self._queue.get_nowait()
            except queue.Empty:
                return
            if req is not None:
                req.settle(exc=DeviceDisconnected(f"{self.tag()}: {why}"))

    def _close_port(self) -> None:
        ser, self._ser = self._ser, None
        if ser is not None:
            with contextlib.suppress(Exception):
                ser.close()

    def _lost(self, exc: BaseException) -> None:
        self._close_port()
        self._set_state(DISCONNECTED)
        self.link_losses += 1
        log.error("%s: link lost (%s: %s); reconnecting", self.tag(), type(exc).__name__, exc)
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
                        req.settle(exc=DeviceDisconnected(f"{self.tag()}: link down, reconnecting"))
            if self._stop_evt.is_set():
                return
            attempt += 1
            try:
                self._connect()
            except Exception as e:  # noqa: BLE001
                nxt = self.reconnect_backoff_s[min(attempt, len(self.reconnect_backoff_s) - 1)]
                why = str(e).removeprefix(self.tag() + ": ")
                log.warning("%s: reconnect attempt %d failed: %s; next try in %.1f s", self.tag(), attempt, why, nxt)
                continue
            self.reconnects += 1
            # log first: whoever sees the link connected also finds its log line
            log.info("%s: reconnected after %d attempt(s) (%s)", self.tag(), attempt, self.mode_text())
            self._set_state(CONNECTED)
            return

    def mode_text(self) -> str:
        return f"safe mode {self.safe_mode_s} s" if self.safe_active else "basic mode"

    def _connect(self) -> None:
        """Open the port, switch the pump to our mode (SAF n), configure it (thread side)."""
        import serial  # pyserial

        from claddaemon.serial_port import open_port  # the shared port layer (--capture hooks here)

        self._close_port()
        try:
            ser = open_port(self.port, self.baud, device="pump", timeout=0.02,
                            write_timeout=max(1.0, self.timeout_s), exclusive=None)
        except (serial.SerialException, OSError, ValueError) as e:
            raise DeviceDisconnected(f"{self.tag()}: cannot open port: {e}") from None
        self._ser = ser
        try:
            ser.reset_input_buffer()
            self._reconfigure()
        except BaseException:
            self._close_port()
            raise

    def _reconfigure(self) -> None:
        """SAF n, then the owner's configuration (after a (re)connect, time-outs or alarm R)."""
        self._needs_config = True
        self.enter_mode(self.safe_mode_s)
        first = not self._configured_once
        self._configure_hook(self, first)
        self._configured_once = True
        self._needs_config = False

    # -- I/O thread: mode switch and configuration commands -------------------------

    def enter_mode(self, n: int) -> Reply:
        """``SAF n``: sent safe-framed, its reply read in the new mode's framing.

        nesp-lib sends ``SAF n`` as a safe packet whatever the pump's mode, and
        reads the reply in the framing of the new mode (safe for n > 0, basic for
        SAF 0).  So this works from either mode without probing first.  The
        reply decoder accepts both framings here (our choice: the sources do not
        say how an alarm reply to SAF is framed); a pump that ignores a safe
        packet in basic mode gets ``SAF n`` basic-framed after one time-out.
        An alarm reply means "not executed": see :meth:`_alarm_resend`.
        """
        req = Request(self.address, "SAF", str(int(n)))
        last: DeviceError | None = None
        for tx_safe, attempts in ((True, self.retries + 1), (False, 1)):
            try:
                r = self._alarm_resend(
                    lambda: self.exchange(req, EXPECT_ACK, attempts=attempts, tx_safe=tx_safe, rx_safe=None,
                                          log_failures=False), f"SAF {n}")
            except (DeviceTimeout, NE1000ProtocolError, PumpCommError) as e:
                last = e
                self._dirty = True
                continue
            raise_for_reply(r, f"SAF {n}")
            self.safe_active = n > 0
            self.decoder.safe = self.safe_active
            if r.safe != self.safe_active:
                log.warning("%s: the reply to SAF %d came %s-framed, not in the new mode's framing",
                            self.tag(), n, "safe" if r.safe else "basic")
            return r
        raise DeviceTimeout(
            f"{self.tag()}: no reply to SAF {n} in safe or basic framing within {self.timeout_s} s "
            f"(check address {self.address}, baud rate {self.baud}, cable; last: {last})"
        )

    def command(self, command: str, args: str = "", expect: str = EXPECT_ACK, allow: tuple = ()) -> Reply:
        """One configuration exchange (thread side): alarm rule of :meth:`_alarm_resend`, then
        raise_for_reply unless the error code is in ``allow``."""
        what = f"{command} {args}".strip()
        req = Request(self.address, command, args)
        r = self._alarm_resend(lambda: self.exchange(req, expect, self.retries + 1), what)
        if r.error in allow:
            return r
        return raise_for_reply(r, what)

    def _alarm_resend(self, send: Callable[[], Reply], what: str) -> Reply:
        """Send; an alarm reply means "not executed" (the reply cleared it): send once more.

        Alarm R at the first connect is the power-on alarm: cleared, recorded as a device
        event, not reported as a pump alarm.  Any other alarm (and R on a reconnect: the
        pump was reset and has stopped) stays pending for the next caller.
        """
        r = send()
        if r.alarm is None:
            return r
        meaning = ALARM_CODES.get(r.alarm, "?")
        if r.alarm == "R" and not self._configured_once:
            self.take_pending_alarm()
            self._on_event("INFO", "pump_power_on_alarm",
                           f"{self.tag()}: power-on alarm R ({meaning}) answered {what}; cleared, {what} re-sent")
        else:
            self._on_event("WARN", "pump_alarm_at_connect",
                           f"{self.tag()}: alarm {r.alarm} ({meaning}) answered {what} while (re)configuring; "
                           f"{what} re-sent, the alarm is reported")
        r = send()
        if r.alarm is not None:
            raise PumpAlarm(r.alarm, f"{self.tag()}: alarm {r.alarm} ({ALARM_CODES.get(r.alarm, '?')}) "
                                     f"answered {what} twice")
        return r

    # -- I/O thread: exchanges ----------------------------------------------------------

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
        self.decoder.reset()
        self._dirty = False

    def _note_reply(self, reply: Reply) -> None:
        self.last_ok_mono = time.monotonic()
        if reply.alarm is not None:
            power_on = reply.alarm == "R" and not self._configured_once
            (log.info if power_on else log.warning)("%s: pump alarm %s: %s%s", self.tag(), reply.alarm,
                                                    ALARM_CODES.get(reply.alarm, "?"),
                                                    " (power-on)" if power_on else "")
            # in safe mode the pump also sends an alarm packet unsolicited (auto-alarm), which does
            # not clear the alarm: a second alarm reply may follow; drain before the next request
            self._dirty = True
            with self._alarm_lock:
                self._pending_alarm = reply.alarm
            self.last_status = "S"
            if reply.alarm == "R" and self._configured_once and not self._needs_config:
                self._needs_config = True  # the pump restarted: configure it again
                self._on_event("WARN", "pump_reset", f"{self.tag()}: alarm R: the pump was reset (power "
                                                     "interrupted) and has stopped; configuring it again")
        else:
            self.last_status = reply.status

    def exchange(self, request: Request, expect: str, attempts: int, log_failures: bool = True, *,
                 tx_safe: bool | None = None, rx_safe: bool | None | str = "mode") -> Reply:
        """Send ``request``, return the first fitting Reply; retry on time-out/corruption/?COM.

        ``tx_safe``: framing of the request (default the mode's); ``rx_safe``: of the reply
        (default the mode's; None accepts either).
        """
        ser = self._ser
        if ser is None:
            raise DeviceDisconnected(f"{self.tag()}: link down")
        tx = self.safe_active if tx_safe is None else tx_safe
        rx = self.safe_active if rx_safe == "mode" else rx_safe
        frame = request.encode(tx)
        what = request.command or "status poll"
        last: DeviceError | None = None
        for attempt in range(1, attempts + 1):
            if self._dirty:
                self._drain()
            ser.reset_input_buffer()
            self.decoder.safe = rx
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
                log.warning("%s: %s attempt %d/%d failed: %s", self.tag(), what, attempt, attempts, last)
        assert last is not None
        if isinstance(last, NE1000ProtocolError):
            raise type(last)(f"{self.tag()}: {what}: corrupt reply after {attempts} attempt(s)", last.data)
        raise last

    def _read_reply(self, expect: str) -> Reply:
        ser = self._ser
        deadline = time.monotonic() + self.timeout_s
        error: NE1000ProtocolError | None = None
        while True:
            data = ser.read(ser.in_waiting or 1)
            items = self.decoder.feed(data) if data else []
            if not data and time.monotonic() >= deadline:
                items = self.decoder.flush()
            for item in items:
                if isinstance(item, Reply):
                    if item.address == self.address and reply_fits(item, expect):
                        return item
                elif not isinstance(item, GarbageBytes):
                    error = item
            if error is not None and self.decoder.pending == 0:
                raise error  # a corrupt reply: retry at once rather than wait
            if time.monotonic() >= deadline:
                if error is not None:
                    raise error
                self.reply_timeouts += 1
                raise DeviceTimeout(f"{self.tag()}: no reply within {self.timeout_s} s")
