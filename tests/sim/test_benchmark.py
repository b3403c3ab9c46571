"""The benchmark end to end on a tiny grid (2 methods x 1 setting x 1 trial, 1.5 s episodes) with
tiny artifacts: tables, figures, results, resume, identical JSON from two runs (and, marked slow,
from spawned workers and a serial run)."""

import csv
import json
import shutil

import pytest
from replay_fixtures import run_dir  # noqa: F401  (session fixture)
from typer.testing import CliRunner

from eventvla.cli import app
from eventvla.sim.benchmark import BenchmarkConfig, benchmark, tables
from eventvla.sim.trials import trial_path


def tiny(run_dir, out, **kw):  # noqa: F811
    base = dict(bundle_dir=str(run_dir / "bundle"), policy_dir=str(run_dir / "finetune/final"), output_dir=str(out),
                methods=["event", "gap5"], settings=["dynamic_obstacle"], trials=1, time_limit_s=1.5, workers=1)
    return BenchmarkConfig(**{**base, **kw})


def _trial_files(out):
    return {p.relative_to(out).as_posix(): p.read_text() for p in sorted((out / "trials").rglob("*.json"))}


def test_benchmark_end_to_end_is_deterministic_and_resumes(run_dir, tmp_path):  # noqa: F811
    one, two = tmp_path / "one", tmp_path / "two"
    results = benchmark(tiny(run_dir, one))
    benchmark(tiny(run_dir, two))
    # simulated time: the same seeds give byte-identical trials and results
    assert _trial_files(one) == _trial_files(two) and len(_trial_files(one)) == 2
    assert (one / "results.json").read_text() == (two / "results.json").read_text()
    assert (one / "table2.md").read_text() == (two / "table2.md").read_text()
    for name in ("table2.csv", "table2.md", "smoothness.csv", "smoothness.md", "results.json", "config.yaml",
                 "run_info.json", "_SUCCESS", "figures/aggregate.png", "figures/execution_horizon.png"):
        assert (one / name).is_file() and (one / name).stat().st_size > 0, name
    assert not (one / "task2.csv").exists()  # no moving_target setting in this grid
    rows = list(csv.reader((one / "table2.csv").open()))
    assert rows[0][:5] == ["Method", "Dynamic Pick (%)", "Dynamic Avoid (%)", "Dynamic Place (%)", "Dynamic Full (%)"]
    assert [r[0] for r in rows[1:]] == ["Ours (event)", "Fixed g=5"] and rows[1][-1] == "1"
    cell = results["cells"]["gap5"]["dynamic_obstacle"]
    rec = json.loads(trial_path(one / "trials", "gap5", "dynamic_obstacle", 0).read_text())
    assert cell["trials"] == 1 and cell["full"]["success"] == int(rec["stages"]["full"])
    assert cell["inferences"] == rec["accounting"]["inferences"] > 2  # g = 5: an inference every 10 ticks
    assert results["smoothness"]["gap5"]["mean_jerk"] == pytest.approx(rec["smoothness"]["mean_jerk"])
    # resume: nothing is recomputed, the outputs are rebuilt identically
    stamps = {p: p.stat().st_mtime_ns for p in (one / "trials").rglob("*.json")}
    benchmark(tiny(run_dir, one, workers=2))
    assert {p: p.stat().st_mtime_ns for p in (one / "trials").rglob("*.json")} == stamps
    assert (one / "results.json").read_text() == (two / "results.json").read_text()
    with pytest.raises(ValueError, match="other parameters"):
        benchmark(tiny(run_dir, one, seed=1))


@pytest.mark.slow
def test_parallel_workers_give_the_serial_results(run_dir, tmp_path):  # noqa: F811
    par, ser = tmp_path / "par", tmp_path / "ser"
    benchmark(tiny(run_dir, par, workers=2))
    benchmark(tiny(run_dir, ser))
    assert _trial_files(par) == _trial_files(ser) and len(_trial_files(par)) == 2
    assert (par / "results.json").read_text() == (ser / "results.json").read_text()


def test_tables_have_the_papers_layout():
    def cell(full, n=20):
        return {"trials": n, **{s: {"success": full, "rate": full / n} for s in ("pick", "avoid", "place", "full")},
                "mean_jerk": 1.0, "max_jerk": 2.0, "mean_jump": 0.1, "max_jump": 0.2, "executed_per_chunk": 40.0,
                "inferences": 8.0, "events": 2.0}
    cells = {"event": {"static_obstacle": cell(20), "dynamic_obstacle": cell(20), "moving_target": cell(17)},
             "sync": {"static_obstacle": cell(10), "dynamic_obstacle": cell(3), "moving_target": cell(1)}}
    out = tables(cells, ["sync", "event"])
    md = out["table2"][1].splitlines()
    assert md[0].startswith("| Method | Static Pick (%) |") and "Dynamic Full (%)" in md[0]
    assert md[2] == "| Synchronous | 50 | 50 | 50 | 50 | 15 | 15 | 15 | 15 | 20 |"
    assert out["task2"][1].splitlines()[3] == "| Ours (event) | 85 | 20 |"


def test_benchmark_cli_rejects_unknown_method(run_dir, tmp_path):  # noqa: F811
    res = CliRunner().invoke(app, ["benchmark", "--bundle", str(run_dir / "bundle"), "-o", str(tmp_path / "b"),
                                   "methods=[event,ours]"])
    assert res.exit_code == 2 and "unknown method 'ours'" in res.output


def test_benchmark_refuses_an_uncalibrated_task_before_running(run_dir, tmp_path):  # noqa: F811
    bundle = tmp_path / "bundle"
    shutil.copytree(run_dir / "bundle", bundle)
    meta = json.loads((bundle / "bundle.json").read_text())
    meta["thresholds"]["tasks"].pop("moving_target")
    (bundle / "bundle.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"no event threshold for task\(s\) \['moving_target'\]"):
        benchmark(tiny(run_dir, tmp_path / "b", bundle_dir=str(bundle), settings=["moving_target"]))
    assert not (tmp_path / "b" / "trials").exists()


def test_execution_horizon_plot_picks_a_trial_where_the_method_met_a_perturbation():
    from eventvla.sim.benchmark import _telling_trial

    def rec(trial, perturbed, events):
        return {"trial": trial, "perturbations": [{"t": 1.0}] if perturbed else [],
                "accounting": {"causes": {"gap": 3, **({"event": events} if events else {})}}}

    cfg = BenchmarkConfig(methods=["gap5", "event"], settings=["dynamic_obstacle"], trials=3)
    cells = {("event", "dynamic_obstacle"): [rec(0, False, 0), rec(1, True, 0), rec(2, True, 2)],
             ("gap5", "dynamic_obstacle"): [rec(0, True, 0), rec(1, True, 0), rec(2, True, 0)]}
    assert _telling_trial(cells, cfg) == 2
    cells[("event", "dynamic_obstacle")][2] = rec(2, True, 0)
    assert _telling_trial(cells, cfg) == 1  # no event anywhere: the first perturbed trial
