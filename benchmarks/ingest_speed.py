"""Import speed of ``eventvla import-logs`` with 1 and 2 workers, side by side on the same logs.

Each configuration (videos on and off) is run ``--repeats`` times interleaved (w1, w2, w1, w2, ...) so
that a change in the machine's load hits both; the load average and the CPU time of the parent and of
its workers are recorded for every run (on a shared machine wall time also measures the other jobs:
``speedup_from_cpu_time_idle_estimate`` is the speed-up an idle machine would give). The
sequential parts of a 2-worker import are timed on their own: starting a worker (forked on Linux; a
spawned one, which imports lerobot afresh, for comparison) and lerobot's merge of the two sub-datasets (``aggregate_lerobot_datasets``).
With ``--baseline``: bare decode (mcap + OpenCV) and LeRobot's own write of frames in memory, the two
unavoidable parts of an import. Logs are synthetic sim-format MCAP files (eventvla.ingest.synthetic).

Usage:
    HF_HUB_OFFLINE=1 .venv/bin/python benchmarks/ingest_speed.py --episodes 12 --seconds 4 --image 128
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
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
    from eventvla.ingest.writer import add_episode, features
    from eventvla.lerobot_datasets import create_lerobot_dataset

    ds = create_lerobot_dataset(cfg.repo_id, cfg.topic_map.fps, features(cfg, names), root=root,
                                robot_type=cfg.topic_map.robot_type, use_videos=cfg.use_videos)
    for ep in episodes:
        add_episode(ds, ep)
    ds.finalize()


def _import_lerobot() -> float:
    start = time.perf_counter()
    import lerobot.datasets.lerobot_dataset  # noqa: F401

    return time.perf_counter() - start


def worker_start_s(method: str) -> float:
    """Wall time from submitting to a fresh worker process until it has lerobot's dataset code imported."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    start = time.perf_counter()
    with ProcessPoolExecutor(1, mp_context=mp.get_context(method)) as pool:
        pool.submit(_import_lerobot).result()
    return time.perf_counter() - start


def load() -> float:
    return round(os.getloadavg()[0], 2)


def cpu_s() -> tuple[float, float]:
    """CPU seconds (user + system) of this process and of its finished children (the workers)."""
    import resource

    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime, kids.ru_utime + kids.ru_stime


