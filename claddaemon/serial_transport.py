"""The serial transport: NE-1000 pump + BIS Vista monitor on RS-232 ports (real or virtual).

`claddaemon --transport serial --pump-port /dev/ttyUSB0 --monitor-port /dev/ttyUSB1`
drives real devices; with `--sim` a SerialBed (sim_devices/serial_bed.py) serves the
simulated patient through an NE-1000 emulator and a BIS Vista emulator on
pseudo-terminals, and the same drivers talk to them over real pyserial ports.

What the loop gets:

* :class:`SerialPump` - an NE1000Pump (safe mode, SAF 10 s, driver-owned keep-alive);
* :class:`SerialMonitor` - a BISVistaMonitor (marker from [transport] marker:
  y = BSR/100 or 1 - BIS/100, read from the [transport] monitor_channel trend block); in
  sim the sample time is the bed's time of that sample (the emulator's sample_time side
  channel: a Vista sends no time stamp), for real devices the daemon's clock;
* the SerialBed's clock (sim) or None (real devices).

The two wrappers add link supervision: each tick they compare the driver's link
state with the last one seen and write one event per change
(``pump_disconnected``/``pump_reconnected``, ``monitor_disconnected``/
``monitor_reconnected``) into the running ControlLoop's event stream, and so into the
session record.  A disconnected monitor reports its last sample with status
"disconnected" (the validator flags it at once); a disconnected pump raises
DeviceDisconnected at once (the loop counts a pump fault).

Units: session time min, rates mg/min, wall times s.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from typing import Callable

from claddaemon.devices import DeviceDisconnected, DeviceError, MarkerSample, MarkerSource, Pump, PumpStatus

from .config import Config, ConfigError

log = logging.getLogger("claddaemon.serial")

#: NE-1000 safe-mode time-out n (s): the pump stops with alarm T after n s without a
#: valid packet; the driver polls every n/2 s.  (our choice, see docs/protocols.md)
SAFE_MODE_S = 10
#: extra attempts per pump exchange after a time-out / corrupt reply / ?COM
PUMP_RETRIES = 2
#: request periods (s): the public reader's choices (the request itself has no period field)
VISTA_PERIODS_S = (1, 5, 60, 300)
#: wall s between device open attempts while waiting [transport] wait_s
OPEN_RETRY_S = 0.5

class SessionTime:
    """Session time (min) for the drivers' time stamps: the daemon clock's now(); 0.0 before
    the session clock starts."""

    def __init__(self, clock):
        self.clock = clock

    def __call__(self) -> float:
        try:
            return float(self.clock.now())
        except Exception:  # clock not started yet
            return 0.0


class _LinkWatch:
    """Per-device link bookkeeping; reports lost/restored links to the session's event sink."""

    def __init__(self, device: str, port: str, events=None):
        self.device = device
        self.port = port
        self.sink = events  # callable(level, kind, message, data) or None (log only)
        self.up = True
        self.down_since: float | None = None
        self.losses_seen = 0
        self.events: list[tuple[str, str]] = []  #: (kind, message), also without a sink

    def observe(self, owner, connected: bool, losses: int, detail: str = "") -> None:
        """Compare the link state with the last one seen; emit lost/restored events."""
        lost_between = losses > self.losses_seen
        self.losses_seen = losses
        if self.up and (not connected or lost_between):
            self._emit("WARN", f"{self.device}_disconnected",
                       f"{self.device} link on {self.port} lost{': ' + detail if detail else ''}")
            self.up = False
            self.down_since = time.monotonic()
        if not self.up and connected:
            wall = time.monotonic() - (self.down_since or time.monotonic())
            self._emit("INFO", f"{self.device}_reconnected",
                       f"{self.device} link on {self.port} restored after {wall:.2f} s wall")
            self.up = True
            self.down_since = None

    def _emit(self, level: str, kind: str, message: str) -> None:
        self.events.append((kind, message))
        if self.sink is not None:
            self.sink(level, kind, message, {"device": self.device, "port": self.port})
        else:
            (log.warning if level == "WARN" else log.info)("%s: %s", kind, message)


