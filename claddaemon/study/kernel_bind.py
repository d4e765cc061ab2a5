"""How the compiled lane loops (study/kernel.py, study/kernel_surface.py) call the benchmark metrics
(study/kernel_bench.py): chosen when a loop is compiled, by the type of its bench plan argument.

A loop called with a plan (kernel_bench.bench_plan, a tuple) computes each block's benchmark metrics
(block_bench into BM's rows); called with None (kernel_bench.no_bench: `claddaemon study paper`, every
run without `bench`) it is a separate specialisation compiled without any of the benchmark code, so
that a run that asks for none does not pay its compile time (issue 27: about a third of the paper
kernels' first compile).  loop_scratch is a numba overload (its return type, None or block_bench's
scratch, is chosen on the argument types while the loop is typed; the plain function is the same in
Python); loop_bench's `plan is not None` is pruned by numba when plan is None.
"""

from __future__ import annotations

from claddaemon.study.kernel_bench import bench_scratch, block_bench
from claddaemon.study.kernel_metrics import _metrics_scratch, njit


def loop_scratch(plan, T, keep, want, ms):
    """A loop's kernel_bench.bench_scratch for plan and T ticks (keep: the loop's own metrics follow; want: BM has
    rows); None without a plan.  ms: the loop's _metrics_scratch, or None for a stand-in of none made here."""
    if plan is None:
        return None
    return bench_scratch(plan, T, keep, want, _metrics_scratch(0, plan[5]) if ms is None else ms)


@njit(cache=True, inline="always")
def loop_bench(YB, YTB, UB, nb, b0, BM, plan, bs):
    """kernel_bench.block_bench of a block's lanes into BM when there is a plan and BM has rows; else nothing (with
    plan None the branch is pruned while the loop is compiled: block_bench is not compiled in)."""
    if plan is not None:
        if BM.shape[0] > 0:
            block_bench(YB, YTB, UB, nb, b0, BM, plan, bs)


try:
    from numba import types
    from numba.extending import overload
except ImportError:  # pragma: no cover - without numba the loops are plain Python and call loop_scratch itself
    overload = None

if overload is not None:

    @overload(loop_scratch)
    def _loop_scratch(plan, T, keep, want, ms):  # (an overload: its return type, None or the tuple, by plan's type)
        if isinstance(plan, types.NoneType):
            return lambda plan, T, keep, want, ms: None
        if isinstance(ms, types.NoneType):
            return lambda plan, T, keep, want, ms: bench_scratch(plan, T, keep, want, _metrics_scratch(0, plan[5]))
        return lambda plan, T, keep, want, ms: bench_scratch(plan, T, keep, want, ms)
