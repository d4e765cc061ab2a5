"""Paper study simulation (20 rows x 45 patients x 600 min): the numba kernel and the numpy
reference engine side by side in one run, and single 45-patient configurations.

Simulation time only (no metrics, no noise generation; the kernel's fused metrics switched off): wall and thread CPU time of the engines
(the CPU figure is the robust one on a shared machine).
Prints one line per engine and configuration, then
`study_sim_seconds_<engine>=<s> ... ns_per_patient_step=<ns>`.
Run: python benchmarks/bench_study.py [--repeat N] [--engines numba,numpy]
Pin to one core for the one-core figure: taskset -c 0 python benchmarks/bench_study.py
"""

import argparse
import time

from claddaemon.cohort import load_cohort
from claddaemon.control.design import PAPER_DESIGNS
from claddaemon.model import NOMINAL
from claddaemon.scenario import PAPER
from claddaemon.session import Timing
from claddaemon.study import kernel
from claddaemon.study.engine import Lane, run_lanes


class _Sim:
    def __init__(self, groups):
        self.sim_seconds = sum(g.sim_seconds for g in groups)
        self.sim_cpu_seconds = sum(g.sim_cpu_seconds for g in groups)
        self.patient_steps = sum(g.patient_steps for g in groups)


def sim_only(pats, eng):
    """The paper grid per T_u, simulation only (the kernel's fused metrics off; the numpy engine's
    metrics are outside its timed loop anyway)."""
    groups = []
    for Tu in (5.0, 10.0):
        lanes = [Lane(p, d, V) for d in PAPER_DESIGNS for V in (1e-6, 1e-4) for p in pats]
        groups.append(run_lanes(lanes, PAPER, Timing(Tu, None, 1e-6), 0, traces=False, engine=eng,
                                metrics=eng == "numpy"))
    return _Sim(groups)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3, help="runs; the best is reported")
    ap.add_argument("--engines", default="numba,numpy")
    a = ap.parse_args()
    pats = [NOMINAL] + load_cohort()
    engines = a.engines.split(",")
    if "numba" in engines:  # compile (or load the cache) first, and say how long it took
        t0 = time.perf_counter()
        run_lanes([Lane(NOMINAL, d, 1e-6) for d in PAPER_DESIGNS[:2]], PAPER.replace(duration_min=10.0), Timing(),
                  engine="numba")
        print(f"numba warm-up {time.perf_counter() - t0:.2f} s; {kernel.compile_report()}")
    best = {}
    for i in range(a.repeat):
        for eng in engines:  # interleaved, so that load on the machine hits both alike
            res = sim_only(pats, eng)
            print(f"run {i} {eng}: paper study simulation {res.sim_seconds:.3f} s wall, {res.sim_cpu_seconds:.3f} s CPU")
            if eng not in best or res.sim_seconds < best[eng].sim_seconds:
                best[eng] = res
    for eng, res in best.items():
        ns = 1e9 * res.sim_seconds / res.patient_steps
        print(f"study_sim_seconds_{eng}={res.sim_seconds:.3f} cpu={res.sim_cpu_seconds:.3f} "
              f"patient_steps={res.patient_steps} ns_per_patient_step={ns:.1f}")
    # single configurations of 45 patients (one design, one V), T_u = 5 s
    for d in PAPER_DESIGNS:
        line = []
        for eng in engines:
            rs = [run_lanes([Lane(p, d, 1e-4) for p in pats], PAPER, Timing(5.0, None, 1e-4), 0, traces=False,
                            engine=eng, metrics=eng == "numpy") for _ in range(a.repeat)]
            t, c = min(r.sim_seconds for r in rs), min(r.sim_cpu_seconds for r in rs)
            line.append(f"{eng} {1e9 * t / (len(pats) * 7200):.1f} wall / {1e9 * c / (len(pats) * 7200):.1f} CPU")
        print(f"single config {d.label:<22} 45 patients, T_u 5 s, V 1e-4: ns per patient-step: " + ", ".join(line))


if __name__ == "__main__":
    main()