def run_config(tmp: Path, paths: list[Path], videos: bool, repeats: int) -> dict:
    from eventvla.config import load_config
    from eventvla.ingest import ImportConfig, import_logs
    from eventvla.ingest.writer import split_logs
    from eventvla.lerobot_datasets import aggregate_lerobot_datasets

    base = [f"inputs=[{','.join(map(str, paths))}]", f"use_videos={str(videos).lower()}"]
    runs, frames = [], None
    for k in range(repeats):
        for workers in (1, 2):
            out = tmp / f"import_w{workers}"
            cfg = load_config("import_logs", ImportConfig, [*base, f"output_dir={out}", f"workers={workers}",
                                                            "overwrite=true"])
            before, cpu = load(), cpu_s()
            start = time.perf_counter()
            report = import_logs(cfg)
            wall = time.perf_counter() - start
            parent, children = (round(b - a, 3) for a, b in zip(cpu, cpu_s(), strict=True))
            runs.append({"workers": workers, "repeat": k, "s": round(wall, 3), "cpu_parent_s": parent,
                         "cpu_workers_s": children, "load_before": before, "load_after": load()})
            frames = report.frames
    # the merge alone: the two halves written by one process each, then lerobot's aggregation
    halves = []
    for i, share in enumerate(split_logs(paths, 2)):
        cfg = load_config("import_logs", ImportConfig, [f"inputs=[{','.join(map(str, share))}]",
                                                        f"use_videos={str(videos).lower()}",
                                                        f"output_dir={tmp / f'half{i}'}", "workers=1", "overwrite=true"])
        import_logs(cfg)
        halves.append(tmp / f"half{i}")
    shutil.rmtree(tmp / "merged", ignore_errors=True)
    start = time.perf_counter()
    aggregate_lerobot_datasets(halves, tmp / "merged", "eventvla/dataset")
    merge_s = time.perf_counter() - start
    w1 = [r["s"] for r in runs if r["workers"] == 1]
    w2 = [r["s"] for r in runs if r["workers"] == 2]
    # On a loaded machine wall time measures the other jobs too; CPU time does not. An idle 2-core
    # machine runs the 1-worker import in about its CPU time, the 2-worker one in about the workers'
    # CPU time / 2 (balanced shares) plus the parent's (the merge).
    cpu1 = statistics.median(r["cpu_parent_s"] + r["cpu_workers_s"] for r in runs if r["workers"] == 1)
    cpu2 = statistics.median(r["cpu_workers_s"] / 2 + r["cpu_parent_s"] for r in runs if r["workers"] == 2)
    return {"videos": videos, "frames": frames, "runs": runs,
            "speedup_from_cpu_time_idle_estimate": round(cpu1 / cpu2, 3),
            "w1_median_s": statistics.median(w1), "w2_median_s": statistics.median(w2),
            "speedup_2_workers": round(statistics.median(w1) / statistics.median(w2), 3),
            "speedup_per_pair": [round(a / b, 3) for a, b in zip(w1, w2, strict=True)],
            "merge_s": round(merge_s, 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=12)
    parser.add_argument("--seconds", type=float, default=4.0, help="length of each episode (s)")
    parser.add_argument("--image", type=int, default=128, help="recorded image size (px, square)")
    parser.add_argument("--repeats", type=int, default=2, help="runs of each worker count, interleaved")
    parser.add_argument("--videos", choices=["both", "on", "off"], default="both")
    parser.add_argument("--baseline", action="store_true", help="also time bare decode + LeRobot's own write")
    args = parser.parse_args()

    _import_lerobot()  # import cost outside every timing

    tmp = Path(tempfile.mkdtemp(prefix="ingest_speed_"))
    try:
        paths = make_logs(tmp, args.episodes, args.seconds, args.image)
        from eventvla.ingest.writer import _start_method

        method = _start_method("auto")
        out = {"episodes": args.episodes, "seconds": args.seconds, "image_px": args.image, "cpus": os.cpu_count(),
               "start_method": method, "worker_start_s": round(worker_start_s(method), 3),
               "spawned_worker_start_s": round(worker_start_s("spawn"), 3), "configs": []}
        for videos in {"both": (False, True), "on": (True,), "off": (False,)}[args.videos]:
            result = run_config(tmp, paths, videos, args.repeats)
            # what a 2-worker import cannot split: worker start-up and the merge (Amdahl: the rest halves)
            serial = out["worker_start_s"] + result["merge_s"]
            result["serial_s"] = round(serial, 3)
            result["serial_fraction_of_w2"] = round(serial / result["w2_median_s"], 3)
            result["speedup_bound_if_the_rest_halves"] = round(
                result["w1_median_s"] / (serial + result["w1_median_s"] / 2), 3)
            out["configs"].append(result)
        if args.baseline:
            from eventvla.config import load_config
            from eventvla.ingest import ImportConfig
            from eventvla.ingest.decode import decode_log

            cfg = load_config("import_logs", ImportConfig, [f"inputs=[{','.join(map(str, paths))}]",
                                                            f"output_dir={tmp / 'w'}", "workers=1"])
            topics = {c.topic for c in cfg.topic_map.cameras.values()} | {cfg.topic_map.state.topic,
                                                                            cfg.topic_map.action.topic}
            start = time.perf_counter()
            bare_decode(paths, topics)
            out["bare_decode_s"] = round(time.perf_counter() - start, 3)
            results = [decode_log(p, cfg) for p in paths]
            start = time.perf_counter()
            lerobot_write(tmp / "lerobot_only", cfg, [ep for r in results for ep in r.episodes], results[0].names)
            out["lerobot_write_s"] = round(time.perf_counter() - start, 3)
        print(json.dumps(out, indent=2))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
