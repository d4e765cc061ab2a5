"""Open the zenoh and serial transports for a session."""

from __future__ import annotations

import asyncio
import contextlib
import socket

from .config import Config


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def open_zenoh(cfg: Config, stack: contextlib.AsyncExitStack, bed=None):
    """Daemon side over zenoh.  With a SimBed (`--sim --transport zenoh`) the bed is served in
    this process on a free loopback port; without, connect to `claddaemon-sim` or real devices."""
    from adapters import zenoh_transport as zt

    bed_id = cfg.session.bed
    connect = list(cfg.transport.zenoh_connect)
    if bed is not None:
        import zenoh

        from sim_devices.zenoh_server import BedServer

        ep = f"tcp/127.0.0.1:{_free_port()}"
        srv_session = await asyncio.to_thread(zenoh.open, zt.server_config(listen=[ep]))
        stack.callback(srv_session.close)
        server = BedServer(bed, bed_id, srv_session)
        stack.enter_context(server)
        connect = [ep]
    conf = zt.daemon_config(connect=connect or [zt.DEFAULT_SERVER_ENDPOINT], listen=list(cfg.transport.zenoh_listen))
    # the daemon drives a simulated bed's time (embedded server or claddaemon-sim)
    link = zt.DaemonLink(bed_id, conf, timeout_s=cfg.pump.timeout_s, sim=True, open_timeout_s=cfg.transport.wait_s)
    try:
        await link.open()
    except Exception as e:
        from claddaemon.devices import DeviceError

        raise DeviceError(f"zenoh bed {bed_id!r} at {connect or [zt.DEFAULT_SERVER_ENDPOINT]}: {e}") from e
    stack.push_async_callback(link.close)
    return link.monitor, link.pump, link.clock


async def open_serial(cfg: Config, stack: contextlib.AsyncExitStack, bed=None, clock=None, events=None):
    """Daemon side over serial ports (NE-1000 pump, BIS Vista monitor).  With a SimBed
    (`--sim --transport serial`) both devices are emulated on pseudo-terminals in this
    process; without, the ports [transport] pump_port / monitor_port are opened.
    See claddaemon/serial_transport.py."""
    from .serial_transport import open_serial as _open_serial

    return await _open_serial(cfg, stack, bed, clock=clock, events=events)
