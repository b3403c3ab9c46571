"""The expert chunk source and the perturbation oracle in the real world, through the same Runtime,
schedulers and sim clock as the policy: deterministic trials, the expert completes the tasks, and
the oracle's trigger ticks follow the world's perturbation times by the two-evaluation rule."""

import json

import numpy as np
import pytest
from replay_fixtures import run_dir  # noqa: F401  (session fixture)

from eventvla.sim.benchmark import BenchmarkConfig, benchmark
from eventvla.sim.closed_loop import Replayer
from eventvla.sim.trials import trial_path


@pytest.fixture(scope="module")
def expert(run_dir):  # noqa: F811
    return Replayer(run_dir / "bundle", run_dir / "finetune/final", chunk_source="expert")


def test_expert_trials_are_deterministic_and_complete_the_static_task(expert):
    one = expert.run_trial("gap5", "static_obstacle", trial=0, seed=3)
    two = expert.run_trial("gap5", "static_obstacle", trial=0, seed=3)
    assert json.dumps(one, sort_keys=True) == json.dumps(two, sort_keys=True)
    assert one["chunk_source"] == "expert" and one["stages"] == {"pick": True, "avoid": True, "place": True,
                                                                  "full": True}
    assert one["accounting"]["starved_ticks"] == 0 and one["done"] and one["steps"] < 360


def test_a_long_gap_misses_the_moving_obstacle_and_the_oracle_reacts(expert):
    gap45 = expert.run_trial("gap45", "dynamic_obstacle", trial=0, seed=0)
    oracle = expert.run_trial("event_oracle", "dynamic_obstacle", trial=0, seed=0)
    assert gap45["perturbations"] and gap45["obstacle_contact"] and not gap45["stages"]["full"]
    assert oracle["stages"]["full"] and not oracle["obstacle_contact"]
    assert oracle["estimator"] == "perturbation_oracle" and oracle["threshold"] == 0.5


def test_oracle_trigger_ticks_follow_the_perturbation_times(expert):
    rec = expert.run_trial("event_oracle", "dynamic_obstacle", trial=0, seed=0)
    hz = rec["scheduler"]["control_hz"]
    intervals = [(p["t"], p["t"] + p.get("duration_s", 0.0)) for p in rec["perturbations"]]
    assert intervals
    scores, started = rec["ticks"]["score"], rec["ticks"]["started"]
    anchor, run, expected = None, 0, []
    for tick, (score, cause) in enumerate(zip(scores, started, strict=True)):
        if score is not None:
            # 1 exactly when a perturbation overlaps (anchor's observation, now] (times rounded to 1e-6)
            want = any(a <= tick / hz + 1e-6 and b > anchor + 1e-6 for a, b in intervals)
            assert score == float(want), (tick, score)
            run = run + 1 if score else 0
            if run == 2:
                expected.append(tick)
        if cause is not None:
            anchor, run = tick / hz, 0
    events = [c["start_tick"] for c in rec["chunks"] if c["cause"] == "event"]
    assert events == expected and events
    # the first event: two evaluations (every 2nd tick) after the hand appears
    first = round(rec["perturbations"][0]["t"] * hz)
    assert events[0] - first in (2, 3)


def test_expert_benchmark_labels_its_tables_and_records_the_source(run_dir, tmp_path):  # noqa: F811
    cfg = BenchmarkConfig(bundle_dir=str(run_dir / "bundle"), policy_dir=str(run_dir / "finetune/final"),
                          output_dir=str(tmp_path / "b"), methods=["rtc", "event_oracle"],
                          settings=["moving_target_static"], trials=1, time_limit_s=1.5, workers=1,
                          chunk_source="expert")
    results = benchmark(cfg)
    assert results["chunk_source"] == "expert"
    rec = json.loads(trial_path(tmp_path / "b" / "trials", "rtc", "moving_target_static", 0).read_text())
    assert rec["chunk_source"] == "expert" and np.isfinite(rec["actions"]).all()
    table = (tmp_path / "b" / "task2.md").read_text()
    assert "[expert chunks]" in table and "RTC (schedule only, no guidance)" in table and "Static target" in table
    # the same folder with the policy's chunks is another experiment: resume refuses it
    with pytest.raises(ValueError, match="other parameters"):
        benchmark(BenchmarkConfig(**{**cfg.__dict__, "chunk_source": "policy"}))
