"""Study chunks on a real dask.distributed cluster on loopback: the same numbers as one process."""

import subprocess
import sys

import numpy as np
import pytest

distributed = pytest.importorskip("distributed", reason="dask[distributed] is in the test extra; "
                                  "only a hand-made environment lacks it")

from claddaemon.cohort import load_cohort  # noqa: E402
from claddaemon.control.design import PAPER_DESIGNS  # noqa: E402
from claddaemon.model import NOMINAL  # noqa: E402
from claddaemon.scenario import PAPER  # noqa: E402
from claddaemon.study.cluster import ClusterError, DaskScheduler  # noqa: E402
from claddaemon.study.plots import cell_summaries  # noqa: E402
from claddaemon.study.runner import run_study  # noqa: E402

pytestmark = pytest.mark.slow  # a local dask cluster per test: over 10 s each (pyproject markers; CI runs them)

SC = PAPER.replace(duration_min=30.0)
PATS = [NOMINAL] + load_cohort()[:7]


def test_a_study_on_a_local_cluster_equals_the_single_process_run():
    args = (PATS, list(PAPER_DESIGNS), [5.0, 10.0], [1e-6, 1e-4], SC)
    alone = run_study(*args, seed=4, chunk_lanes=20)
    with DaskScheduler(workers=2, processes=False) as sched:
        assert sched.address.startswith("tcp://127.0.0.1:")  # real TCP, loopback only
        info = sched.client.scheduler_info()
        assert len(info["workers"]) == 2 and all(w.startswith("tcp://127.0.0.1:") for w in info["workers"])
        on = run_study(*args, seed=4, chunk_lanes=20, scheduler=sched)
    for g1, g2 in zip(alone.groups, on.groups):
        for m in g1.metrics:
            assert np.array_equal(g1.metrics[m], g2.metrics[m]), m
    assert on.table_rows() == alone.table_rows()
    a, b = cell_summaries(alone), cell_summaries(on)
    assert a.keys() == b.keys() and all(np.array_equal(a[k].y_pct[50], b[k].y_pct[50]) for k in a)


def test_an_unreachable_scheduler_is_a_clear_error(tmp_path):
    with pytest.raises(ClusterError, match="cannot reach the dask scheduler"):
        DaskScheduler(address="tcp://127.0.0.1:9", timeout_s=2)
    r = subprocess.run([sys.executable, "-m", "claddaemon.cli", "study", "run", "--out", str(tmp_path / "o"),
                        "--scheduler", "tcp://127.0.0.1:9", "--no-figures"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "cannot reach the dask scheduler" in r.stderr and "Traceback" not in r.stderr


def test_study_cli_with_local_workers_writes_the_same_table_as_without(tmp_path):
    cohort = tmp_path / "c.csv"
    cohort.write_text("id,age_yr,height_cm,weight_kg,sex\nA,40,170,70,F\nB,60,180,90,M\nC,30,160,55,F\n")
    common = ["--cohort", str(cohort), "--design", "pid", "--design", "ilqg:1e6:1", "--Tu", "10", "--V", "1e-4",
              "--no-figures", "--chunk-lanes", "2"]
    sc = tmp_path / "s.toml"
    sc.write_text("[scenario]\nduration_min = 30\ndisturbances = []\n")
    outs = []
    for extra in ([], ["--workers", "2"]):
        out = tmp_path / ("w" if extra else "one")
        r = subprocess.run([sys.executable, "-m", "claddaemon.cli", "study", "run", "--out", str(out), "--scenario",
                            str(sc), *common, *extra], capture_output=True, text=True, timeout=240)
        assert r.returncode == 0, r.stderr
        outs.append(out)
    assert "dask scheduler tcp://127.0.0.1:" in r.stderr and "2 worker(s)" in r.stderr
    for name in ("table1.csv", "sessions.csv"):
        assert (outs[0] / name).read_text() == (outs[1] / name).read_text(), name


def test_the_figures_drawn_by_local_workers_are_those_drawn_in_one_process(tmp_path):
    """write_outputs(pool=) has the cluster's worker processes draw the figures while it writes the tables."""
    import re

    from claddaemon.control.design import ControllerDesign, DesignBasis
    from claddaemon.study.paper import write_outputs

    basis = DesignBasis()
    res = run_study(PATS[:4], [ControllerDesign("pid"), ControllerDesign("lqg", 1e13)], [5.0], [1e-6, 1e-4], SC,
                    basis=basis)
    here = write_outputs(res, tmp_path / "here", basis)
    labels, stages = [], []

    class Told:
        def stage(self, name, total):
            stages.append((name, total))

        def step(self, name):
            labels.append(name)

    with DaskScheduler(workers=2) as sched:
        assert sched.local_processes
        there = write_outputs(res, tmp_path / "there", basis, pool=sched, progress=Told())
    figs = sorted(n for n in here if n.startswith("fig_"))
    assert figs == sorted(n for n in there if n.startswith("fig_")) == sorted(
        f"fig_{s}.{e}" for s in ("pid", "lqg", "metrics", "stability") for e in ("png", "svg"))
    assert stages == [("write outputs", len(labels))]  # every output counted once, figures drawn elsewhere too
    assert sorted(lab for lab in labels if lab.startswith("fig_")) == sorted(
        f"fig_{s}.png + fig_{s}.svg" for s in ("pid", "lqg", "metrics", "stability"))
    same_svg = re.compile(r'(id|href|clip-path)="[^"]*"|<dc:date>[^<]*</dc:date>')  # per-process hash salt, date
    for n in figs:
        a, b = (tmp_path / "here" / n).read_bytes(), (tmp_path / "there" / n).read_bytes()
        if n.endswith(".svg"):
            a, b = (same_svg.sub("", x.decode()) for x in (a, b))
        assert a == b, n
    with DaskScheduler(workers=1, processes=False) as threads:
        assert not threads.local_processes  # threads of this process share one matplotlib: not a figure pool


def test_a_sigterm_to_the_cli_and_its_workers_while_they_draw_leaves_no_temporary(tmp_path):
    """`claddaemon study run --workers 1` in a process group of its own, SIGTERM to the whole group (as systemd or a
    shell's job control sends it) once the worker has a figure's temporary open: the worker dies without unwinding,
    the CLI unwinds (exit 143), closes the cluster and removes the dead worker's temporary (atomic.remove_orphans)."""
    import os
    import signal
    import time

    out = tmp_path / "o"
    p = subprocess.Popen([sys.executable, "-m", "claddaemon.cli", "study", "run", "--out", str(out), "--workers", "1",
                          "--design", "pid", "--Tu", "5", "--V", "1e-4"], start_new_session=True,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seen, t_end = None, time.monotonic() + 120
    while seen is None and p.poll() is None and time.monotonic() < t_end:
        if out.is_dir():
            seen = next((f for f in out.iterdir() if f.name.startswith(".fig_") and f.name.endswith(".tmp")), None)
        time.sleep(0.002)
    if seen is not None:
        os.killpg(p.pid, signal.SIGTERM)
    err = p.communicate(timeout=120)[1]
    assert seen is not None, ("no figure temporary seen before the run ended", p.returncode, err[-400:])
    assert p.returncode == 143, err[-400:]
    assert sorted(f.name for f in out.iterdir() if f.name.endswith(".tmp")) == [], err[-400:]