class SerialPump(Pump):
    """The loop's Pump: an NE1000Pump with link supervision (see module doc)."""

    def __init__(self, driver, events=None):
        self.driver = driver
        self.link = _LinkWatch("pump", driver.port, events)
        self._identity_sent = False

    def _observe(self, detail: str = "") -> None:
        d = self.driver
        self.link.observe(self, d.connected, getattr(d, "link_losses", 0), detail)

    async def _do(self, call):
        if not self._identity_sent:
            self._report_identity()
        self._observe()
        try:
            st = await call()
        except DeviceDisconnected as e:
            self._observe(str(e))
            if self.link.up:  # raised before the driver's state changed: count it as a loss
                self.link.observe(self, False, self.link.losses_seen, str(e))
            raise
        self._observe()
        return st

    async def open(self) -> None:
        await self.driver.open()

    def _report_identity(self) -> None:
        """One event with the pump's VER reply (NE1000Pump.version), at the first command."""
        self._identity_sent = True
        v = getattr(self.driver, "version", None)
        if v is not None and self.link.sink is not None:
            self.link.sink("INFO", "device_identity", f"pump on {self.driver.port}: {v.text}",
                           {"device": "pump", "port": self.driver.port, "model": v.model, "firmware": v.firmware})

    async def close(self) -> None:
        await self.driver.close()

    async def set_rate(self, rate: float) -> PumpStatus:
        return await self._do(lambda: self.driver.set_rate(rate))

    async def stop(self) -> PumpStatus:
        return await self._do(self.driver.stop)

    async def status(self) -> PumpStatus:
        return await self._do(self.driver.status)


class SerialMonitor(MarkerSource):
    """The loop's MarkerSource: a BISVistaMonitor with link supervision (see module doc)."""

    def __init__(self, driver, events=None):
        self.driver = driver
        self.link = _LinkWatch("monitor", driver.port, events)
        self._identity_sent = False

    async def open(self) -> None:
        await self.driver.open()

    async def close(self) -> None:
        await self.driver.close()

    def latest(self) -> MarkerSample | None:
        d = self.driver
        self.link.observe(self, d.connected, d.stats.get("disconnects", 0))
        if not self._identity_sent:
            self._report_identity()
        return d.latest()

    def _report_identity(self) -> None:
        """One event with the monitor's DSC information, once the first sample brought it."""
        info = self.driver.device_info() if hasattr(self.driver, "device_info") else None
        if info is None:
            return
        self._identity_sent = True
        if self.link.sink is not None:
            dsc = info["dsc"]
            self.link.sink("INFO", "device_identity",
                           f"monitor on {self.driver.port}: DSC id {dsc['dsc_id']}, PIC id {dsc['pic_id']}, "
                           f"{dsc['channels']} channel(s), {info['body_bytes']}-byte bodies, "
                           f"{info['channel']} trend block", {"device": "monitor", "port": self.driver.port, **info})

    async def wait_seq(self, seq: int, timeout: float) -> bool:
        return await self.driver.wait_seq(seq, timeout)


def vista_period_s(ty_s: float) -> int:
    """The Vista streaming period (s) to request for a monitor period T_y (s).

    T_y itself if the Vista offers it, else the fastest (1 s): the loop takes the latest
    sample at each tick.
    """
    for p in VISTA_PERIODS_S:
        if abs(ty_s - p) < 1e-9:
            return p
    return 1


async def _open_with_retry(dev, what: str, wait_s: float) -> None:
    """open() until it succeeds or wait_s (wall s) has passed; the last error names the device."""
    deadline = time.monotonic() + wait_s
    attempt = 0
    while True:
        attempt += 1
        try:
            await dev.open()
            return
        except DeviceError as e:
            if time.monotonic() + OPEN_RETRY_S > deadline:
                raise DeviceError(f"{what}: {e} (gave up after {attempt} attempt(s) in {wait_s:g} s)") from e
            log.warning("%s: open attempt %d failed: %s; retrying", what, attempt, e)
            await asyncio.sleep(OPEN_RETRY_S)


