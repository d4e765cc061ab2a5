"""Components by name: a third-party package adds a controller kind and a pump without touching the project.

The package is written under tmp_path with a .dist-info (METADATA + entry_points.txt), the way pip
installs one, and put on sys.path; claddaemon finds it through importlib.metadata like its own
built-in kinds (pyproject.toml's entry points).
"""

import asyncio
import importlib.metadata
import json
import subprocess
import sys
import textwrap

import pytest

from claddaemon import registry
from claddaemon.app import run_session
from claddaemon.config import Config, ConfigError
from claddaemon.control.design import ControllerDesign, controller_kinds
from claddaemon.model import NOMINAL
from claddaemon.scenario import PAPER
from claddaemon.study.runner import run_study

PLUGIN = '''
"""A third party's claddaemon components: a proportional controller and a pump that counts commands."""
import dataclasses

import numpy as np

from claddaemon.control.base import Controller
from claddaemon.control.kinds import ControllerKind


@dataclasses.dataclass(frozen=True)
class PParams:
    Kp: float = 200.0

    def __post_init__(self):
        if not self.Kp > 0:
            raise ValueError(f"Kp must be > 0, got {self.Kp!r}")


class PController(Controller):
    """u_c = u_o + Kp (y_sp - y): no integrator, no state but the last output."""

    kind = "pctl"

    def __init__(self, Kp, u_o, u_max):
        super().__init__(u_max)
        self.Kp = np.asarray(Kp, dtype=float)
        self.u_o = u_o

    def update(self, y, y_sp, fresh=True):
        self.e = y_sp - np.asarray(y, dtype=float)
        self.u_c = self.u_o + self.Kp * self.e
        return self.u_c

    def propagate(self, u, dt, integrate=True):
        pass


def build(params, Tu, Ty, V, u_max, basis, estimator):
    return PController([p.Kp for p in params], basis.model.u_o, u_max)


PCTL = ControllerKind("pctl", PParams, build, lambda p: f"pctl Kp={p.Kp:g}", cli_fields=("Kp",),
                      config_keys=(), help="proportional only (a plug-in)")

COMMANDS = []


class CountingPump:
    """Wraps the simulated bed's pump and counts the commands."""

    def __init__(self, inner):
        self.inner = inner

    async def open(self):
        return None

    async def close(self):
        return None

    async def set_rate(self, rate):
        COMMANDS.append(rate)
        return await self.inner.set_rate(rate)

    async def stop(self):
        return await self.inner.stop()

    async def status(self):
        return await self.inner.status()


def counting_pump(cfg, eb):
    return CountingPump(eb.pump)
'''

ENTRY_POINTS = """\
[claddaemon.controllers]
pctl = claddaemon_testplugin:PCTL

[claddaemon.pumps]
counting = claddaemon_testplugin:counting_pump
"""


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """claddaemon_testplugin 'installed' in tmp_path (module + dist-info), on sys.path for this test."""
    (tmp_path / "claddaemon_testplugin.py").write_text(PLUGIN)
    di = tmp_path / "claddaemon_testplugin-0.1.dist-info"
    di.mkdir()
    (di / "METADATA").write_text("Metadata-Version: 2.1\nName: claddaemon-testplugin\nVersion: 0.1\n")
    (di / "entry_points.txt").write_text(ENTRY_POINTS)
    monkeypatch.syspath_prepend(str(tmp_path))
    registry.refresh()
    yield tmp_path
    monkeypatch.undo()
    sys.modules.pop("claddaemon_testplugin", None)
    registry.refresh()


def _cfg(controller, **transport):
    cfg = Config()
    for k, v in (("controller", controller), ("speed", "max"), ("duration_min", 60.0)):
        cfg.set("session", k, v)
    for k, v in transport.items():
        cfg.set("transport", k, v)
    return cfg


def test_the_built_in_kinds_are_registered_like_a_third_partys():
    assert controller_kinds()[:3] == ("pid", "lqg", "ilqg")
    eps = {ep.name: ep.value for d in importlib.metadata.distributions() for ep in d.entry_points
           if ep.group == "claddaemon.controllers"}
    assert eps["pid"] == "claddaemon.control.kinds:PID"  # declared in pyproject.toml, like a plug-in's
    assert {"embedded", "zenoh", "serial"} <= set(registry.TRANSPORTS.names())
    assert {"record", "telemetry", "status"} <= set(registry.SINKS.names())


