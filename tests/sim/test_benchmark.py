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
from eventvla.sim.benchmark import BenchmarkConfig, benchmark, distractor_table, tables
from eventvla.sim.trials import trial_path


def tiny(run_dir, out, **kw):  # noqa: F811
    base = dict(bundle_dir=str(run_dir / "bundle"), policy_dir=str(run_dir / "finetune/final"), output_dir=str(out),
                methods=["event", "event_featdist", "gap5"], settings=["dynamic_obstacle"], trials=1, time_limit_s=1.5,
                workers=1)
    return BenchmarkConfig(**{**base, **kw})


def _trial_files(out):
    return {p.relative_to(out).as_posix(): p.read_text() for p in sorted((out / "trials").rglob("*.json"))}


def test_benchmark_end_to_end_is_deterministic_and_resumes(run_dir, tmp_path):  # noqa: F811
    one, two = tmp_path / "one", tmp_path / "two"
    results = benchmark(tiny(run_dir, one))
    benchmark(tiny(run_dir, two))
    # simulated time: the same seeds give byte-identical trials and results
    assert _trial_files(one) == _trial_files(two) and len(_trial_files(one)) == 3
    assert (one / "results.json").read_text() == (two / "results.json").read_text()
    assert (one / "table2.md").read_text() == (two / "table2.md").read_text()
    for name in ("table2.csv", "table2.md", "smoothness.csv", "smoothness.md", "detection.md", "results.json",
                 "config.yaml", "run_info.json", "_SUCCESS", "figures/aggregate.png", "figures/success.png",
                 "figures/execution_horizon.png"):
        assert (one / name).is_file() and (one / name).stat().st_size > 0, name
    assert not (one / "task2.csv").exists()  # no moving_target setting in this grid
    rows = list(csv.reader((one / "table2.csv").open()))
    assert rows[0][:5] == ["Method", "Dynamic Pick (%)", "Dynamic Avoid (%)", "Dynamic Place (%)", "Dynamic Full (%)"]
    assert [r[0] for r in rows[1:]] == ["Ours (event)", "Event, feature distance", "Fixed g=5"] and rows[1][-1] == "1"
    cell = results["cells"]["gap5"]["dynamic_obstacle"]
    rec = json.loads(trial_path(one / "trials", "gap5", "dynamic_obstacle", 0).read_text())
    assert cell["trials"] == 1 and cell["full"]["success"] == int(rec["stages"]["full"])
    # every rate carries its Wilson 95 % interval: 1 trial of 1 success is [0.21, 1], of 0 it is [0, 0.79]
    assert cell["full"]["ci95"] == pytest.approx([0.206549, 1.0] if cell["full"]["success"] else [0.0, 0.793451],
                                                 abs=1e-6)
    assert cell["detection"] is None  # no estimator: no detection diagnostics
    det = results["cells"]["event"]["dynamic_obstacle"]["detection"]
    ev = json.loads(trial_path(one / "trials", "event", "dynamic_obstacle", 0).read_text())
    assert det["perturbations"] == len(ev["perturbations"]) and det["detected"] + det["missed"] == det["perturbations"]
    assert det["static_minutes"] > 0 and ev["estimator"] == "bundle:decoder"
    # the training-free row runs on the bundle's feature distance with its own threshold
    fd = json.loads(trial_path(one / "trials", "event_featdist", "dynamic_obstacle", 0).read_text())
    assert fd["estimator"] == "bundle:featdist" and fd["threshold"] == pytest.approx(0.3)
    assert fd["ticks"]["score"] != ev["ticks"]["score"]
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
    assert _trial_files(par) == _trial_files(ser) and len(_trial_files(par)) == 3
    assert (par / "results.json").read_text() == (ser / "results.json").read_text()


