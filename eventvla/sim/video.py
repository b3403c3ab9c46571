"""``eventvla sim video``: mp4 clips of scripted teleop episodes, one per task and condition.

Each frame is the scene camera, with the wrist camera beside it; for half a second after each
perturbation a red bar along the top marks the event. Written with PyAV (H.264, yuv420p) under a
temporary name and renamed.

Usage:
    paths = render_videos(VideoConfig(output_dir="runs/sim/videos", seed=3))
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from eventvla.errors import UsageError
from eventvla.io import atomic_path
from eventvla.sim.record import _choices
from eventvla.sim.scene import CONDITIONS, CONTROL_HZ, LAYOUTS, TASKS


@dataclass(frozen=True)
class VideoConfig:
    """What ``eventvla sim video`` renders.

    Attributes:
        output_dir: Folder of the clips ``<task>_<condition>_ep<seed:06d>.mp4``.
        task: ``pick_place``, ``moving_target`` or ``all``.
        condition: ``static``, ``dynamic`` or ``all``.
        seed: Episode seed (the same seed gives the same layout as ``sim record``).
        image_size: Pixels of each camera view.
        wrist: Put the wrist camera beside the scene camera.
        layout: ``default`` or ``wide``.
        reaction_delay_s: The scripted operator's reaction delay.
        crf: H.264 quality (lower is better).
    """

    output_dir: str = "runs/sim/videos"
    task: str = "all"
    condition: str = "all"
    seed: int = 0
    image_size: int = 256
    wrist: bool = True
    layout: str = "default"
    reaction_delay_s: float = 0.3
    crf: int = 23


def episode_frames(task: str, condition: str, seed: int, image_size: int, wrist: bool = True,
                   layout: str = "default", reaction_delay_s: float = 0.3) -> tuple[list[np.ndarray], dict]:
    """Runs one teleop episode and returns its RGB frames and the world's stage checks."""
    from eventvla.sim.teleop import ScriptedTeleop
    from eventvla.sim.world import World, WorldConfig

    frames = []
    with World(WorldConfig(task=task, condition=condition, seed=seed, image_size=image_size, layout=layout)) as world:
        obs = world.reset()
        teleop = ScriptedTeleop(world, reaction_delay_s=reaction_delay_s, seed=seed)
        while True:
            views = [obs.images["front"], obs.images["wrist"]] if wrist else [obs.images["front"]]
            frame = np.concatenate(views, axis=1)
            if any(0 <= obs.t - p.t < 0.5 for p in world.perturbations):
                frame = frame.copy()
                frame[: max(image_size // 32, 2)] = (220, 30, 30)
            frames.append(frame)
            if world.done:
                break
            obs = world.step(teleop.act(obs))
        return frames, world.stages()


def write_mp4(path: Path | str, frames: list[np.ndarray], fps: int = CONTROL_HZ, crf: int = 23) -> Path:
    """Encodes RGB frames as H.264 mp4 (dimensions rounded down to even); atomic."""
    import av

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = (frames[0].shape[0] // 2) * 2, (frames[0].shape[1] // 2) * 2
    with atomic_path(path, keep_suffix=True) as tmp, av.open(str(tmp), "w") as container:
        stream = container.add_stream("libx264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.options = {"crf": str(crf)}
        for frame in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame[:h, :w]), format="rgb24")))
        container.mux(stream.encode(None))
    return path


def render_videos(cfg: VideoConfig) -> list[Path]:
    """Renders one clip per selected task and condition; returns their paths.

    Raises:
        ValueError: a config value is out of range (the message names the key).
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    if cfg.layout not in LAYOUTS:
        raise UsageError(f"config key 'layout': {cfg.layout!r}, expected one of {LAYOUTS}")
    if not 32 <= cfg.image_size <= 1024:
        raise UsageError(f"config key 'image_size': {cfg.image_size}, expected 32..1024")
    paths = []
    for task in _choices(cfg.task, TASKS, "task"):
        for condition in _choices(cfg.condition, CONDITIONS, "condition"):
            frames, _ = episode_frames(task, condition, cfg.seed, cfg.image_size, cfg.wrist, cfg.layout,
                                       cfg.reaction_delay_s)
            paths.append(write_mp4(Path(cfg.output_dir) / f"{task}_{condition}_ep{cfg.seed:06d}.mp4", frames,
                                   crf=cfg.crf))
    return paths


# ----------------------------------------------------------------------------- closed-loop trials


def _strip(record: dict, tick: int, width: int, height: int) -> np.ndarray:
    """The score strip up to ``tick``: score trace, threshold line, trigger and perturbation marks."""
    import cv2

    strip = np.full((height, width, 3), 24, np.uint8)
    scores = record["ticks"]["score"]
    n = max(len(scores), 1)
    thr = record["threshold"]
    top = max([s for s in scores if s is not None] + [thr or 0.0, 1e-6]) * 1.15

    def xy(i: int, s: float) -> tuple[int, int]:
        return int(i * (width - 1) / max(n - 1, 1)), int((height - 4) - s / top * (height - 8))

    for p in record["perturbations"]:
        i = int(round(p["t"] * record["scheduler"]["control_hz"]))
        if i <= tick:
            cv2.line(strip, (xy(i, 0)[0], 0), (xy(i, 0)[0], height - 1), (255, 150, 0), 1)
    for i, cause in enumerate(record["ticks"]["started"][: tick + 1]):
        if cause is not None:
            colour = (230, 40, 40) if cause == "event" else (120, 120, 120)
            x = xy(i, 0)[0]
            cv2.line(strip, (x, height - 10 if cause != "event" else 0), (x, height - 1), colour, 1)
    if thr is not None:
        y = xy(0, thr)[1]
        cv2.line(strip, (0, y), (width - 1, y), (240, 220, 60), 1)
    pts = [xy(i, s) for i, s in enumerate(scores[: tick + 1]) if s is not None]
    if len(pts) >= 2:
        cv2.polylines(strip, [np.array(pts, np.int32)], False, (80, 200, 255), 1, cv2.LINE_AA)
    cv2.putText(strip, f"{record['method']} t={tick / record['scheduler']['control_hz']:.1f}s", (3, 11),
                cv2.FONT_HERSHEY_SIMPLEX, 0.35, (230, 230, 230), 1, cv2.LINE_AA)
    # legend under the title: what each colour is
    labels = [("score", (80, 200, 255)), ("threshold", (240, 220, 60)), ("event start", (230, 40, 40)),
              ("gap start", (120, 120, 120)), ("perturbation", (255, 150, 0))]
    if thr is None:
        labels = [lb for lb in labels if lb[0] not in ("score", "threshold", "event start")]
    x = 3
    for text, colour in labels:
        (w, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.28, 1)
        if x + w > width - 2:
            break
        cv2.putText(strip, text, (x, 21), cv2.FONT_HERSHEY_SIMPLEX, 0.28, colour, 1, cv2.LINE_AA)
        x += w + 6
    return strip


def write_trial_video(path: Path | str, frames: list[np.ndarray], record: dict, opts: Any) -> Path:
    """Encodes the scene frames, upscaled to ``opts.size``, with the score strip under each frame."""
    import cv2

    out = []
    for tick, frame in enumerate(frames):
        big = cv2.resize(frame, (opts.size, opts.size), interpolation=cv2.INTER_NEAREST)
        out.append(np.concatenate([big, _strip(record, tick, opts.size, opts.strip_px)], axis=0))
    return write_mp4(path, out, fps=int(record["scheduler"]["control_hz"]), crf=opts.crf)