def test_unknown_kinds_are_clear_errors():
    with pytest.raises(ConfigError, match="controller = 'mpc'; allowed: pid, lqg, ilqg"):
        Config().set("session", "controller", "mpc")
    with pytest.raises(ValueError, match="unknown controller kind 'mpc'; registered: ilqg, lqg, pid"):
        ControllerDesign("mpc")
    with pytest.raises(ConfigError, match="pump = 'counting'; allowed: sim"):
        Config().set("transport", "pump", "counting")
    cfg = Config()
    cfg.output.sinks = ["record", "nope"]
    with pytest.raises(ConfigError, match=r"\[output\] sinks: unknown tick sink 'nope'; registered: "):
        asyncio.run(run_session(cfg, sim=True, quiet=True))


def test_a_missing_package_metadata_is_named():
    r = registry.Registry("claddaemon.nothing_here", "widget")
    with pytest.raises(registry.RegistryError, match="no widget registered .* install it"):
        r.get("x")


def test_a_plugin_controller_and_pump_run_a_session_and_a_study(plugin):
    import claddaemon_testplugin as tp

    assert "pctl" in controller_kinds()
    tp.COMMANDS.clear()
    code, s = asyncio.run(run_session(_cfg("pctl", pump="counting"), sim=True, quiet=True))
    assert code == 0 and s["controller"] == "pctl" and s["design"] == "pctl Kp=200"
    assert s["ticks"] == 720 and len(tp.COMMANDS) == 720  # every tick's rate went through the plug-in pump
    assert s["inacc"] < 10.0 and s["dose_mg"] > 0  # a proportional law holds the nominal patient near y_sp

    designs = [ControllerDesign("pid"), ControllerDesign("pctl", 100.0)]
    res = run_study([NOMINAL], designs, [5.0], [1e-6], PAPER.replace(duration_min=60.0), traces=False)
    rows = res.session_rows()
    assert [r["controller"] for r in rows] == ["pid", "pctl"]
    assert all(r["inacc"] == r["inacc"] for r in rows)  # finite metrics for both kinds

    # the CLI spells it like the built-in ones: the study grid and the daemon
    env_path = f"{plugin}"
    bad = subprocess.run([sys.executable, "-m", "claddaemon.cli", "study", "run", "--out", str(plugin / "o"),
                          "--design", "pctl:-1"], capture_output=True, text=True, timeout=60,
                         env={**__import__("os").environ, "PYTHONPATH": env_path})
    assert bad.returncode == 2 and "Kp must be > 0" in bad.stderr and "pctl:KP" in bad.stderr
    out = plugin / "s.json"
    r = subprocess.run([sys.executable, "-m", "claddaemon.cli", "--sim", "--controller", "pctl", "--speed", "max",
                        "--duration", "20", "-q", "--summary-json", str(out)], capture_output=True, text=True,
                       timeout=120, env={**__import__("os").environ, "PYTHONPATH": env_path})
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["design"] == "pctl Kp=200"


def test_a_stale_egg_info_first_on_sys_path_does_not_hide_the_built_ins(tmp_path, monkeypatch):
    """A source checkout's old claddaemon.egg-info (no entry points) ahead of the installed package."""
    egg = tmp_path / "claddaemon.egg-info"
    egg.mkdir()
    (egg / "PKG-INFO").write_text("Metadata-Version: 2.1\nName: claddaemon\nVersion: 0.0.1\n")
    (egg / "entry_points.txt").write_text("[console_scripts]\ncladdaemon = claddaemon.cli:main\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    registry.refresh()
    try:
        assert importlib.metadata.distribution("claddaemon").version == "0.0.1"  # the stale one is found first
        assert controller_kinds()[:3] == ("pid", "lqg", "ilqg")
        assert "embedded" in registry.TRANSPORTS.names()
    finally:
        monkeypatch.undo()
        registry.refresh()
