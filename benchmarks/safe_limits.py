"""What the paper's own sessions use: the basis of the default [safety] limits (issue 11).

    python benchmarks/safe_limits.py [--seed 0]

Runs the paper's study (5 designs x T_u in {5, 10} s x V in {1e-6, 1e-4} x the 44-patient cohort and the
nominal patient, the paper's 600-min scenario) and reports, over every session, the largest

* dose in any rolling 60 min (mg; induction included: the limits act in every mode),
* session dose (mg),
* closed-loop step |u_k - u_{k-1}| (mg/min per tick; the first closed-loop tick, the hand-over, included),
* continuous time in closed loop at u_max (min),

and the defaults in claddaemon.safety.SafetyConfig with their margin over those figures.
"""

from __future__ import annotations

import argparse

import numpy as np

from claddaemon.cohort import load_cohort
from claddaemon.control.design import PAPER_DESIGNS
from claddaemon.model import NOMINAL
from claddaemon.scenario import PAPER
from claddaemon.study.paper import PAPER_TUS, PAPER_VS
from claddaemon.study.runner import run_study


def usage(seed: int = 0) -> dict:
    patients = [NOMINAL, *load_cohort()]
    res = run_study(patients, list(PAPER_DESIGNS), list(PAPER_TUS), list(PAPER_VS), PAPER, seed=seed)
    out = {"hour_mg": 0.0, "session_mg": 0.0, "step": 0.0, "umax_min": 0.0, "sessions": 0,
           "hour_umax_min": 0.0, "session_umax_min_per_h": 0.0}
    for g in res.groups:
        U = np.asarray(g.u)  # (ticks, lanes) applied rate, mg/min
        Tu = g.timing.Tu
        closed = ~g.plan.induction
        w = int(round(60.0 / Tu))
        cum = np.cumsum(U * Tu, axis=0)
        hour = cum - np.vstack([np.zeros((w, U.shape[1])), cum[:-w]])
        u_max = np.array([ln.patient.weight for ln in g.lanes]) * 1.0
        steps = np.abs(np.diff(U, axis=0))[closed[1:]]
        at = (U >= u_max * (1 - 1e-9)) & closed[:, None]
        run = np.zeros(U.shape[1])
        longest = np.zeros(U.shape[1])
        for k in range(U.shape[0]):
            run = np.where(at[k], run + Tu, 0.0)
            longest = np.maximum(longest, run)
        out["hour_mg"] = max(out["hour_mg"], float(hour.max()))
        out["hour_umax_min"] = max(out["hour_umax_min"], float((hour / u_max).max()))
        hours = U.shape[0] * Tu / 60.0
        out["session_umax_min_per_h"] = max(out["session_umax_min_per_h"], float((cum[-1] / u_max).max() / hours))
        out["session_mg"] = max(out["session_mg"], float(cum[-1].max()))
        out["step"] = max(out["step"], float(steps.max()))
        out["umax_min"] = max(out["umax_min"], float(longest.max()))
        out["sessions"] += U.shape[1]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    u = usage(a.seed)
    from claddaemon.safety.config import (DEFAULT_HOUR_UMAX_MIN, DEFAULT_MAX_MIN_AT_UMAX,
                                          DEFAULT_SESSION_UMAX_MIN_PER_H)

    print(f"{u['sessions']} paper sessions (600 min each); largest use by any of them -> the daemon's default")
    print(f"  rolling-hour dose  {u['hour_mg']:8.1f} mg = {u['hour_umax_min']:.2f} min at u_max -> "
          f"{DEFAULT_HOUR_UMAX_MIN:g} min at u_max ({DEFAULT_HOUR_UMAX_MIN / u['hour_umax_min']:.2f} x)")
    print(f"  session dose       {u['session_mg']:8.1f} mg = {u['session_umax_min_per_h']:.2f} min at u_max per h -> "
          f"{DEFAULT_SESSION_UMAX_MIN_PER_H:g} ({DEFAULT_SESSION_UMAX_MIN_PER_H / u['session_umax_min_per_h']:.2f} x)")
    print(f"  time at u_max      {u['umax_min']:8.3f} min -> {DEFAULT_MAX_MIN_AT_UMAX:g} min "
          f"({DEFAULT_MAX_MIN_AT_UMAX / u['umax_min']:.2f} x)")
    print(f"  closed-loop step   {u['step']:8.1f} mg/min per tick (= u_max: 0 <-> u_max in one tick) -> no default")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
