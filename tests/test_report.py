"""The report's targets section reads a run's own artifacts against the goals (eventvla.report)."""

from __future__ import annotations

import json
from pathlib import Path

from eventvla.report import ReportConfig, Targets, build_report, check_targets


def _cell(full: float, inferences: float = 10.0) -> dict:
    from eventvla.stats import wilson_interval

    k = round(20 * full)
    return {"full": {"rate": full, "success": k, "ci95": list(wilson_interval(k, 20))}, "inferences": inferences,
            "trials": 20}


def _run(root: Path, event_dynamic: float = 0.65) -> Path:
    (root / "benchmark").mkdir(parents=True)
    (root / "decoder").mkdir()
    (root / "timings.tsv").write_text("record\t60\nbenchmark\t1200\n")
    cells = {
        "gap0": {"static_obstacle": _cell(0.85), "moving_target_static": _cell(0.75),
                 "dynamic_obstacle": _cell(0.5), "moving_target": _cell(0.4)},
        "gap45": {"static_obstacle": _cell(0.6, inferences=6.0), "dynamic_obstacle": _cell(0.2),
                  "moving_target": _cell(0.1)},
        "event": {"static_obstacle": _cell(0.7, inferences=10.0), "dynamic_obstacle": _cell(event_dynamic),
                  "moving_target": _cell(0.6)},
        "event_oracle": {"dynamic_obstacle": _cell(0.5), "moving_target": _cell(0.4)},
    }
    (root / "benchmark" / "results.json").write_text(json.dumps({"cells": cells}))
    (root / "decoder" / "metrics.json").write_text(json.dumps(
        {"per_task": {"pick_place": {"auroc_event_vs_static": 0.9}, "moving_target": {"auroc_event_vs_static": 0.8}}}))
    return root


def test_targets_read_each_goal_from_the_run(tmp_path):
    rows = {r["target"]: r for r in check_targets(_run(tmp_path), Targets())}
    assert rows["stage time <= 60 min"] == {"target": "stage time <= 60 min", "measured": "21.0 min", "met": "yes"}
    assert rows["gap0 full success on static_obstacle >= 80 %"]["met"] == "yes"
    assert rows["gap0 full success on moving_target_static >= 80 %"]["met"] == "no"
    # the best baseline per setting is named; event 70 % < gap0 85 % on the static obstacle
    assert rows["event full success on static_obstacle >= every baseline"] == {
        "target": "event full success on static_obstacle >= every baseline",
        "measured": "70 % [48-85] vs gap0 85 % [64-95]", "met": "no"}  # met on the point estimate, interval beside
    assert rows["event full success on dynamic_obstacle >= every baseline"]["met"] == "yes"
    assert rows["event full success on moving_target >= 60 %"]["met"] == "yes"
    assert rows["estimator AUROC on moving_target >= 0.9"]["met"] == "no"
    assert rows["estimator AUROC on pick_place >= 0.9"]["met"] == "yes"
    # the oracle against g = 45: +30 points on the dynamic obstacle (50 vs 20) is met, +30 on the moving
    # target (40 vs 10) too; a point below the margin is not
    assert rows["event_oracle full success on dynamic_obstacle >= gap45's + 30 points"]["met"] == "yes"
    assert rows["event_oracle full success on moving_target >= gap45's + 30 points"]["measured"] == \
        "40 % [22-61] vs 10 % [3-30]"
    rows = {r["target"]: r for r in check_targets(tmp_path, Targets(reactive_margin=0.31))}
    assert rows["event_oracle full success on dynamic_obstacle >= gap45's + 31 points"]["met"] == "no"
    # 10 inferences against gap45's 6: 1.67x > 1.5x
    assert rows["event inferences on static_obstacle <= 1.5x gap45's"] == {
        "target": "event inferences on static_obstacle <= 1.5x gap45's", "measured": "1.67x (10.0 vs 6.0)",
        "met": "no"}


def test_distractor_targets_read_false_triggers_and_success_against_the_static_setting(tmp_path):
    run = _run(tmp_path)
    assert not any("distractor" in r["target"] for r in check_targets(run, Targets()))  # none run: no rows
    results = json.loads((run / "benchmark" / "results.json").read_text())
    cells = results["cells"]
    cells["event"]["distractor_static_obstacle"] = {**_cell(0.3), "detection": {"false_triggers_per_static_minute": 2.0}}
    cells["event_featdist"] = {"distractor_static_obstacle": {**_cell(0.5),
                                                              "detection": {"false_triggers_per_static_minute": 5.0}}}
    (run / "benchmark" / "results.json").write_text(json.dumps(results))
    rows = {r["target"]: r for r in check_targets(run, Targets())}
    assert rows["event false triggers / min on distractor_static_obstacle <= 0.5x event_featdist's"] == {
        "target": "event false triggers / min on distractor_static_obstacle <= 0.5x event_featdist's",
        "measured": "2.0 vs 5.0", "met": "yes"}
    # 30 % [15-52] against the static obstacle's 70 % [48-85]: the intervals overlap, within noise
    assert rows["event full success on distractor_static_obstacle within noise of static_obstacle"]["met"] == "yes"
    rows = {r["target"]: r for r in check_targets(run, Targets(distractor_false_ratio_max=0.3))}
    assert rows["event false triggers / min on distractor_static_obstacle <= 0.3x event_featdist's"]["met"] == "no"


