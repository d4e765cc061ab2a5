"""The study kernels' first compile (issue 27): a claddaemon command run in this process on a fresh, empty numba
cache, with numba's compile events timed per dispatcher.

Prints the command's wall time, the top-level compiles (each with what it compiled inside) and each dispatcher's
own time (its typing, lowering and LLVM, without the compiles nested in it; LLVM also shown alone), then
`compile_seconds=<sum of the top-level compiles> wall_seconds=<command> share=<compile / wall>`.

    taskset -c 0 python benchmarks/bench_compile.py [paper|benchmark|-- CLADDAEMON-ARGS...]

paper: `claddaemon study paper --no-figures`; benchmark: `claddaemon study benchmark --no-figures` (100 patients,
the paper's model), each into a temporary directory.  The cache is a temporary NUMBA_CACHE_DIR, removed after.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from collections import defaultdict

CACHE = tempfile.mkdtemp(prefix="bench-compile-numba-")
os.environ["NUMBA_CACHE_DIR"] = CACHE  # (before numba is imported: every kernel compiles)

import numba.core.event as ev  # noqa: E402


class _Timer(ev.Listener):
    """Own (exclusive) time per compiled dispatcher and its LLVM part; the top-level compiles."""

    def __init__(self):
        self.stack = []  # [kind, name, t0, time of nested events]
        self.own = defaultdict(float)
        self.llvm = defaultdict(float)
        self.count = defaultdict(int)
        self.top = []

    @staticmethod
    def _name(e):
        if e.kind != "numba:compile":
            return e.kind
        f = e.data["dispatcher"].py_func
        return f"{f.__module__.rsplit('.', 1)[-1]}.{f.__name__}"

    def on_start(self, e):
        self.stack.append([e.kind, self._name(e), time.perf_counter(), 0.0])

    def on_end(self, e):
        kind, name, t0, nested = self.stack.pop()
        dur = time.perf_counter() - t0
        if self.stack:
            self.stack[-1][3] += dur
        owner = name if kind == "numba:compile" else next(
            (s[1] for s in reversed(self.stack) if s[0] == "numba:compile"), None)
        if owner is None:
            return
        self.own[owner] += dur - nested
        if kind == "numba:llvm_lock":
            self.llvm[owner] += dur - nested
        if kind == "numba:compile":
            self.count[name] += 1
            if not any(s[0] == "numba:compile" for s in self.stack):
                self.top.append((name, dur))


def main() -> int:
    args = sys.argv[1:] or ["paper"]
    if args[0] in ("-h", "--help"):  # this script's own usage (claddaemon's is after --)
        print(__doc__)
        shutil.rmtree(CACHE, ignore_errors=True)
        return 0
    out = tempfile.mkdtemp(prefix="bench-compile-out-")
    if args[0] in ("paper", "benchmark"):
        args = ["study", args[0], "--out", out, "--no-figures"]
    elif args[0] == "--":
        args = args[1:]
    t = _Timer()
    for kind in ("numba:compile", "numba:llvm_lock"):
        ev.register(kind, t)
    from claddaemon.cli import main as cli

    t0 = time.perf_counter()
    try:
        rc = cli(args)
    finally:
        wall = time.perf_counter() - t0
        shutil.rmtree(out, ignore_errors=True)
        shutil.rmtree(CACHE, ignore_errors=True)
    comp = sum(d for _, d in t.top)
    print(f"claddaemon {' '.join(args)}: exit {rc}, {wall:.1f} s wall; load {os.getloadavg()[0]:.2f}")
    print("top-level compiles (s, each with the compiles nested in it):")
    for name, d in t.top:
        print(f"  {d:7.2f}  {name}")
    print("own time per dispatcher (s; its LLVM part; compiles):")
    for name, v in sorted(t.own.items(), key=lambda kv: -kv[1]):
        if v >= 0.05:
            print(f"  {v:7.2f}  {t.llvm[name]:6.2f}  {t.count[name]:3d}  {name}")
    print(f"compile_seconds={comp:.1f} wall_seconds={wall:.1f} share={comp / wall:.2f}")
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