async def open_serial(cfg: Config, stack: contextlib.AsyncExitStack, bed=None, clock=None, events=None,
                      u_max: float | None = None):
    """(monitor, pump, sim_clock) over serial ports; sim_clock None for real devices.

    ``u_max`` (mg/min, the session's) picks the pump's pinned rate unit (NE1000Pump).

    With a SimBed (`--sim`) both devices are emulated on ptys (SerialBed) and driven in
    lock-step by the returned clock.  ``clock`` is the daemon's Clock for the drivers'
    time stamps (real devices); ``events(level, kind, message, data)`` receives link
    lost/restored events (the session record).
    Everything opened is closed by ``stack`` (drivers before emulators).
    """
    from adapters.bisvista import BISVistaMonitor
    from adapters.ne1000 import NE1000Pump

    tr = cfg.transport
    if cfg.output.capture:  # before any port opens: every byte of both links is recorded
        from .capture import CaptureError, capturing

        try:
            cap = stack.enter_context(capturing(cfg.output.capture, note="claddaemon session"))
        except CaptureError as e:
            raise ConfigError(str(e)) from None
        log.info("serial transport: capturing both links to %s", cap.path)
    conc = cfg.pump.concentration_mg_ml
    ty_s = cfg.session.Ty_s or cfg.session.Tu_s
    period = vista_period_s(ty_s)
    timeout_s = max(0.05, cfg.pump.timeout_s / (PUMP_RETRIES + 1))
    sim_clock = None
    if bed is not None:
        from sim_devices.serial_bed import SerialBed

        sb = SerialBed(bed, marker=tr.marker, pump_address=tr.pump_address, concentration_mg_ml=conc,
                       seed=cfg.session.seed, wait_s=tr.wait_s)
        sb.start()
        stack.callback(sb.stop)
        for hook in bed.device_hooks:  # run_session(bed_hooks=...): tests' and benchmarks' fault schedules
            hook(sb)
        pump_port, monitor_port = sb.pump_port, sb.monitor_port
        pump_time: Callable[[], float] = lambda: bed.t  # noqa: E731
        mon_time: Callable[[], float] = lambda: bed.t  # noqa: E731 - fallback for an unknown seq
        sample_time = sb.monitor_emu.sample_time  # the simulated sample's own time (no wire field)
        sim_clock = sb.clock
    else:
        if not tr.pump_port or not tr.monitor_port:
            raise ConfigError("transport 'serial' needs [transport] pump_port and monitor_port "
                              "(--pump-port DEV --monitor-port DEV), or --sim for virtual ports")
        if period != round(ty_s):
            log.warning("T_y = %g s is not a Vista period %s: requesting %d s, using the latest sample "
                        "each tick", ty_s, VISTA_PERIODS_S, period)
        pump_port, monitor_port = tr.pump_port, tr.monitor_port
        if clock is None:
            raise ConfigError("transport 'serial' with real devices needs the daemon clock")
        pump_time = mon_time = SessionTime(clock)
        sample_time = None
    try:
        pump_drv = NE1000Pump(pump_port, tr.pump_baud, tr.pump_address, concentration_mg_ml=conc,
                              syringe_diameter_mm=tr.syringe_diameter_mm, safe_mode_s=SAFE_MODE_S,
                              timeout_s=timeout_s, retries=PUMP_RETRIES, clock=pump_time, u_max_mg_min=u_max,
                              events=events)
    except ValueError as e:  # e.g. a u_max no rate unit of the pump can hold
        raise ConfigError(f"NE-1000 pump on {pump_port}: {e}") from None
    mon_drv = BISVistaMonitor(monitor_port, tr.monitor_baud, tr.marker, period, channel=tr.monitor_channel,
                              now_min=mon_time, sample_time=sample_time, open_timeout_s=min(2.0, tr.wait_s))
    pump, monitor = SerialPump(pump_drv, events), SerialMonitor(mon_drv, events)
    try:
        await _open_with_retry(pump_drv, f"NE-1000 pump on {pump_port}", tr.wait_s)
    except DeviceError:
        await pump_drv.close()
        raise
    stack.push_async_callback(pump_drv.close)
    try:
        await _open_with_retry(mon_drv, f"BIS Vista on {monitor_port}", tr.wait_s)
    except DeviceError:
        await mon_drv.close()
        raise
    stack.push_async_callback(mon_drv.close)
    if bed is not None:
        sb.attach(pump=pump_drv, monitor=mon_drv)
    log.info("serial transport: pump %s (%d baud, addr %d, safe mode %d s), monitor %s (%d baud, marker %s, "
             "period %d s)%s", pump_port, tr.pump_baud, tr.pump_address, SAFE_MODE_S, monitor_port,
             tr.monitor_baud, tr.marker, period, " [simulated]" if bed is not None else "")
    return monitor, pump, sim_clock
