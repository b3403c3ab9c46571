"""A dataset written the way ``lerobot-record`` writes one: lerobot's own ``LeRobotDataset.create``, then
``add_frame`` / ``save_episode`` per episode and ``finalize`` (an SO-100-like arm: 6 joints, two cameras
named as lerobot's examples name them, one task string per episode, no eventvla sidecar or columns).

The scene is a synthetic reach: a target square in the ``laptop`` image that the arm's first two
joints track; in the episodes given as ``moved`` the target jumps once, mid-episode.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

JOINTS = ["shoulder_pan.pos", "shoulder_lift.pos", "elbow_flex.pos", "wrist_flex.pos", "wrist_roll.pos", "gripper.pos"]
CAMERAS = ("laptop", "phone")
TASKS = ("Pick up the cube and place it in the bin", "Pick up the cube while someone moves the bin")


def record_dataset(root: Path, episodes: int = 6, frames: int = 40, moved: tuple[int, ...] = (4, 5), size: int = 32,
                   fps: int = 30, use_videos: bool = False, seed: int = 0) -> Path:
    """Writes the dataset at ``root`` (must not exist) with lerobot's API; returns ``root``. Episodes in
    ``moved`` get the second task string, the others the first."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        **{f"observation.images.{cam}": {"dtype": "video" if use_videos else "image", "shape": (size, size, 3),
                                         "names": ["height", "width", "channels"]} for cam in CAMERAS},
        "observation.state": {"dtype": "float32", "shape": (len(JOINTS),), "names": JOINTS},
        "action": {"dtype": "float32", "shape": (len(JOINTS),), "names": JOINTS},
    }
    ds = LeRobotDataset.create(f"local/{root.name}", fps, features=features, root=root, robot_type="so100_follower",
                               use_videos=use_videos, video_backend="pyav")
    rng = np.random.default_rng(seed)
    for ep in range(episodes):
        target = rng.uniform(-0.8, 0.8, 2)
        state = np.r_[rng.uniform(-0.8, 0.8, 2), rng.uniform(-0.2, 0.2, 3), 0.5].astype(np.float32)
        for t in range(frames):
            if ep in moved and t == frames // 2:
                target = np.clip(-target + rng.uniform(-0.2, 0.2, 2), -0.9, 0.9)
            action = state.copy()
            action[:2] += np.clip(target - state[:2], -0.05, 0.05)
            action[5] = 0.0 if np.linalg.norm(target - state[:2]) < 0.1 else 0.5
            images = {}
            for k, cam in enumerate(CAMERAS):
                img = np.full((size, size, 3), 30 + 20 * k, np.uint8)
                x, y = ((target if k == 0 else state[:2]) + 1) / 2 * (size - 1)
                img[max(int(y) - 2, 0):int(y) + 3, max(int(x) - 2, 0):int(x) + 3] = (230, 60, 40)
                images[f"observation.images.{cam}"] = img
            ds.add_frame({**images, "observation.state": state, "action": action.astype(np.float32),
                          "task": TASKS[ep in moved]})
            state = action.astype(np.float32)
        ds.save_episode()
    ds.finalize()
    return root


def write_v21_dataset(root: Path, episodes: int = 2, frames: int = 10, fps: int = 30) -> Path:
    """A LeRobot v2.1 dataset as lerobot 0.3 wrote one (``codebase_version`` v2.1, one Parquet file per
    episode, JSON Lines metadata; state and action only), which lerobot 0.7's v3 reader refuses."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    vec = {"dtype": "float32", "shape": [len(JOINTS)], "names": JOINTS}
    scalar = {"dtype": "int64", "shape": [1], "names": None}
    features = {"observation.state": vec, "action": vec, "timestamp": {"dtype": "float32", "shape": [1], "names": None},
                "frame_index": scalar, "episode_index": scalar, "index": scalar, "task_index": scalar}
    (root / "meta").mkdir(parents=True)
    (root / "data" / "chunk-000").mkdir(parents=True)
    info = {"codebase_version": "v2.1", "robot_type": "so100_follower", "total_episodes": episodes,
            "total_frames": episodes * frames, "total_tasks": 1, "total_videos": 0, "total_chunks": 1,
            "chunks_size": 1000, "fps": fps, "splits": {"train": f"0:{episodes}"},
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": None, "features": features}
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": TASKS[0]}) + "\n")
    lines, stats = [], []
    rng = np.random.default_rng(0)
    for ep in range(episodes):
        state = rng.uniform(-1, 1, (frames, len(JOINTS))).astype(np.float32)
        table = pa.table({"observation.state": list(state), "action": list(state),
                          "timestamp": np.arange(frames, dtype=np.float32) / fps,
                          "frame_index": np.arange(frames), "episode_index": np.full(frames, ep),
                          "index": np.arange(frames) + ep * frames, "task_index": np.zeros(frames, np.int64)})
        pq.write_table(table, root / "data" / "chunk-000" / f"episode_{ep:06d}.parquet")
        lines.append(json.dumps({"episode_index": ep, "tasks": [TASKS[0]], "length": frames}))

        def describe(x):
            x = np.asarray(x, np.float64).reshape(len(x), -1)
            return {"min": x.min(0).tolist(), "max": x.max(0).tolist(), "mean": x.mean(0).tolist(),
                    "std": x.std(0).tolist(), "count": [len(x)]}

        stats.append(json.dumps({"episode_index": ep, "stats": {k: describe(table[k].to_pylist()) for k in table.column_names}}))
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    (root / "meta" / "episodes_stats.jsonl").write_text("\n".join(stats) + "\n")
    return root
