"""study/atomic.py: a writer killed mid-write (no unwinding) leaves its hidden temporary, which remove_orphans
removes once that process has ended; a running writer's is kept.  Real processes, real signals."""

import signal
import subprocess
import sys

from claddaemon.study.atomic import remove_orphans

WRITER = """
import sys, time
from pathlib import Path
from claddaemon.study.atomic import atomic_path
with atomic_path(Path(sys.argv[1]) / sys.argv[2]) as tmp:
    tmp.write_text("half a figure")
    print("writing", flush=True)
    time.sleep(120)
"""


def _writer(out, name):
    p = subprocess.Popen([sys.executable, "-c", WRITER, str(out), name], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline() == "writing\n"
    return p


def test_a_writer_killed_by_sigterm_leaves_a_temporary_that_remove_orphans_removes_and_a_running_ones_stays(tmp_path):
    dead, live = _writer(tmp_path, "fig_x.png"), _writer(tmp_path, "fig_y.png")
    try:
        dead.send_signal(signal.SIGTERM)  # as a cluster worker gets it: the default action, no finally runs
        assert dead.wait(timeout=30) == -signal.SIGTERM
        left = tmp_path / f".fig_x.png.{dead.pid}.tmp"
        running = tmp_path / f".fig_y.png.{live.pid}.tmp"
        (tmp_path / ".notes.tmp").write_text("not one of ours")  # no PID: not atomic_path's name
        assert left.exists() and running.exists()
        assert remove_orphans(tmp_path) == [left]
        assert not left.exists() and running.exists() and (tmp_path / ".notes.tmp").exists()
        assert not (tmp_path / "fig_x.png").exists()  # never a final file from a killed writer
    finally:
        live.kill()
        live.wait(timeout=30)
    assert remove_orphans(tmp_path) == [running]
