"""The scripts a GPU or full-size run depends on, run at tiny size on the CPU so that a refactor cannot break
them unseen: benchmarks/gpu_check.sh --tiny and benchmarks/fullsize_cpu.py (base, bundle)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
ENV = {"HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "OMP_NUM_THREADS": "2", "PATH": "/usr/bin:/bin",
       "MUJOCO_GL": "egl", "EVENTVLA_PYTHON": sys.executable}


def test_gpu_check_runs_every_check_at_tiny_size_and_prints_one_json_document(tmp_path):
    res = subprocess.run([str(ROOT / "benchmarks/gpu_check.sh"), "--tiny", "--work", str(tmp_path)],
                         capture_output=True, text=True, env=ENV, timeout=400)
    doc = json.loads(res.stdout)  # stdout is exactly one JSON document; progress goes to stderr
    failed = {k: v.get("stderr_tail", v.get("error")) for k, v in doc["checks"].items() if not v["ok"]}
    assert res.returncode == 0 and doc["ok"], failed
    assert set(doc["checks"]) == {"bf16_feature_equality", "policy", "bundle_estimator", "build_events"}
    policy = doc["checks"]["policy"]["result"]
    for key in ("chunk_latency_b1", "chunk_latency_b8", "rtc_chunk_latency_b1", "vision_features_b32"):
        assert policy[key]["median_ms"] > 0
    assert policy["lora_train"]["steps_per_s"] > 0 and policy["lora_train"]["trainable_parameters"] > 0
    assert doc["checks"]["bundle_estimator"]["result"]["runs"][0]["bundle_estimator"]["hz"] > 0
    events = doc["checks"]["build_events"]["result"]
    assert events["runs"] and events["runs"][0]["anchors"] > 0 and events["runs"][0]["fast_anchors_per_s"] > 0
    assert doc["anchors"]["estimator_hz_rtx3090_paper"] == 15


@pytest.mark.slow  # the fullsize pipeline's test (make test-slow) runs the same script's every part once more
def test_fullsize_probe_builds_checks_the_feature_hook_saves_and_reloads_at_tiny_size(tmp_path):
    from eventvla.policy.synthetic import make_synthetic_dataset

    dataset = make_synthetic_dataset(tmp_path / "ds", n_static=1, n_dynamic=0, frames=55)
    cmd = [sys.executable, str(ROOT / "benchmarks/fullsize_cpu.py"), "base", "--variant", "tiny",
           "--dataset", str(dataset), "--out", str(tmp_path / "probe")]
    first = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=300)
    assert first.returncode == 0, first.stderr[-2000:]
    built = json.loads((tmp_path / "probe" / "base.json").read_text())
    assert built["feature_hook"]["equal"] and built["chunk_finite"] and "build_s" in built
    assert 0 < built["lora_trainable_parameters"] < built["parameters"]
    assert built["checkpoint_bytes"] > 4 * built["parameters"]  # float32 weights on disk
    again = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=300)  # resumes: loads, no rebuild
    assert again.returncode == 0, again.stderr[-2000:]
    loaded = json.loads((tmp_path / "probe" / "base.json").read_text())
    assert "loaded_s" in loaded and "build_s" not in loaded
    assert loaded["parameters"] == built["parameters"]


def _teleop_record(tmp_path: Path, seed: int) -> Path:
    """A static pick_place trial record of the scripted operator: the fields grasp_replay reads."""
    from eventvla.sim.teleop import ScriptedTeleop
    from eventvla.sim.world import World, WorldConfig

    cfg = WorldConfig(task="pick_place", condition="static", seed=seed, time_limit_s=12.0)
    actions = []
    with World(cfg, lazy_images=True) as world:
        obs, teleop = world.reset(), ScriptedTeleop(world, seed=seed)
        while not world.done:
            actions.append(teleop.act(obs).tolist())
            obs = world.step(np.asarray(actions[-1]))
        stages = world.stages()
    folder = tmp_path / "bench" / "trials" / "gap45" / "static_obstacle"
    folder.mkdir(parents=True)
    record = {"task": "pick_place", "condition": "static", "setting": "static_obstacle", "trial": 0, "seed": seed,
              "time_limit_s": 12.0, "actions": actions, "stages": stages,
              "chunks": [{"arrival_tick": 5, "rejected": None}, {"arrival_tick": 55, "rejected": None}]}
    (folder / "trial_0000.json").write_text(json.dumps(record))
    return folder / "trial_0000.json"


def test_grasp_replay_finds_the_operators_close_beside_the_cube_and_refuses_a_dynamic_trial(tmp_path):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import grasp_replay

    path = _teleop_record(tmp_path, seed=3)
    record = json.loads(path.read_text())
    assert record["stages"]["pick"]  # the operator picks this layout
    row = grasp_replay.replay_trial(record)
    assert row["pick"] and row["replay_agrees"] and row["close_tick"] is not None and row["offset_mm"] < 20.0
    assert row["chunk"] == (1 if row["close_tick"] < 55 else 2)
    out = grasp_replay.main(["--bench", str(tmp_path / "bench"), "--methods", "gap45", "--out", str(tmp_path / "g.json")])
    assert out["gap45"]["pick"] == 1 and json.loads((tmp_path / "g.json").read_text()) == out
    never_closed = grasp_replay.replay_trial(dict(record, actions=[a[:3] + [1.0] for a in record["actions"]]))
    assert never_closed["close_tick"] is None and not never_closed["replay_agrees"]  # it picks nothing
    with pytest.raises(SystemExit, match="static pick_place"):
        grasp_replay.replay_trial(dict(record, condition="dynamic"))
