"""Factories for the events tests: a tiny LeRobot v3 dataset with the eventvla sidecar, a tiny policy.

Imported by the test modules of this folder (pytest puts the folder on sys.path).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eventvla.episodes import EpisodeInfo, write_episode_infos

CAMERAS = ("observation.images.front", "observation.images.wrist")
IMAGE_SIZE = 64


def make_dataset(root: Path, lengths=(16, 18, 15), conditions=None, sidecar: bool = True, seed: int = 0) -> Path:
    """A LeRobotDataset (images, not videos) with episodes of the given lengths; returns its root.

    The scene is a moving bright square (front) and a drifting gradient (wrist), so frames differ;
    actions are a smooth random walk in x y z plus a gripper in 0..1.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        **{c: {"dtype": "image", "shape": (IMAGE_SIZE, IMAGE_SIZE, 3), "names": ["height", "width", "channels"]}
           for c in CAMERAS},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": ["x", "y", "z", "gripper"]},
        "action": {"dtype": "float32", "shape": (4,), "names": ["x", "y", "z", "gripper"]},
        "event.perturbation": {"dtype": "int8", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create("local/events_test", fps=30, features=features, root=root, use_videos=False)
    rng = np.random.default_rng(seed)
    conditions = conditions or ["static" if i % 2 == 0 else "dynamic" for i in range(len(lengths))]
    infos = []
    for ep, (length, condition) in enumerate(zip(lengths, conditions, strict=True)):
        steps = rng.normal(0, 0.02, (length, 4)).astype(np.float32)
        actions = np.cumsum(steps, axis=0)
        actions[:, 3] = (np.arange(length) > length // 2).astype(np.float32)
        perturb = length // 3 if condition == "dynamic" else -1
        for t in range(length):
            front = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
            x = (4 * t + 7 * ep) % (IMAGE_SIZE - 8)
            front[20:28, x:x + 8] = 255
            wrist = np.full((IMAGE_SIZE, IMAGE_SIZE, 3), (10 * t + 30 * ep) % 256, dtype=np.uint8)
            state = actions[max(t - 1, 0)].copy()
            ds.add_frame({CAMERAS[0]: front, CAMERAS[1]: wrist, "observation.state": state,
                          "action": actions[t], "event.perturbation": np.array([int(t == perturb)], dtype=np.int8),
                          "task": "pick the cube and place it on the plate"})
        ds.save_episode()
        infos.append(EpisodeInfo(episode_index=ep, task="pick_place", instruction="pick the cube and place it on the plate",
                                 condition=condition, num_frames=length,
                                 perturbation_frames=(perturb,) if perturb >= 0 else ()))
    ds.finalize()
    if sidecar:
        write_episode_infos(root, infos)
    return root


def policy_stats(meta) -> dict:
    """Normalisation stats for a policy from a dataset's metadata (absolute stats reused as relative ones:
    fine for random weights, which is all these factories build)."""
    from eventvla.policy.adapter import ABS_ACTION_STATS

    stats = {k: {s: np.asarray(v) for s, v in d.items() if s in ("q01", "q99", "mean", "std", "min", "max")}
             for k, d in meta.stats.items() if k in ("observation.state", "action")}
    stats[ABS_ACTION_STATS] = stats["action"]
    return stats


def make_policy(out_dir: Path, dataset_root: Path, chunk_size: int = 12, seed: int = 0,
                num_inference_steps: int = 3) -> Path:
    """A randomly initialised tiny policy for the dataset, saved as a checkpoint ``load_policy`` accepts."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from eventvla.policy.adapter import build_policy, save_policy
    from eventvla.policy.variants import PolicyConfig

    meta = LeRobotDataset("local/events_test", root=dataset_root).meta
    stats = policy_stats(meta)
    pcfg = PolicyConfig(variant="tiny", chunk_size=chunk_size, image_size=56, num_inference_steps=num_inference_steps,
                        tokenizer_max_length=48, device="cpu")
    handle = build_policy(pcfg, meta.features, stats, seed=seed, device="cpu")
    return save_policy(handle, out_dir)


H, D = 12, 3
#: Episode lengths of the shared tiny dataset: three labelled episodes and one shorter than H.
LENGTHS = (16, 19, 14, 9)


_SHARED: dict[str, Path] = {}


def shared_dataset(tmp_path_factory) -> Path:
    """The tiny dataset, built once per test session (test modules wrap it in their own fixtures)."""
    if "dataset" not in _SHARED:
        _SHARED["dataset"] = make_dataset(tmp_path_factory.mktemp("events") / "dataset", lengths=LENGTHS)
    return _SHARED["dataset"]


def shared_checkpoint(tmp_path_factory) -> Path:
    """A tiny random policy with H = 12 for the shared dataset, saved once per test session."""
    if "checkpoint" not in _SHARED:
        _SHARED["checkpoint"] = make_policy(tmp_path_factory.mktemp("events") / "policy",
                                            shared_dataset(tmp_path_factory), chunk_size=H)
    return _SHARED["checkpoint"]
