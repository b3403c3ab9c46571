"""Benchmark of ``eventvla build-events``: fast path vs literal Algorithm 1 vs bare policy inference.

Runs side by side, in one process, on the same tiny LeRobot dataset and the same randomly
initialised tiny pi05 (H = 50 by default):

* baseline: the bare batched policy-inference loop over the same anchors (read the anchor frames,
  make_batch, flow_noise, predict_chunk; nothing stored) - the least any labelling must do;
* fast: ``build_events`` (labels + every frame's features + Parquet shards), its labelling loop;
* literal: ``build_events(literal=true)``: Algorithm 1 as written (per-pair encoder passes).

Reports vision-encoder passes (frames encoded, the policy's own forward included), bytes on disk
against storing (z_anchor, z_current) per pair (measured on a sample of pairs, then scaled), and
wall times as ratios. Baseline and fast run alternately, ``--repeats`` times; the minimum is kept.

``--pi05-gpu`` instead measures anchors/s of the full-size pi05 (random weights, bf16, 224 px, the
shipped tiny tokenizer in place of PaliGemma's) on a CUDA device for several batch sizes: the
labelling loop with shard writing (the build's own per-episode code) against the bare batched
inference loop. It builds the policy in memory (no 8 GB checkpoint round trip).

Usage:
    OMP_NUM_THREADS=2 HF_HUB_OFFLINE=1 .venv/bin/python benchmarks/events_build.py --frames 400 --episodes 1
    HF_HUB_OFFLINE=1 python benchmarks/events_build.py --pi05-gpu --frames 300 --episodes 2 --gpu-batches 8 16 32
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "events"))  # the tiny dataset/policy factories of the tests

from events_factories import make_dataset, make_policy, policy_stats  # noqa: E402


def bare_inference(policy, dataset, ranges, episodes, batch_size: int, seed: int) -> float:
    """The baseline: only the policy calls of the anchors (with their frame reads)."""
    from eventvla.events import labels as L

    start = time.perf_counter()
    for ep in episodes:
        first, stop = ranges[ep]
        n_anchor = L.num_anchors(stop - first, policy.chunk_size)
        for b in range(0, n_anchor, batch_size):
            js = range(b, min(b + batch_size, n_anchor))
            batch = policy.make_batch([dataset[first + j] for j in js])
            policy.predict_chunk(batch, policy.flow_noise([L.anchor_seed(seed, ep, j) for j in js]))
    return time.perf_counter() - start


def per_pair_bytes(store, sample_anchors: int, level: int) -> tuple[float, int]:
    """Bytes per pair of a table storing both features in every pair row (zstd, same codec), on a sample."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    pairs = store.pairs([store.episodes[0]["episode_index"]]).slice(0, sample_anchors * store.manifest["num_prefix"])
    ep = pairs.column("episode_index").to_numpy()
    za = np.stack([store.feature(e, f) for e, f in zip(ep, pairs.column("anchor_frame").to_numpy(), strict=True)])
    zc = np.stack([store.feature(e, f) for e, f in zip(ep, pairs.column("current_frame").to_numpy(), strict=True)])
    n = len(za)
    table = pairs.append_column("z_anchor", pa.FixedSizeListArray.from_arrays(pa.array(za.reshape(-1)), za[0].size))
    table = table.append_column("z_current", pa.FixedSizeListArray.from_arrays(pa.array(zc.reshape(-1)), zc[0].size))
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "per_pair.parquet"
        pq.write_table(table, path, compression="zstd", compression_level=level, row_group_size=max(1, (32 << 20) // (2 * za[0].nbytes)))
        return path.stat().st_size / n, n


def dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=400, help="frames per episode")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--horizon", type=int, default=50, help="H (policy chunk size)")
    ap.add_argument("--delay", type=int, default=5, help="d")
    ap.add_argument("--batch", type=int, default=16, help="anchors per policy call")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--skip-literal", action="store_true")
    ap.add_argument("--work", type=Path, default=None, help="work directory (default: a temporary one)")
    ap.add_argument("--pi05-gpu", action="store_true", help="full-size pi05 (random weights) anchors/s on CUDA")
    ap.add_argument("--gpu-batches", type=int, nargs="+", default=[8, 16, 32])
    ap.add_argument("--variant", default="pi05", help="with --pi05-gpu: variant (tiny to smoke-test on a CPU)")
    ap.add_argument("--device", default="cuda", help="with --pi05-gpu: device")
    args = ap.parse_args()
    if args.pi05_gpu:
        return gpu_pi05(args)

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from eventvla.events.build import BuildEventsConfig, build_events, episode_ranges
    from eventvla.events.shards import EventStore
    from eventvla.policy.adapter import load_policy

    work = args.work or Path(tempfile.mkdtemp(prefix="events_bench_"))
    t0 = time.perf_counter()
    dataset_dir = work / "dataset"
    if not (dataset_dir / "meta" / "eventvla_episodes.jsonl").is_file():
        shutil.rmtree(dataset_dir, ignore_errors=True)
        make_dataset(dataset_dir, lengths=[args.frames] * args.episodes)
    ckpt = work / "policy"
    if not (ckpt / "eventvla.json").is_file():
        shutil.rmtree(ckpt, ignore_errors=True)
        make_policy(ckpt, dataset_dir, chunk_size=args.horizon, num_inference_steps=10)  # pi05's default
    print(f"setup {time.perf_counter() - t0:.1f} s ({work})", flush=True)

    policy = load_policy(ckpt)
    dataset = LeRobotDataset("local/events_test", root=dataset_dir)
    ranges = episode_ranges(dataset)
    episodes = sorted(ranges)
    bare_inference(policy, dataset, ranges, episodes[:1], args.batch, 0)  # warm-up

    def cfg(out, **kw):
        return BuildEventsConfig(dataset_dir=str(dataset_dir), repo_id="local/events_test", policy_dir=str(ckpt),
                                 output_dir=str(out), delay_steps=args.delay, batch_size=args.batch, overwrite=True, **kw)

    base_s, fast_s, fast_total_s = [], [], []
    for _ in range(args.repeats):
        base_s.append(bare_inference(policy, dataset, ranges, episodes, args.batch, 0))
        t = time.perf_counter()
        manifest = build_events(cfg(work / "events"))
        fast_total_s.append(time.perf_counter() - t)
        fast_s.append(json.loads((work / "events" / "ranks" / "00000.done").read_text())["wall_s"])
        print(f"baseline {base_s[-1]:.2f} s, fast loop {fast_s[-1]:.2f} s (build call {fast_total_s[-1]:.2f} s)",
              flush=True)
    fast_passes = json.loads((work / "events" / "ranks" / "00000.done").read_text())["passes"]
    anchors = sum(max(0, b - a - args.horizon + 1) for a, b in ranges.values())
    store = EventStore(work / "events")
    events_bytes = dir_bytes(work / "events")
    bpp, sample = per_pair_bytes(store, 20, 3)
    naive_bytes = bpp * manifest["num_pairs"]
    res = {
        "episodes": args.episodes, "frames_per_episode": args.frames, "H": args.horizon, "d": args.delay,
        "batch": args.batch, "anchors": anchors, "pairs": manifest["num_pairs"],
        "feature_shape": manifest["feature_shape"],
        "fast": {"vision_frames": fast_passes["policy_frames"] + fast_passes["encoder_frames"], **fast_passes,
                 "loop_s": min(fast_s), "build_call_s": min(fast_total_s), "anchors_per_s": anchors / min(fast_s)},
        "baseline": {"loop_s": min(base_s), "anchors_per_s": anchors / min(base_s)},
        "bytes": {"events_dir": events_bytes, "features": manifest["bytes"]["features"],
                  "pairs": manifest["bytes"]["pairs"], "per_pair_features_estimate": naive_bytes,
                  "per_pair_sample_pairs": sample, "per_pair_bytes_per_pair": bpp},
    }
    res["ratios"] = {"fast_over_baseline_wall": min(fast_s) / min(base_s),
                     "per_pair_storage_over_events_dir_bytes": naive_bytes / events_bytes}
    print(json.dumps(res, indent=2), flush=True)  # the literal run below is long: report what is known
    if not args.skip_literal:
        t = time.perf_counter()
        build_events(cfg(work / "literal", literal=True))
        lit_total = time.perf_counter() - t
        lit = json.loads((work / "literal" / "ranks" / "00000.done").read_text())
        lit_frames = lit["passes"]["policy_frames"] + lit["passes"]["encoder_frames"]
        res["literal"] = {"vision_frames": lit_frames, **lit["passes"], "loop_s": lit["wall_s"], "build_call_s": lit_total}
        res["ratios"].update({"literal_over_fast_vision_frames": lit_frames / res["fast"]["vision_frames"],
                              "literal_over_fast_encoder_only": lit["passes"]["encoder_frames"]
                              / res["fast"]["vision_frames"],
                              "literal_over_fast_wall": lit["wall_s"] / min(fast_s)})
        a, b = store.pairs(), EventStore(work / "literal").pairs()
        res["max_abs_label_diff_fast_vs_literal"] = float(np.abs(a["score"].to_numpy() - b["score"].to_numpy()).max())
        print(json.dumps(res, indent=2))


def gpu_pi05(args) -> None:
    """Anchors/s of the full-size pi05 on CUDA: build loop (labels + features + shards) vs bare inference."""
    import os

    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from tqdm import tqdm

    from eventvla.episodes import read_episode_infos
    from eventvla.events import labels as L
    from eventvla.events.build import BuildEventsConfig, _label_one, episode_ranges
    from eventvla.events.shards import RankWriter
    from eventvla.policy.adapter import build_policy
    from eventvla.policy.tokenizer import shipped_tokenizer_dir
    from eventvla.policy.variants import PolicyConfig

    work = args.work or Path(tempfile.mkdtemp(prefix="events_gpu_"))
    dataset_dir = work / "dataset"
    if not (dataset_dir / "meta" / "eventvla_episodes.jsonl").is_file():
        shutil.rmtree(dataset_dir, ignore_errors=True)
        make_dataset(dataset_dir, lengths=[args.frames] * args.episodes)
    dataset = LeRobotDataset("local/events_test", root=dataset_dir)
    cuda = args.device.startswith("cuda")
    pcfg = PolicyConfig(variant=args.variant, chunk_size=args.horizon, image_size=224 if args.variant == "pi05" else 56,
                        num_inference_steps=10, tokenizer_max_length=48, dtype="bfloat16" if cuda else "float32",
                        device=args.device, tokenizer_dir=str(shipped_tokenizer_dir()))
    t = time.perf_counter()
    policy = build_policy(pcfg, dataset.meta.features, policy_stats(dataset.meta), seed=0, device=args.device)

    def sync():
        if cuda:
            torch.cuda.synchronize()

    res = {"device": torch.cuda.get_device_name() if cuda else "cpu", "variant": args.variant,
           "build_policy_s": time.perf_counter() - t,
           "parameters": policy.num_parameters(), "feature_shape": list(policy.feature_shape),
           "frames_per_episode": args.frames, "episodes": args.episodes, "H": args.horizon, "d": args.delay,
           "runs": []}
    ranges, infos = episode_ranges(dataset), read_episode_infos(dataset_dir)
    anchors = sum(L.num_anchors(b - a, args.horizon) for a, b in ranges.values())
    for bs in args.gpu_batches:
        if cuda:
            torch.cuda.reset_peak_memory_stats()
        bare_inference(policy, dataset, ranges, sorted(ranges)[:1], bs, 1)  # warm-up (kernels, allocator)
        sync()
        base = bare_inference(policy, dataset, ranges, sorted(ranges), bs, 0)
        sync()
        out = work / f"events_bs{bs}"
        shutil.rmtree(out, ignore_errors=True)
        cfg = BuildEventsConfig(delay_steps=args.delay, batch_size=bs, seed=0)
        writer, passes = RankWriter(out, 0, 1), L.Passes()
        t = time.perf_counter()
        with tqdm(total=anchors, unit="anchor", desc=f"pi05 bs={bs}") as bar:
            for g, info in enumerate(infos):
                with writer.group(g, []) as gw:
                    _label_one(policy, dataset, ranges, info, cfg, passes, gw, bar, None, dims=None)
        sync()
        fast = time.perf_counter() - t
        run = {"batch": bs, "anchors": anchors, "baseline_s": base, "fast_s": fast,
               "baseline_anchors_per_s": anchors / base, "fast_anchors_per_s": anchors / fast,
               "fast_over_baseline": fast / base, "peak_gib": torch.cuda.max_memory_allocated() / 2**30 if cuda else None,
               "bytes_on_disk": dir_bytes(out)}
        res["runs"].append(run)
        print(json.dumps(run), flush=True)
        shutil.rmtree(out, ignore_errors=True)
    print(json.dumps(res, indent=2))
    if os.environ.get("OUT"):
        Path(os.environ["OUT"], "events_build_pi05_gpu.json").write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
