"""A synthetic image-conditioned LeRobot dataset for policy tests and benchmarks (no simulator).

Each episode has a target drawn as a bright square in the ``front`` image (the only place it is
visible); the demonstrator moves the gantry toward it at a bounded speed, closes the gripper near
it. Static episodes keep the target fixed; dynamic ones move it once mid-episode (a perturbation),
the demonstrator reacting ``reaction_frames`` later. The sidecar marks the condition.

Usage:
    root = make_synthetic_dataset(tmp_path / "ds", n_static=8, n_dynamic=4, frames=60)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eventvla.episodes import EpisodeInfo, write_episode_infos
from eventvla.keys import ENV_STATE

NAMES = ["x", "y", "z", "gripper"]
TASK = "move to the target"


def _render(target: np.ndarray, state: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    front = np.full((size, size, 3), 40, np.uint8)
    wrist = np.full((size, size, 3), 60, np.uint8)

    def px(v):  # workspace [-0.5, 0.5] -> pixels
        return int(np.clip((v + 0.5) * (size - 1), 0, size - 1))

    tx, ty = px(target[0]), px(target[1])
    front[max(ty - 3, 0):ty + 4, max(tx - 3, 0):tx + 4] = (250, 60, 60)
    sx, sy = px(state[0]), px(state[1])
    front[max(sy - 1, 0):sy + 2, max(sx - 1, 0):sx + 2] = (60, 200, 250)
    # The wrist camera sees the offset to the target (a cue that grows as the target is approached).
    d = np.clip(target[:2] - state[:2], -0.5, 0.5)
    wx, wy = px(d[0]), px(d[1])
    wrist[max(wy - 2, 0):wy + 3, max(wx - 2, 0):wx + 3] = (250, 250, 60)
    return front, wrist


def make_synthetic_dataset(root: Path | str, n_static: int, n_dynamic: int, frames: int = 90, fps: int = 30,
                           image_size: int = 64, seed: int = 0, speed_per_frame: float = 0.02,
                           reaction_frames: int = 6, environment_state: bool = False) -> Path:
    """Writes a LeRobot v3 dataset (images, not videos) plus the eventvla sidecar; returns ``root``.

    With ``environment_state``, the target's xy is also written as ``observation.environment_state``
    (the privileged state an auxiliary loss regresses)."""
    from eventvla.lerobot_datasets import create_lerobot_dataset

    root = Path(root)
    features = {
        "observation.images.front": {"dtype": "image", "shape": (image_size, image_size, 3),
                                     "names": ["height", "width", "channels"]},
        "observation.images.wrist": {"dtype": "image", "shape": (image_size, image_size, 3),
                                     "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (4,), "names": NAMES},
        "action": {"dtype": "float32", "shape": (4,), "names": NAMES},
        "event.perturbation": {"dtype": "int8", "shape": (1,), "names": None},
    }
    if environment_state:
        features[ENV_STATE] = {"dtype": "float32", "shape": (2,), "names": ["target_x", "target_y"]}
    ds = create_lerobot_dataset(repo_id=f"local/{root.name}", fps=fps, features=features, root=root,
                                robot_type="gantry", use_videos=False)
    rng = np.random.default_rng(seed)
    infos = []
    for ep in range(n_static + n_dynamic):
        dynamic = ep >= n_static
        target = np.r_[rng.uniform(-0.4, 0.4, 2), 0.05]
        state = np.r_[rng.uniform(-0.4, 0.4, 2), 0.2, 1.0].astype(np.float64)
        jump = int(rng.integers(frames // 3, frames // 2)) if dynamic else -1
        goal = target.copy()
        perturbed = []
        for t in range(frames):
            if t == jump:
                target = np.r_[np.clip(target[:2] + rng.choice([-1, 1], 2) * rng.uniform(0.2, 0.35, 2), -0.45, 0.45), 0.05]
                perturbed.append(t)
            if jump >= 0 and t == jump + reaction_frames:
                goal = target.copy()
            delta = goal - state[:3]
            step = delta * min(1.0, speed_per_frame / max(np.linalg.norm(delta), 1e-9))
            near = np.linalg.norm(delta) < 0.03
            action = np.r_[state[:3] + step, 0.0 if near else 1.0].astype(np.float32)
            front, wrist = _render(target, state, image_size)
            frame = {"observation.images.front": front, "observation.images.wrist": wrist,
                     "observation.state": state.astype(np.float32), "action": action,
                     "event.perturbation": np.array([int(t == jump)], np.int8), "task": TASK}
            if environment_state:
                frame[ENV_STATE] = target[:2].astype(np.float32)
            ds.add_frame(frame)
            state = np.r_[action[:3], state[3] + 0.5 * (action[3] - state[3])]
        ds.save_episode()
        infos.append(EpisodeInfo(episode_index=ep, task="reach", instruction=TASK,
                                 condition="dynamic" if dynamic else "static", num_frames=frames,
                                 perturbation_frames=tuple(perturbed),
                                 perturbation_kinds=("target_moved",) * len(perturbed), source="synthetic"))
    ds.finalize()
    write_episode_infos(root, infos)
    return root
