"""Study outputs written atomically: under a temporary name in the same directory, then renamed.

A study stopped while it writes (SIGTERM, Ctrl-C, a full disk, an error) leaves every output either
complete under its final name or absent, never a truncated file under the final name; under
`sigterm_exits()` a SIGTERM unwinds like an error, so the temporary is removed too.  A writer that
cannot unwind (SIGKILL; a cluster worker killed by a SIGTERM to its process group, or by its nanny
when the cluster closes mid-draw) leaves a hidden `.NAME.PID.tmp`: `remove_orphans` removes those
of ended processes, and the study CLI calls it on --out once its cluster is closed.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import threading
from pathlib import Path
from typing import Iterator


@contextlib.contextmanager
def atomic_path(path: Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success it is renamed to `path` (os.replace), on error removed."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


_TEMPORARY = re.compile(r"\.(.+)\.(\d+)\.tmp")  # atomic_path's name: .NAME.PID.tmp


def remove_orphans(directory: Path) -> list[Path]:
    """Remove atomic_path's temporaries in `directory` whose writing process has ended (PID not running); the
    paths removed.  A running writer's temporary is kept (its own rename or unlink follows)."""
    removed = []
    for p in sorted(Path(directory).glob(".*.tmp")):
        m = _TEMPORARY.fullmatch(p.name)
        if m and not _running(int(m.group(2))):
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
                removed.append(p)
    return removed


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # no signal sent: only whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def write_text(path: Path, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


SIGTERM_EXIT = 128 + signal.SIGTERM  # 143: the shell's code for "terminated"


@contextlib.contextmanager
def sigterm_exits() -> Iterator[None]:
    """Within the block, SIGTERM raises SystemExit(143) in the main thread, so every `finally` (the
    temporaries of atomic_path, a dask cluster) runs before the process ends. Elsewhere a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def _exit(signum, frame):
        raise SystemExit(SIGTERM_EXIT)

    old = signal.signal(signal.SIGTERM, _exit)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)
