"""Import speed of ``eventvla import-logs`` against its two unavoidable parts, run side by side:

* bare decode: every message of the mapped topics read from the MCAP files (mcap-ros2-support) and
  every JPEG decoded (OpenCV), with nothing else;
* LeRobot's own write of the same frames: ``LeRobotDataset.create`` + ``add_frame`` + ``save_episode``
  + ``finalize`` of frames already in memory.

Reports import time / (bare decode + LeRobot write) (target <= 1.5) and the speed-up of 2 decode
workers over 1, for the full import and for a dry run (decode + resample only). Logs are synthetic sim-format MCAP files (eventvla.ingest.synthetic).

Usage:
    OMP_NUM_THREADS=2 HF_HUB_OFFLINE=1 .venv/bin/python benchmarks/ingest_speed.py --episodes 6 --seconds 4
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path


def make_logs(root: Path, episodes: int, seconds: float, image: int) -> list[Path]:
    from eventvla.ingest.synthetic import sim_messages, write_log

    paths = []
    for seed in range(episodes):
        msgs = sim_messages(seed=seed, duration_s=seconds, image_hw=(image, image))
        paths.append(write_log(root / "logs" / "pick_place" / "dynamic" / f"ep{seed:06d}.mcap", msgs,
                               chunk_bytes=1 << 20))
    return paths


def bare_decode(paths: list[Path], topics: set[str]) -> int:
    import cv2
    import numpy as np
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    n = 0
    for path in paths:
        with open(path, "rb") as f:
            for _, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                    topics=list(topics), log_time_order=False):
                if channel.topic.startswith("/camera/"):
                    cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
                n += 1
    return n


def lerobot_write(root: Path, cfg, episodes, names) -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from eventvla.ingest.importer import add_episode, features

    ds = LeRobotDataset.create(cfg.repo_id, cfg.topic_map.fps, features(cfg, names), root=root,
                               robot_type=cfg.topic_map.robot_type, use_videos=cfg.use_videos)
    for ep in episodes:
        add_episode(ds, ep)
    ds.finalize()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--seconds", type=float, default=4.0, help="length of each episode (s)")
    parser.add_argument("--image", type=int, default=128, help="recorded image size (px, square)")
    parser.add_argument("--videos", action="store_true", help="store videos (AV1) instead of PNG images")
    args = parser.parse_args()

    import lerobot.datasets.lerobot_dataset  # noqa: F401  (import cost outside every timing)

    from eventvla.config import load_config
    from eventvla.ingest import ImportConfig, import_logs
    from eventvla.ingest.decode import decode_log

    tmp = Path(tempfile.mkdtemp(prefix="ingest_speed_"))
    try:
        paths = make_logs(tmp, args.episodes, args.seconds, args.image)
        base = [f"inputs=[{','.join(map(str, paths))}]", f"use_videos={str(args.videos).lower()}"]
        cfg = load_config("import_logs", ImportConfig, [*base, f"output_dir={tmp / 'w'}", "workers=1"])
        topics = {c.topic for c in cfg.topic_map.cameras.values()} | {cfg.topic_map.state.topic,
                                                                        cfg.topic_map.action.topic}
        t = {}
        start = time.perf_counter()
        n_msgs = bare_decode(paths, topics)
        t["bare_decode_s"] = time.perf_counter() - start
        results = [decode_log(p, cfg) for p in paths]
        episodes = [ep for r in results for ep in r.episodes]
        start = time.perf_counter()
        lerobot_write(tmp / "lerobot_only", cfg, episodes, results[0].names)
        t["lerobot_write_s"] = time.perf_counter() - start
        for workers in (1, 2):
            for dry in (False, True):  # dry run: decode + resample only, where the workers matter most
                c = load_config("import_logs", ImportConfig, [*base, f"output_dir={tmp / f'import_w{workers}'}",
                                                              f"workers={workers}", f"dry_run={str(dry).lower()}"])
                start = time.perf_counter()
                report = import_logs(c)
                t[f"{'dry' if dry else 'import'}_w{workers}_s"] = time.perf_counter() - start
        baseline = t["bare_decode_s"] + t["lerobot_write_s"]
        out = {"episodes": args.episodes, "frames": report.frames, "messages": n_msgs, "image_px": args.image,
               "videos": args.videos, **{k: round(v, 3) for k, v in t.items()},
               "import_w1_over_decode_plus_write": round(t["import_w1_s"] / baseline, 3),
               "import_w2_over_decode_plus_write": round(t["import_w2_s"] / baseline, 3),
               "speedup_2_workers": round(t["import_w1_s"] / t["import_w2_s"], 3),
               "speedup_2_workers_dry_run": round(t["dry_w1_s"] / t["dry_w2_s"], 3)}
        print(json.dumps(out, indent=2))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
