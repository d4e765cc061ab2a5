"""The shape of the tree: dependencies point inward (docs/architecture.md).

Walks every import (also those inside functions) of claddaemon/, adapters/ and sim_devices/ with
ast and fails on an arrow that points outward:

* the core (model, control, safety, loop, study, metrics, noise, session, scenario, cohort, devices,
  build, config, registry, sinks) imports neither adapters/ nor sim_devices/ nor the edge modules
  (the assembly claddaemon.app, the built-in transports, the operator and bench tools, cli);
* only the assembly and the built-in transports (reached by entry points) know concrete devices;
  the operator / bench tools (ctl, ctl_server, bringup) talk to devices through adapters/ only;
* adapters/ and sim_devices/ import neither the assembly nor each other's side (a device never
  depends on the daemon that drives it; adapters never on the simulator).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CORE = {"model", "control", "safety", "loop", "study", "metrics", "noise", "session", "scenario", "cohort",
        "devices", "build", "config", "registry", "sinks", "data", "__init__"}
ASSEMBLY = {"app", "transports", "serial_transport"}  # the session's assembly and the built-in transports
TOOLS = {"ctl", "ctl_server", "bringup"}  # operator and bench tools: devices through adapters/ only
EDGE = ASSEMBLY | TOOLS | {"cli"}


def _modules():
    for pkg in ("claddaemon", "adapters", "sim_devices"):
        for p in sorted((ROOT / pkg).rglob("*.py")):
            rel = p.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            is_pkg = parts[-1] == "__init__"
            if is_pkg:
                parts = parts[:-1]
            yield ".".join(parts), is_pkg, p


def _imports(name: str, is_pkg: bool, path: Path) -> set[str]:
    """Absolute names of everything the module imports, anywhere in it."""
    out: set[str] = set()
    package = name if is_pkg else name.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)  # `from . import x` names a module
    return out


def _layer(mod: str) -> tuple[str, str]:
    """(top package, first sub-part) of a module name: ("claddaemon", "loop")."""
    parts = mod.split(".")
    return parts[0], parts[1] if len(parts) > 1 else "__init__"


def _arrows():
    known = {"claddaemon", "adapters", "sim_devices"}
    for name, is_pkg, path in _modules():
        for imp in _imports(name, is_pkg, path):
            top, sub = _layer(imp)
            if top in known:
                yield name, imp, _layer(name), (top, sub)


def test_the_walk_sees_the_tree():
    arrows = list(_arrows())
    assert len({a[0] for a in arrows}) > 40  # it found the modules
    assert ("claddaemon.app", "sim_devices.bed") in {(a, b) for a, b, *_ in arrows}  # and imports inside functions


def test_dependencies_point_inward():
    bad = []
    for src, dst, (stop, ssub), (dtop, dsub) in _arrows():
        if stop == "claddaemon" and ssub in CORE:
            if dtop in ("adapters", "sim_devices") or (dtop == "claddaemon" and dsub in EDGE):
                bad.append(f"core {src} -> {dst}")
        if stop == "claddaemon" and ssub not in ASSEMBLY and dtop == "sim_devices":
            bad.append(f"{src} -> {dst}: only the assembly (app) and the built-in transports know simulated devices")
        if stop == "claddaemon" and ssub not in CORE | EDGE:
            if dtop in ("adapters", "sim_devices"):
                bad.append(f"{src} -> {dst}: outside the assembly and tools")
        if stop in ("adapters", "sim_devices") and dtop == "claddaemon" and dsub in EDGE:
            bad.append(f"device side {src} -> {dst}")
        if stop == "adapters" and dtop == "sim_devices":
            bad.append(f"adapter {src} -> simulator {dst}")
    assert not bad, "\n".join(sorted(bad))


def test_the_loop_does_not_import_the_study():
    """Metrics live where both the study and the daemon use them (claddaemon.metrics)."""
    bad = [(s, d) for s, d, (_, ss), (dt, ds) in _arrows() if ss == "loop" and dt == "claddaemon" and ds == "study"]
    assert not bad


def test_the_simulators_noise_variance_is_not_controller_design_code():
    bad = [(s, d) for s, d, *_ in _arrows()
           if (s.startswith("sim_devices") or s.startswith("claddaemon.study")) and d.startswith("claddaemon.control.lqg_design")]
    assert not bad


def test_the_operator_command_kinds_have_one_definition():
    """The supervisor's COMMANDS is the list; [sim] commands, the ctl server and the ctl CLI spellings follow it."""
    from claddaemon import config, ctl, ctl_server
    from claddaemon.safety import COMMANDS

    assert config.COMMAND_KINDS is COMMANDS
    assert ctl_server.QUERIES == COMMANDS + ("status",)
    assert set(ctl.KINDS.values()) == set(COMMANDS) | {"status"}
    bad = [p.relative_to(ROOT) for p in (ROOT / "claddaemon").rglob("*.py")
           if p.name != "supervisor.py" and '("set_point", "mode", "manual_rate", "ack_alarm")' in p.read_text()]
    assert not bad, bad
