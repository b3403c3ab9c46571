"""Fixtures of the runtime tests: a run folder with a tiny random-init policy (via the adapter), a
random-init decoder, thresholds.json, and the bundle exported from them (built once per session;
another with an 84 px policy for the rollout-replay equality)."""

import numpy as np
import pytest
import torch

from eventvla.events.decoder import DecoderConfig, EventDecoder, save_decoder
from eventvla.export import ExportConfig, export_bundle
from eventvla.io import atomic_write_json
from eventvla.policy.adapter import ABS_ACTION_STATS, build_policy, save_policy
from eventvla.policy.variants import PolicyConfig

NAMES = ["x", "y", "z", "gripper"]
# 64 px cameras and a 56 px policy: the bundle must resize exactly like the policy does
FEATURES = {**{c: {"dtype": "image", "shape": (64, 64, 3), "names": ["height", "width", "channels"]}
               for c in ("observation.images.front", "observation.images.wrist")},
            "observation.state": {"dtype": "float32", "shape": (4,), "names": NAMES},
            "action": {"dtype": "float32", "shape": (4,), "names": NAMES}}
THRESHOLDS = {"percentile": 90, "consecutive": 2, "tasks": {
    "pick_place": {"threshold": 0.075, "n_static_pairs": 10},
    "moving_target": {"threshold": 0.02, "n_static_pairs": 8}},
    # the training-free trigger (event_featdist): its own threshold and cameras per task
    "featdist": {"tasks": {"pick_place": {"threshold": 0.3, "cameras": ["observation.images.front"]},
                           "moving_target": {"threshold": 0.2, "cameras": ["observation.images.front",
                                                                           "observation.images.wrist"]}}}}


def _stats():
    lo, hi = np.array([-0.5, -0.4, 0.0, 0.0]), np.array([0.5, 0.4, 0.3, 1.0])
    rel = {"q01": -0.1 * np.ones(4), "q99": 0.1 * np.ones(4), "mean": np.zeros(4), "std": np.ones(4),
           "min": -np.ones(4), "max": np.ones(4)}
    absolute = {"q01": lo, "q99": hi, "mean": (lo + hi) / 2, "std": np.ones(4), "min": lo, "max": hi}
    return {"observation.state": absolute, "action": rel, ABS_ACTION_STATS: absolute}


def build_run(root, image_size=56):
    """The run folder under ``root``: the tiny policy resizing the 64 px cameras to ``image_size``, its
    random-init decoder, thresholds.json and the bundle."""
    pcfg = PolicyConfig(variant="tiny", device="cpu", num_inference_steps=2, image_size=image_size)
    policy = build_policy(pcfg, FEATURES, _stats(), seed=0)
    save_policy(policy, root / "finetune" / "final")
    n, t, w = policy.feature_shape
    torch.manual_seed(1)
    dcfg = DecoderConfig(n_cams=n, tokens=t, width=w, pool_grid=2, score_scale=0.05)
    save_decoder(EventDecoder(dcfg), dcfg, root / "decoder", metadata={"note": "random init"})
    atomic_write_json(root / "thresholds.json", THRESHOLDS)
    export_bundle(ExportConfig(run_dir=str(root), policy_dir=str(root / "finetune/final"),
                               decoder_dir=str(root / "decoder"), thresholds=str(root / "thresholds.json"),
                               output_dir=str(root / "bundle")))
    return root


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory):
    return build_run(tmp_path_factory.mktemp("run"))


@pytest.fixture(scope="session")
def upsampling_run_dir(tmp_path_factory):
    """The run folder with an 84 px policy (the default preset's ``policy.image_size``): its bilinear
    resize up from the 64 px frames rounds differently on 1 and 2 torch threads (56 px does not)."""
    return build_run(tmp_path_factory.mktemp("run84"), image_size=84)
