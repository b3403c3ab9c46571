"""The scripts a GPU or full-size run depends on, run at tiny size on the CPU so that a refactor cannot break
them unseen: benchmarks/gpu_check.sh --tiny and benchmarks/fullsize_cpu.py (base, bundle)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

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

