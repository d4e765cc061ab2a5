"""Issue 22's speed target: 10 000 patients x 3 designs (pid, lqg, ilqg) x a 60-min induction-and-maintenance
run in under 2 minutes on one core with the kernel; ns per patient-step.

Runs `run_benchmark` (what `claddaemon study benchmark` runs, without the output files) on a sampled
population with each model's published variability, and prints the simulation's and the metrics' thread
CPU time, the wall time and the load (the machine is shared: run it under `taskset -c 1`).

    taskset -c 1 python benchmarks/bench_benchmark.py [--n 10000] [--model paper|bis] [--repeat 2]
        [--engines numba,numpy] [--metrics fused,numpy] [--setup]

--model paper: Schnider + the paper's PD on the compiled kernel (T_u 5 s, V 1e-6, no profile);
--model bis: Eleveld + Minto + Bouillon BIS, remifentanil 0.25 ug/kg/min, struys2004 (the compiled
surface loops, study/kernel_surface.py, or the numpy engine).
--engines: the engines to run, interleaved within each repeat (numba, numpy, numba, numpy, ...), and the
ratio of their simulation CPU times per repeat (numpy / numba: the kernel's speed-up, measured in the same
run under the same load).
--metrics (numba engine): the benchmark metrics' paths to time, interleaved with a run without them (the
simulation alone) in each repeat: fused (in the compiled loops, study/kernel_bench.py) and numpy (from the
traces, metrics.benchmark_metrics); each one's cost is its run's CPU less the run without metrics, printed as
a share of that run's simulation CPU (issue 27 item 1: at most 30 %).
--setup (numba engine): the run without metrics' CPU outside the compiled loops (cohort models, plant
discretisation, noise streams, controllers: run_benchmark's thread CPU less its simulation's) as a share of
the same run's simulation CPU; with --metrics '' --engines '' only those runs.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

from claddaemon.cohort import load_cohort, sample_cohort, with_variability
from claddaemon.control.design import DEFAULT_DESIGNS, model_basis
from claddaemon.model import ModelSpec
from claddaemon.scenario import Scenario
from claddaemon.session import Timing
from claddaemon.study.benchmark import run_benchmark


def setup(model: str, n: int):
    if model == "paper":
        spec = ModelSpec()
        sc = Scenario(duration_min=60.0, induction_min=0.0, setpoints=((0.0, 0.8),), disturbances=(), name="bench")
        tm = Timing(5.0, None, 1e-6)
    else:
        spec = ModelSpec(pk="eleveld", remi_pk="minto", pd="bis-bouillon")
        sc = Scenario(duration_min=60.0, induction_min=0.0, setpoints=((0.0, 50.0),), disturbances=(), name="bench",
                      marker="bis", disturbance_profile="struys2004", remifentanil=((0.0, 0.25),))
        tm = Timing(5.0, None, 1e-2)
    pats = sample_cohort(load_cohort(), n, seed=0, prefix="b")
    pats = [p.with_model(spec) for p in with_variability(pats, spec, "published", seed=0)]
    return pats, sc, tm, model_basis(spec, sc, noise_model=sc.noise_model)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=10000)
    ap.add_argument("--model", choices=["paper", "bis"], default="paper")
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--engines", default="numba", help="comma-separated: numba, numpy (interleaved)")
    ap.add_argument("--metrics", default="fused,numpy", help="numba engine: comma-separated fused, numpy ('': off)")
    ap.add_argument("--setup", action="store_true", help="numba engine: also the set-up's share (the run without "
                    "the metrics, less its simulation) per round")
    a = ap.parse_args(argv)
    engines = [e for e in a.engines.split(",") if e]  # ('': only the --metrics runs)
    pats, sc, tm, basis = setup(a.model, a.n)
    designs = [DEFAULT_DESIGNS[k] for k in ("pid", "lqg", "ilqg")]
    paths = [m for m in a.metrics.split(",") if m] if "numba" in engines or not engines else []
    if "numba" in engines or paths or a.setup:  # compile or load the kernels outside the timing
        run_benchmark(pats[:3], designs, sc, tm, basis=basis, keep=1, engine="numba")
    runs: dict[str, list] = {}
    for r in range(a.repeat):
        sims = {}
        for eng in engines:
            _one(r, a, pats, designs, sc, tm, basis, eng, sims)
        if len(sims) == 2:
            print(f"[{r}] numpy / numba simulation CPU: {sims['numpy'] / sims['numba']:.2f}x")
        if paths or a.setup:
            _shares(r, a, pats, designs, sc, tm, basis, paths, runs)
    if paths or a.setup:
        _summary(a, runs)
    return 0


def _shares(r, a, pats, designs, sc, tm, basis, paths, runs) -> None:
    """One round of the benchmark metrics' runs on the kernel (none, then each path), each's (run CPU, simulation
    CPU) appended to runs[path]; printed with the round's share: run CPU less the run without them, over its
    simulation."""
    for path in ["none", *paths]:
        load0 = os.getloadavg()[0]
        res = run_benchmark(pats, designs, sc, tm, basis=basis, keep=200, engine="numba",
                            bench_metrics={"fused": "auto"}.get(path, path))
        runs.setdefault(path, []).append((res.cpu_seconds, res.sim_cpu_seconds))
        if path == "none":
            if a.setup:
                setup = res.cpu_seconds - res.sim_cpu_seconds
                print(f"[{r}] {a.model} set-up outside the compiled loops: {setup:.3f} s CPU = "
                      f"{100 * setup / res.sim_cpu_seconds:.0f} % of the simulation ({res.sim_cpu_seconds:.3f} s CPU, "
                      f"the same run); load {load0:.1f} -> {os.getloadavg()[0]:.1f}", flush=True)
            continue
        base, sim0 = runs["none"][-1]
        cost = res.cpu_seconds - base
        print(f"[{r}] {a.model} benchmark metrics {path}: {cost:.3f} s CPU = {100 * cost / sim0:.0f} % of the simulation "
              f"({sim0:.3f} s; run without metrics {base:.3f} s, with {res.cpu_seconds:.3f} s, its simulation "
              f"{res.sim_cpu_seconds:.3f} s); load {load0:.1f} -> {os.getloadavg()[0]:.1f}", flush=True)


def _summary(a, runs) -> None:
    """The shares from the minima over the rounds (the least disturbed run of each kind)."""
    base = min(c for c, _ in runs["none"])
    sim0 = min(s for _, s in runs["none"])
    if a.setup:
        setup = min(c - s for c, s in runs["none"])
        print(f"{a.model}, min over {len(runs['none'])} rounds: set-up {setup:.3f} s CPU = {100 * setup / sim0:.0f} % of "
              f"the simulation ({sim0:.3f} s CPU)", flush=True)
    for path, v in runs.items():
        if path == "none":
            continue
        cost = min(c for c, _ in v) - base
        ksim = min(s for _, s in v)
        print(f"{a.model}, min over {len(v)} rounds: benchmark metrics {path} {cost:.3f} s CPU = {100 * cost / sim0:.0f} % "
              f"of the simulation ({sim0:.3f} s CPU)" + (f"; in the kernel's time alone {ksim - sim0:.3f} s = "
                                                        f"{100 * (ksim - sim0) / sim0:.0f} %" if path == "fused" else ""),
              flush=True)


def _one(r, a, pats, designs, sc, tm, basis, eng, sims) -> None:
    """One timed run_benchmark on engine eng; its simulation CPU time into sims[eng]."""
    load0 = os.getloadavg()[0]
    t0, c0 = time.perf_counter(), time.process_time()
    res = run_benchmark(pats, designs, sc, tm, basis=basis, keep=200, engine=eng)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    steps = res.patient_steps
    sims[eng] = res.sim_cpu_seconds
    print(f"[{r}] {a.model}, {len(designs)} designs x {a.n} patients x {sc.duration_min:g} min = {steps / 1e6:.1f} M "
          f"patient-steps, engine {res.engine}: simulation {res.sim_cpu_seconds:.2f} s CPU "
          f"({1e9 * res.sim_cpu_seconds / steps:.0f} ns CPU per patient-step), {res.sim_seconds:.1f} s wall; "
          f"with the metrics {res.cpu_seconds:.2f} s CPU ({1e9 * res.cpu_seconds / steps:.0f} ns), "
          f"{res.wall_seconds:.1f} s wall; process {cpu:.1f} s CPU, {wall:.1f} s wall; "
          f"max RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6:.2f} GB; "
          f"load {load0:.1f} -> {os.getloadavg()[0]:.1f}; target 120 s: {'met' if wall < 120 else 'NOT met'}",
          flush=True)


if __name__ == "__main__":
    sys.exit(main())
