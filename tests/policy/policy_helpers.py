"""Helpers of the policy tests: synthetic features, stats and frames for a tiny pi05 (no dataset)."""

import numpy as np
import torch

CAMS = ("observation.images.front", "observation.images.wrist")
NAMES = ["x", "y", "z", "gripper"]
FEATURES = {
    **{c: {"dtype": "image", "shape": (64, 64, 3), "names": ["height", "width", "channels"]} for c in CAMS},
    "observation.state": {"dtype": "float32", "shape": (4,), "names": NAMES},
    "action": {"dtype": "float32", "shape": (4,), "names": NAMES},
}


def synthetic_stats():
    lo, hi = np.array([-0.5, -0.4, 0.0, 0.0]), np.array([0.5, 0.4, 0.3, 1.0])
    rel = {"q01": -0.1 * np.ones(4), "q99": 0.1 * np.ones(4), "mean": np.zeros(4), "std": np.ones(4),
           "min": -np.ones(4), "max": np.ones(4)}
    absolute = {"q01": lo, "q99": hi, "mean": (lo + hi) / 2, "std": np.ones(4), "min": lo, "max": hi}
    from eventvla.policy.adapter import ABS_ACTION_STATS

    return {"observation.state": absolute, "action": rel, ABS_ACTION_STATS: absolute}


def frames(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [{**{c: torch.rand(3, 64, 64, generator=g) for c in CAMS},
             "observation.state": torch.rand(4, generator=g) * 0.6 - 0.3,
             "task": "pick the cube and place it on the plate"} for _ in range(n)]