def test_tables_have_the_papers_layout():
    def cell(full, n=20, detection=None):
        return {"trials": n, **{s: {"success": full, "rate": full / n} for s in ("pick", "avoid", "place", "full")},
                "mean_jerk": 1.0, "max_jerk": 2.0, "mean_jump": 0.1, "max_jump": 0.2, "executed_per_chunk": 40.0,
                "inferences": 8.0, "events": 2.0, "detection": detection}
    det = {"perturbations": 40, "detected": 30, "missed": 10, "delay_s_median": 0.25, "delay_s_p90": 0.6,
           "false_triggers": 3, "static_minutes": 2.0, "false_triggers_per_static_minute": 1.5}
    cells = {"event": {"static_obstacle": cell(20), "dynamic_obstacle": cell(20, detection=det),
                       "moving_target": cell(17)},
             "sync": {"static_obstacle": cell(10), "dynamic_obstacle": cell(3), "moving_target": cell(1)}}
    out = tables(cells, ["sync", "event"])
    md = out["table2"][1].splitlines()
    assert md[0].startswith("| Method | Static Pick (%) |") and "Dynamic Full (%)" in md[0]
    # each rate with its Wilson 95 % interval: 10 of 20 -> 30-70 %, 3 of 20 -> 5-36 %
    assert md[2] == ("| Synchronous | 50 [30-70] | 50 [30-70] | 50 [30-70] | 50 [30-70] | 15 [5-36] | 15 [5-36] "
                     "| 15 [5-36] | 15 [5-36] | 20 |")
    assert out["task2"][1].splitlines()[3] == "| Ours (event) | 85 [64-95] | 20 |"
    det_md = out["detection"][1].splitlines()
    assert len(det_md) == 3  # one estimator cell with diagnostics
    assert det_md[2] == ("| Ours (event) | dynamic_obstacle | 20 | 30/40 (75 [60-86] %) | 0.25 | 0.60 "
                         "| 3 in 2.0 min | 1.5 |")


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
    with pytest.raises(ValueError, match=r"no decoder threshold for task\(s\) \['moving_target'\]"):
        benchmark(tiny(run_dir, tmp_path / "b", bundle_dir=str(bundle), settings=["moving_target"]))
    assert not (tmp_path / "b" / "trials").exists()
    meta["featdist"]["tasks"].pop("pick_place")
    (bundle / "bundle.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"no featdist threshold for task\(s\) \['pick_place'\]"):
        benchmark(tiny(run_dir, tmp_path / "c", bundle_dir=str(bundle), methods=["event_featdist"]))


def test_detection_diagnostics_of_a_known_trial():
    from eventvla.sim.trials import detection_summary, trial_detection

    def rec(started, perturbation_ticks, estimator="bundle:decoder"):
        return {"estimator": estimator, "scheduler": {"control_hz": 30.0}, "ticks": {"started": started},
                "perturbations": [{"t": p / 30.0} for p in perturbation_ticks]}

    started = [None] * 120
    started[0], started[10], started[50], started[70] = "initial", "event", "gap", "event"
    # perturbations at ticks 40 and 90: the first is detected at 70 (30 ticks = 1 s), the second missed;
    # the event at 10 came before anything moved: a false trigger in 40 static ticks
    d = trial_detection(rec(started, [40, 90]))
    assert d == {"perturbations": 2, "detected": 1, "delays_s": [1.0], "false_triggers": 1, "static_s": 40 / 30,
                 "events": 2}
    assert trial_detection(rec(started, [], estimator=None)) is None
    static = trial_detection(rec(started, []))  # a static setting: every event is false
    assert static["false_triggers"] == 2 and static["static_s"] == 4.0
    cell = detection_summary([rec(started, [40, 90]), rec(started, [])])
    assert (cell["perturbations"], cell["detected"], cell["missed"], cell["false_triggers"]) == (2, 1, 1, 3)
    assert cell["false_triggers_per_static_minute"] == pytest.approx(3 / ((40 + 120) / 30 / 60))
    assert cell["delay_s_median"] == 1.0 and cell["detection_ci95"] == pytest.approx([0.094531, 0.905469], abs=1e-6)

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


@pytest.mark.slow  # 30 s; the smoke pipeline runs a one-trial robustness table in the fast suite
def test_the_robustness_table_runs_the_methods_under_each_latency_model(run_dir, tmp_path):  # noqa: F811
    from eventvla.runtime.latency import LatencyConfig
    from eventvla.sim.benchmark import RobustnessSettings

    out = tmp_path / "rb"
    rb = RobustnessSettings(latencies=["fixed", "spikes"], methods=["event", "event_adaptive"],
                            settings=["dynamic_obstacle"], trials=1)
    results = benchmark(tiny(run_dir, out, methods=["gap5"], robustness=rb, time_limit_s=3.0,
                             latency=LatencyConfig(spike_prob=1.0, spike_factor=2.0)))
    cells = results["robustness"]["cells"]
    assert sorted(cells) == ["fixed", "spikes"] and sorted(cells["spikes"]) == ["event", "event_adaptive"]
    spiked = json.loads(trial_path(out / "robustness" / "spikes" / "trials", "event", "dynamic_obstacle", 0).read_text())
    fixed = json.loads(trial_path(out / "robustness" / "fixed" / "trials", "event", "dynamic_obstacle", 0).read_text())
    # every inference is a 2 x d spike: every chunk misses its deadline; the fixed model never does
    assert set(spiked["latency"]["sampled"]) == {2 * fixed["scheduler"]["delay_steps"]}
    assert cells["spikes"]["event"]["dynamic_obstacle"]["deadline_misses"] == spiked["accounting"]["deadline_misses"] > 0
    assert cells["fixed"]["event"]["dynamic_obstacle"]["deadline_misses"] == 0
    # the adaptive margin plans its gaps with d_est = 2d after the first arrival: fewer starved ticks
    adaptive = cells["spikes"]["event_adaptive"]["dynamic_obstacle"]
    assert adaptive["starved_ticks"] < cells["spikes"]["event"]["dynamic_obstacle"]["starved_ticks"]
    md = (out / "robustness.md").read_text()
    assert "| Ours (event) | spikes |" in md and "| Event, adaptive margin | fixed |" in md
    assert cells["fixed"]["event"]["dynamic_obstacle"]["worst_jump"] is not None
    assert all(c["dynamic_obstacle"]["nonfinite_trials"] == 0 for k in cells for c in cells[k].values())


def test_distractor_table_reads_success_inferences_and_false_triggers_for_every_method():
    def cell(full, detection=None, events=0.0):
        return {"trials": 20, "full": {"success": full, "rate": full / 20}, "inferences": 9.0, "events": events,
                "detection": detection}
    det = {"perturbations": 0, "detected": 0, "missed": 0, "false_triggers": 6, "static_minutes": 4.0,
           "false_triggers_per_static_minute": 1.5}
    cells = {"event": {"static_obstacle": cell(18), "distractor_static_obstacle": cell(17, det, events=0.3)},
             "gap5": {"distractor_static_obstacle": cell(12)}}
    csv_text, md = distractor_table(cells, ["event", "gap5"])
    rows = list(csv.reader(csv_text.splitlines()))
    assert rows[0] == ["Method", "distractor_static_obstacle full (%)", "static_obstacle full (%)",
                       "distractor_static_obstacle inferences / trial", "distractor_static_obstacle false triggers / min"]
    assert rows[1] == ["Ours (event)", "85 [64-95]", "90 [70-97]", "9.0", "1.5"]
    assert rows[2] == ["Fixed g=5", "60 [39-78]", "-", "9.0", "0.0"]  # no estimator: it never triggers
    assert distractor_table({"event": {"static_obstacle": cell(18)}}, ["event"]) is None
    assert md.splitlines()[2].startswith("| Ours (event) | 85 [64-95] |")


def test_a_distractor_setting_runs_distractors_that_are_not_perturbations(run_dir, tmp_path):  # noqa: F811
    results = benchmark(tiny(run_dir, tmp_path / "d", methods=["event", "gap5"],
                             settings=["distractor_static_target"], time_limit_s=2.5))
    rec = json.loads(trial_path(tmp_path / "d" / "trials", "event", "distractor_static_target", 0).read_text())
    assert rec["distractors"] and rec["perturbations"] == [] and rec["condition"] == "static"
    det = results["cells"]["event"]["distractor_static_target"]["detection"]
    assert det["perturbations"] == 0 and det["false_triggers"] == rec["accounting"]["causes"].get("event", 0)
    assert (tmp_path / "d" / "distractors.md").is_file()
