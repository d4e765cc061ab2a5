"""`claddaemon study benchmark` (study/benchmark.py): metrics equal a direct recomputation from
each session's own trace; the outputs and their columns; bad flags named."""

import csv
import math

import numpy as np
import pytest

from claddaemon.cohort import load_cohort, sample_cohort
from claddaemon.control.design import DEFAULT_DESIGNS
from claddaemon.metrics import BENCH_METRICS, benchmark_metrics
from claddaemon.scenario import Scenario
from claddaemon.session import Timing
from claddaemon.study.benchmark import run_benchmark
from claddaemon.study.engine import Lane, run_lanes

SC = Scenario(duration_min=30.0, induction_min=0.0, setpoints=((0.0, 0.8),), disturbances=(), name="bench",
              disturbance_profile="custom", disturbance_table=((12.0, 0.0), (12.0, -0.1), (18.0, -0.1), (18.0, 0.0)))


@pytest.mark.parametrize("engine", ["numpy", "numba"])
def test_benchmark_metrics_equal_a_recomputation_from_each_sessions_trace(engine):
    """Chunked over several patients and designs (chunk_lanes 4: 3 chunks of 2 patients), each lane's
    metrics equal benchmark_metrics on that session run alone on the numpy engine."""
    pats = sample_cohort(load_cohort(), 6, seed=5, prefix="t")
    designs = [DEFAULT_DESIGNS["pid"], DEFAULT_DESIGNS["ilqg"]]
    tm = Timing(5.0, None, 1e-6)
    sc = SC if engine == "numpy" else SC.replace(disturbance_profile="", disturbance_table=())
    res = run_benchmark(pats, designs, sc, tm, seed=3, engine=engine, chunk_lanes=4, keep=3)
    assert res.engine == engine
    for i, d in enumerate(designs):
        for j, p in enumerate(pats):
            r = run_lanes([Lane(p, d, tm.V)], sc, tm, seed=3, engine="numpy")
            m = benchmark_metrics(r.plan.t, r.y[:, 0], r.plan.y_sp, r.u[:, 0], 10.0, False, sc.stimulus_windows(),
                                  sc.induction_min)
            for k, v in m.items():
                got, want = res.metrics[k][i, j], float(v[0])
                assert (math.isnan(got) and math.isnan(want)) or got == pytest.approx(want, rel=1e-9, abs=1e-12), \
                    (d.kind, p.id, k)
            if j < 3:
                assert np.allclose(res.Y[i, j], r.y[:, 0], rtol=1e-9, atol=1e-12)
    assert set(BENCH_METRICS) <= set(res.metrics)
    if engine == "numpy":
        assert "d0_TTp_min" in res.metrics and sc.stimulus_windows() == ((12.0, 18.0),)


def test_cli_writes_the_outputs_with_the_issues_column_names(tmp_path, monkeypatch):
    """The outputs and their columns; each figure's crop measured once for its PNG and SVG (plots.lay_out), not by
    each format's savefig."""
    from matplotlib.figure import Figure

    from claddaemon.study.cli import main

    crops, tightbbox = [], Figure.get_tightbbox
    monkeypatch.setattr(Figure, "get_tightbbox", lambda fig, *a, **k: crops.append(fig) or tightbbox(fig, *a, **k))
    row = tmp_path / "row.json"
    row.write_text('{"name": "a peer (n = 3)", "metrics": {"TT_min": {"mean": 1.5, "sd": 0.25, "min": 1, "max": 2}}}')
    code = main(["benchmark", "--out", str(tmp_path), "--n", "8", "--design", "pid", "--design", "lqg",
                 "--duration", "20", "--seed", "1", "--keep", "4", "--third-party", str(row)])
    assert code == 0
    sess = list(csv.DictReader(open(tmp_path / "sessions.csv")))
    assert len(sess) == 16
    assert list(sess[0])[:2] == ["design", "patient"]
    for k in ("TT_min", "BIS_NADIR", "ST10_min", "ST20_min", "US", "MDPE", "MDAPE", "wobble", "divergence", "GS",
              "time_in_band_pct"):
        assert k in sess[0], k
    bench = list(csv.DictReader(open(tmp_path / "benchmark.csv")))
    assert [r["design"] for r in bench] == ["pid", "lqg rho=1e13"]
    for stat in ("mean", "sd", "median", "q25", "q75"):
        assert f"TT_min_{stat}" in bench[0]
    tt = [float(r["TT_min"]) for r in sess if r["design"] == bench[0]["design"] and r["TT_min"]]
    assert float(bench[0]["TT_min_mean"]) == pytest.approx(np.mean(tt), rel=1e-5)
    md = (tmp_path / "benchmark.md").read_text()
    assert "TIVA_Drug_Control PID (n = 500)" in md and "1.58 +/- 0.48" in md and "ours: pid" in md
    assert "| a peer (n = 3) | 1.50 +/- 0.25 [1.00, 2.00] |" in md
    for f in ("fig_bands.png", "fig_bands.svg", "fig_metrics.png", "fig_metrics.svg"):
        assert (tmp_path / f).stat().st_size > 1000, f
    assert len(crops) == len(set(map(id, crops))) == 2, len(crops)


def test_cli_refuses_bad_flags_by_name(tmp_path, capsys):
    from claddaemon.study.cli import main

    assert main(["benchmark", "--out", str(tmp_path), "--n", "4", "--profile", "struys2004"]) == 2
    assert "BIS profile" in capsys.readouterr().err  # a BIS profile on the paper's 0-1 marker
    assert main(["benchmark", "--out", str(tmp_path), "--n", "4", "--profile", "realistic"]) == 2
    assert "disturbance_profile" in capsys.readouterr().err
    assert main(["benchmark", "--out", str(tmp_path), "--n", "4", "--Tu", "-1"]) == 2
    assert "Tu_s" in capsys.readouterr().err
    assert main(["benchmark", "--out", str(tmp_path), "--n", "4", "--pd", "bis-nope"]) == 2
    assert "--pd" in capsys.readouterr().err
    assert main(["benchmark", "--out", str(tmp_path), "--n", "4", "--remi-pk", "minto"]) == 2
    assert "--pd paper" in capsys.readouterr().err  # the paper's PD has no remifentanil term
    with pytest.raises(SystemExit):
        main(["benchmark", "--out", str(tmp_path), "--n", "0"])


def test_bis_benchmark_under_struys2004_runs_and_reads_bis(tmp_path):
    """A BIS model (schnider + minto + bis-bouillon, remifentanil 0.25 ug/kg/min): the defaults are
    set point 50 and struys2004; the metrics read a falling marker (TT: first BIS < 55) and each
    stimulus window gets its columns."""
    from claddaemon.study.cli import main

    code = main(["benchmark", "--out", str(tmp_path), "--n", "3", "--design", "pid", "--remi-pk", "minto",
                 "--pd", "bis-bouillon", "--remi", "0.25", "--duration", "30", "--no-figures"])
    assert code == 0
    sess = list(csv.DictReader(open(tmp_path / "sessions.csv")))
    assert len(sess) == 3
    for r in sess:
        assert 0 < float(r["TT_min"]) < 10 and float(r["BIS_NADIR"]) < 55  # BIS falls from ~97 through 55
        assert "d0_TTp_min" in r and "d1_NADIRn" in r  # struys2004's stimulus windows within 30 min
    md = (tmp_path / "benchmark.md").read_text()
    assert "profile 'struys2004'" in md and "falling (BIS)" in md