def test_targets_follow_the_config_and_say_no_data_without_artifacts(tmp_path):
    run = _run(tmp_path / "run", event_dynamic=0.55)
    rows = {r["target"]: r for r in check_targets(run, Targets(method_min={"dynamic_obstacle": 0.5}))}
    assert rows["event full success on dynamic_obstacle >= 50 %"]["met"] == "yes"
    assert "event full success on static_obstacle >= 70 %" not in rows
    # a cell of 0 trials has rate None (eventvla.sim.trials.success_summary): no data, not a crash
    results = json.loads((run / "benchmark" / "results.json").read_text())
    results["cells"]["gap0"]["static_obstacle"]["full"]["rate"] = None
    (run / "benchmark" / "results.json").write_text(json.dumps(results))
    rows = {r["target"]: r for r in check_targets(run, Targets())}
    assert rows["gap0 full success on static_obstacle >= 80 %"]["met"] == "no data"
    empty = check_targets(tmp_path / "empty", Targets())
    assert empty and all(r["met"] == "no data" and r["measured"] == "-" for r in empty)


def test_report_opens_with_the_targets_and_writes_them_as_json(tmp_path):
    run = _run(tmp_path)
    out = build_report(ReportConfig(run_dir=str(run)))
    text = out.read_text()
    assert text.index("## Targets (") < text.index("## Stage wall times")
    assert "| event full success on static_obstacle >= every baseline | 70 % [48-85] vs gap0 85 % [64-95] | no |" in text
    rows = json.loads((run / "report" / "targets.json").read_text())
    met = sum(r["met"] == "yes" for r in rows)
    assert f"## Targets ({met} of {len(rows)} met)" in text


def test_estimator_section_puts_the_decoder_beside_the_feature_distance():
    from eventvla.report import estimator_section

    doc = {"tasks": {"pick_place": {"auroc_event_vs_static": 0.8}},
           "trigger_simulation": {"pick_place": {"detected": 15, "perturbations": 21, "trigger_delay_s_median": 0.47,
                                                 "false_triggers_per_minute": 20.8}},
           "featdist": {"tasks": {"pick_place": {"auroc_event_vs_static": 0.9123, "subset": "front"}},
                        "trigger_simulation": {"pick_place": {"detected": 18, "perturbations": 21,
                                                              "trigger_delay_s_median": 0.3,
                                                              "false_triggers_per_minute": 4.0}}}}
    text = estimator_section(doc)
    assert "| pick_place | decoder | all | static pairs | 0.8 | 15/21 | 0.47 | 20.8 |" in text
    assert "| pick_place | featdist | front | static pairs | 0.912 | 18/21 | 0.3 | 4 |" in text
    assert "distractors" not in text.split("\n\n", 1)[1]  # no distractor demos or settings: no distractor rows
    assert estimator_section({"tasks": {}}) == "" and estimator_section(None) == ""
    # with distractors: the held-out event-vs-distractor AUROC and the closed-loop false triggers per minute
    metrics = {"per_task": {"pick_place": {"auroc_event_vs_distractor": 0.95}},
               "featdist": {"event_vs_distractor": {"pick_place": {"front": 0.61, "all": 0.6}}}}
    results = {"settings": ["distractor_static_obstacle", "distractor_static_target"],
               "cells": {"event": {"distractor_static_obstacle": {"detection": {"false_triggers_per_static_minute": 2.04}}},
                         "event_featdist": {"distractor_static_obstacle": {
                             "detection": {"false_triggers_per_static_minute": 9.5}}}}}
    text = estimator_section(doc, metrics, results)
    assert "| pick_place | decoder | all | distractors (distractor_static_obstacle) | 0.95 | - | - | 2 |" in text
    assert "| pick_place | featdist | front | distractors (distractor_static_obstacle) | 0.61 | - | - | 9.5 |" in text
    assert "distractor_static_target" not in text  # Task 2's distractor setting is not pick_place's
