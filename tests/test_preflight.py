"""Before the first tick: every value and output path that cannot work is refused (exit 2, the key named);
a session ends once (never resumed or restarted by re-running the command); overruns are not a success."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from claddaemon.cli import main
from claddaemon.record import SessionRecord

FAST = ["--sim", "-q", "--speed", "max", "--duration", "10"]


def _toml(tmp_path, text):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return ["--config", str(p)]


CASES = {
    "seed 1e20": (lambda tp: _toml(tp, "[session]\nseed = 1e20\n"), "seed"),
    "bed a/b": (lambda tp: ["--bed", "a/b"], "bed"),
    "fault t_start abc": (lambda tp: _toml(tp, '[[sim.faults]]\nkind = "dropout"\nt_start = "abc"\n'), "t_start"),
    "command t abc": (lambda tp: _toml(tp, '[[sim.commands]]\nt = "abc"\nkind = "mode"\nvalue = "stop"\n'), "t ="),
    "duration_min 1e12": (lambda tp: _toml(tp, "[session]\nduration_min = 1e12\n"), "duration_min"),
    "--duration 1e9": (lambda tp: ["--duration", "1e9"], "duration_min"),
    "--speed 1e9": (lambda tp: ["--speed", "1e9"], "speed"),
    "summary in a missing directory": (lambda tp: ["--summary-json", str(tp / "no" / "s.json")], "summary_json"),
    "summary under a file": (lambda tp: (tp / "f").write_text("") or ["--summary-json", str(tp / "f" / "s.json")],
                             "summary_json"),
    "summary is a directory": (lambda tp: ["--summary-json", str(tp)], "summary_json"),
    "rerun save into a missing directory": (lambda tp: ["--rerun", "save", str(tp / "no" / "x.rrd")], "rerun_target"),
    "rerun connect to a non-URL": (lambda tp: ["--rerun", "connect", "http://x"], "rerun_target"),
    "record in a missing directory": (lambda tp: ["--record", str(tp / "no" / "r.db")], "record"),
    "record is a directory": (lambda tp: ["--record", str(tp)], "record"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_values_and_paths_that_cannot_work_are_refused_before_the_first_tick(case, tmp_path, capsys):
    args, key = CASES[case]
    argv = FAST + args(tmp_path)
    if "--duration" in args(tmp_path):
        argv = ["--sim", "-q", "--speed", "max"] + args(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert key in err and "Traceback" not in err, err
    assert not list(tmp_path.glob("**/*.probe")) and not (tmp_path / "no").exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only directory")
def test_unwritable_summary_and_rerun_directory_refused(tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        assert main(FAST + ["--summary-json", str(ro / "s.json")]) == 2
        assert "summary_json" in capsys.readouterr().err
        assert main(FAST + ["--rerun", "save", str(ro / "x.rrd")]) == 2
        assert "rerun_target" in capsys.readouterr().err
    finally:
        ro.chmod(0o700)


def test_a_speed_the_loop_cannot_hold_is_overruns_and_a_non_zero_exit(tmp_path):
    out = tmp_path / "s.json"
    code = main(["--sim", "-q", "--speed", "20000", "--duration", "30", "--summary-json", str(out)])
    s = json.loads(out.read_text())
    assert code == 5
    assert s["overruns"] > 0 and s["ticks"] < 360 and s["stopped_by"] == "completed"
    assert 0 < s["achieved_speed"] < 20000


def _run(args, **kw):
    return subprocess.run([sys.executable, "-m", "claddaemon.cli", *args], capture_output=True, text=True,
                          timeout=120, **kw)


def _wait_ticks(db, n, p, timeout=60.0):
    t0 = time.time()
    while time.time() - t0 < timeout and p.poll() is None:
        try:
            with SessionRecord(db, readonly=True) as r:
                s = r.sessions()
                if s and s[-1].n_ticks >= n:
                    return
        except Exception:  # noqa: BLE001 - not created yet
            pass
        time.sleep(0.05)
    raise AssertionError("the session did not reach the tick at which the test stops it")


def _sessions(db):
    with SessionRecord(db, readonly=True) as r:
        return [(s.status, s.n_ticks, r.ticks(s.id)[0]["mode"] if s.n_ticks else None) for s in r.sessions()]


def test_a_session_ends_once(tmp_path):
    db = tmp_path / "r.db"
    args = ["--sim", "-q", "--speed", "max", "--duration", "600", "--record", str(db)]
    # SIGTERM: the session ends (exit 4) ...
    p = subprocess.Popen([sys.executable, "-m", "claddaemon.cli", *args], stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True)
    _wait_ticks(db, 300, p)
    p.send_signal(signal.SIGTERM)
    assert p.wait(30) == 4
    assert _sessions(db) == [("aborted", _sessions(db)[0][1], "induction")]
    # ... and re-running the same command neither resumes nor restarts it (no second induction)
    r = _run(args)
    assert r.returncode == 2 and "ended" in r.stderr and "--new-session" in r.stderr, r.stderr
    assert len(_sessions(db)) == 1
    # a new session needs --new-session
    short = ["--sim", "-q", "--speed", "max", "--duration", "10", "--record", str(db)]
    r = _run(short + ["--new-session"])
    assert r.returncode == 0, r.stderr
    assert [s[0] for s in _sessions(db)] == ["aborted", "completed"]
    # a completed session is not re-run either
    r = _run(short)
    assert r.returncode == 2 and "completed" in r.stderr
    assert len(_sessions(db)) == 2


def test_an_interrupted_session_resumes_and_new_session_does_not_abandon_it(tmp_path):
    db = tmp_path / "r.db"
    args = ["--sim", "-q", "--speed", "max", "--duration", "600", "--record", str(db)]
    p = subprocess.Popen([sys.executable, "-m", "claddaemon.cli", *args], stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    _wait_ticks(db, 200, p)
    p.kill()
    p.wait(10)
    r = _run(args + ["--new-session"])
    assert r.returncode == 2 and "interrupted" in r.stderr
    [(status, n, _)] = _sessions(db)
    assert status == "running"
    r = _run(args)
    assert r.returncode == 0, r.stderr
    assert _sessions(db) == [("completed", 7200, "induction")]


def test_systemd_unit_restarts_only_what_resumes():
    from pathlib import Path

    from claddaemon import app

    unit = (Path(__file__).resolve().parents[1] / "deploy" / "claddaemon@.service").read_text()
    keys = dict(line.split("=", 1) for line in unit.splitlines() if "=" in line and not line.startswith("#"))
    prevent = {int(c) for c in keys["RestartPreventExitStatus"].split()}
    ended = {app.EXIT_CONFIG, app.EXIT_INTERRUPTED, app.EXIT_OVERRUN, app.EXIT_SUMMARY}
    assert keys["Restart"] == "on-failure" and prevent == ended and app.EXIT_DEVICE not in prevent
    assert keys["UMask"] == "0077"


def test_default_limits_stop_a_fake_marker_driving_the_pump_to_u_max(tmp_path):
    """A plausible but wrong marker (reads 0.6 too light from t = 30 min): the loop drives the pump to
    u_max; the default limits cap it within 5 min with an alarm and the rolling-hour limit then stops it."""
    from claddaemon.safety.config import DEFAULT_HOUR_UMAX_MIN, DEFAULT_MAX_MIN_AT_UMAX

    db = tmp_path / "r.db"
    cfg = _toml(tmp_path, '[[sim.faults]]\nkind = "bias"\nt_start = 30.0\nvalue = -0.6\n')
    assert main(["--sim", "-q", "--speed", "max", "--duration", "150", "--record", str(db)] + cfg) == 0
    with SessionRecord(db, readonly=True) as r:
        [s] = r.sessions()
        a = r.tick_arrays(s.id)
        alarms = r.alarms(s.id)
    u_max = float(np.max(a["u"]))
    first = {}
    for e in alarms:
        first.setdefault(e["kind"], e["t_min"])
    at = a["t_min"][np.flatnonzero(a["u"] >= u_max * (1 - 1e-9))]
    assert at.size and at[0] >= 30.0  # the attack drove it to u_max
    assert first["alarm_umax_time_limit"] <= at[0] + DEFAULT_MAX_MIN_AT_UMAX + 1.0  # (a tick below u_max restarts the count)
    assert first["alarm_dose_hour_limit"] <= 30.0 + 60.0
    hour = np.convolve(a["u"] * 5 / 60, np.ones(720))[: len(a["u"])]
    assert hour.max() <= DEFAULT_HOUR_UMAX_MIN * u_max * (1 + 1e-9)
    assert a["u"][-1] < 0.5 * u_max  # held down to what the hour allows
