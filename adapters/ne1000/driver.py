"""NE-1000 driver: :class:`NE1000Pump`, an asyncio :class:`claddaemon.devices.Pump`
whose serial I/O runs in one dedicated worker thread (codec in .codec)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import queue
import select
import threading
import time
from typing import Callable, Iterable

from claddaemon.devices import DeviceDisconnected, DeviceError, DeviceTimeout, Pump, PumpAlarm, PumpStatus

from .codec import (
    ALARM_CODES,
    Dispensed,
    EXPECT_ACK,
    EXPECT_DIR,
    EXPECT_DIS,
    EXPECT_NUMBER,
    EXPECT_RATE,
    EXPECT_VER,
    GarbageBytes,
    MOVING,
    NE1000ProtocolError,
    PumpCommError,
    PumpCommandError,
    PumpOutOfRange,
    RATE_UNITS,
    RateMismatch,
    RateSetting,
    Reply,
    ReplyDecoder,
    Request,
    SAFE_RANGE_S,
    Version,
    format_diameter,
    ml_min_to_mg_min,
    parse_dis,
    parse_number,
    parse_rate,
    parse_ver,
    quantise_rate,
    raise_for_reply,
    rate_setting_for_mg_min,
    rates_match,
    reply_fits,
)

log = logging.getLogger("claddaemon.adapters.ne1000")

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

        from claddaemon.serial_port import open_port  # the shared port layer (--capture hooks here)

        self._close_port()
        try:
            ser = open_port(self.port, self.baud, device="pump", timeout=0.02,
                            write_timeout=max(1.0, self.timeout_s), exclusive=None)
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
                    if item.address == self.address and reply_fits(item, expect):
                        return item
                elif not isinstance(item, GarbageBytes):
                    error = item
            if error is not None and self._decoder.pending == 0:
                raise error  # a corrupt reply: retry at once rather than wait
            if time.monotonic() >= deadline:
                if error is not None:
                    raise error
                raise DeviceTimeout(f"{self._tag()}: no reply within {self.timeout_s} s")
