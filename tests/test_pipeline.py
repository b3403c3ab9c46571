"""The smoke preset of the embedded pipeline (about 2 minutes on 2 cores), end to end through the real
CLI, then its rerun, which must skip every stage."""

import json
import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
STAGES = ("base-record", "base-import", "train-base", "record", "import", "finetune", "build-events",
          "train-decoder", "calibrate", "export", "benchmark", "benchmark-expert")


def test_smoke_pipeline_runs_to_the_report_and_a_rerun_skips_every_stage(smoke_run):
    run, env = smoke_run.run, smoke_run.env
    assert smoke_run.returncode == 0, smoke_run.stdout[-3000:] + smoke_run.stderr[-3000:]
    timed = [line.split("\t")[0] for line in (run / "timings.tsv").read_text().splitlines()]
    assert timed == list(STAGES)
    for marker in ("dataset/_SUCCESS", "finetune/_SUCCESS", "events/_SUCCESS", "decoder/_SUCCESS",
                   "calibration/_SUCCESS", "bundle/_SUCCESS", "benchmark/_SUCCESS", "benchmark_expert/_SUCCESS",
                   "thresholds.json"):
        assert (run / marker).exists(), marker
    report = (run / "report.md").read_text()
    for section in ("Stage wall times", "Import", "Event decoder", "Thresholds", "Closed-loop benchmark"):
        assert section in report
    assert "| train-decoder |" in report
    results = json.loads((run / "benchmark" / "results.json").read_text())
    assert set(results["cells"]) == {"sync", "gap5", "event", "event_featdist"} and results["chunk_source"] == "policy"
    assert results["cells"]["event_featdist"]["dynamic_obstacle"]["detection"] is not None
    # distractors through the whole chain: recorded and imported as distractors, a benchmark setting of their own
    sidecar = [json.loads(line) for line in (run / "dataset/meta/eventvla_episodes.jsonl").read_text().splitlines()]
    assert sum(bool(e.get("distractor_frames")) for e in sidecar) == 2  # one static distractor demo per task
    assert results["cells"]["event"]["distractor_static_obstacle"]["detection"]["perturbations"] == 0
    assert "| Ours (event) |" in (run / "benchmark" / "distractors.md").read_text()
    # the robustness table of the preset: the event scheduler with and without the adaptive margin, spikes
    robust = results["robustness"]["cells"]["spikes"]
    assert set(robust) == {"event", "event_adaptive"} and robust["event"]["dynamic_obstacle"]["nonfinite_trials"] == 0
    assert "| Event, adaptive margin | spikes |" in (run / "benchmark" / "robustness.md").read_text()
    expert = json.loads((run / "benchmark_expert" / "results.json").read_text())
    assert expert["chunk_source"] == "expert" and set(expert["cells"]) == {"gap45", "event_featdist", "event_oracle"}
    assert "with the expert's chunks" in report
    thresholds = json.loads((run / "thresholds.json").read_text())
    assert set(thresholds["tasks"]) == {"pick_place", "moving_target"}
    assert set(thresholds["featdist"]["tasks"]) == {"pick_place", "moving_target"}
    assert "Estimators side by side" in report

    again = subprocess.run([REPO / "pipelines/embedded.sh", "smoke", run], capture_output=True, text=True,
                           env=env, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    for stage in STAGES:
        assert f"[{stage}] done already" in again.stdout
    assert (run / "timings.tsv").read_text().count("\n") == len(STAGES)  # nothing ran twice


FULLSIZE_STAGES = ("record", "import", "base-pi05", "finetune-pi05", "base-shallow", "activations", "finetune",
                   "build-events",
                   "events-literal", "events-check", "train-decoder", "calibrate", "export", "bundle-cpu",
                   "lerobot-policy", "rollout", "replay")


@pytest.mark.slow
def test_fullsize_pipeline_runs_every_stage_at_tiny_size(tmp_path):
    # pipelines/fullsize_cpu.sh with both variants tiny (about 3 minutes): every stage, its arguments and
    # its report, which the full-size run (an hour) would otherwise be the first to exercise.
    run = tmp_path / "run"
    env = {**os.environ, "FULLSIZE_VARIANTS": "tiny tiny", "EVENTVLA": str(REPO / ".venv/bin/eventvla")}
    res = subprocess.run([REPO / "pipelines/fullsize_cpu.sh", run], capture_output=True, text=True, env=env,
                         timeout=1500)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    rows = [line.split("\t") for line in (run / "timings.tsv").read_text().splitlines()]
    assert [r[0] for r in rows] == list(FULLSIZE_STAGES)
    assert all(len(r) == 3 and int(r[2]) > 0 for r in rows)  # seconds and peak RSS of every stage
    doc = json.loads((run / "fullsize.json").read_text())
    assert doc["events_check"]["equal"] and doc["base_pi05"]["feature_hook"]["equal"]
    assert doc["bundle"]["estimator_hz"] > 0 and doc["bundle"]["bundle_bytes"] > 0
    assert doc["activations"]["saved_bytes_checkpointing"] < doc["activations"]["saved_bytes_plain"]
    assert json.loads((run / "rollout" / "rollout.json").read_text())["outcome"]["ticks"] > 0
    assert json.loads((run / "replay" / "summary.json").read_text())["per_trial"][0]["inferences"] >= 1
    assert "| finetune-pi05 |" in (run / "fullsize.md").read_text()
