"""The stock pi05 at full depth on a CPU: the base build, one chunk forward with the feature hook, and
the exported bundle loaded with torch alone (two stages of ``pipelines/fullsize_cpu.sh``).

``base``: builds lerobot's pi05 at the stock sizes (4.1 B parameters, float32, random weights seeded
by ``--seed``: the stand-in for a downloaded ``pi05_base``) for a dataset's features, times the build,
runs one chunk forward at batch 1 (224 px, the 200-token prompt, 10 flow steps) and checks that the
features the projector hook captured equal the standalone ``VisionEncoder``'s, counts the LoRA
parameters of the default targets, and saves the eventvla checkpoint ``OUT/base`` (resumable: an
existing one is loaded instead of rebuilt). Writes ``OUT/base.json``.

``compare-events``: the fast build-events output against the literal Algorithm 1's on the episodes
the literal one labelled: the same pairs, scores and per-frame features (tolerances of the tests).

``activations``: the bytes autograd keeps for the backward pass of one LoRA fine-tuning sample (a
saved-tensors hook over one training forward at batch 1), with and without gradient checkpointing, on
a checkpoint (e.g. the pi05_shallow base): the measured half of the planning table's activation row.

``report``: ``RUN/fullsize.md``, the run's stage table (seconds, peak RSS) and the measured sizes.

``bundle``: loads ``BUNDLE/estimator.pt`` with ``torch.jit.load`` (no eventvla import on that path)
and times one estimator evaluation at batch 1 (learned decoder and feature distance) on random
inputs of the bundle's shapes. Writes ``--out``.

Usage:
    python benchmarks/fullsize_cpu.py base --dataset runs/full/dataset --out runs/full/pi05
    python benchmarks/fullsize_cpu.py bundle --bundle runs/full/bundle --out runs/full/bundle_cpu.json
    python benchmarks/fullsize_cpu.py base --variant tiny ...        # the same path at tiny size (tests)
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


def _peak_rss_gib() -> float:
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2)


def _bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file()) if path.is_dir() else path.stat().st_size


def _timed(fn, runs: int) -> dict:
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return {"median_s": round(statistics.median(times), 3), "min_s": round(min(times), 3), "runs": runs}


def base(args: argparse.Namespace) -> dict:
    import torch

    from eventvla.io import atomic_dir, atomic_write_json
    from eventvla.policy.adapter import build_policy, load_policy, save_policy
    from eventvla.policy.tokenizer import shipped_tokenizer_dir
    from eventvla.policy.variants import PolicyConfig

    info = json.loads((Path(args.dataset) / "meta" / "info.json").read_text())
    features = {k: v for k, v in info["features"].items() if k.startswith("observation.images.")
                or k in ("observation.state", "action")}
    cams = sorted(k for k in features if k.startswith("observation.images."))
    out = Path(args.out)
    ckpt = out / "base"
    stock = args.variant.startswith("pi05")  # the stock widths (pi05_shallow: fewer layers only)
    pcfg = PolicyConfig(variant=args.variant, image_size=224 if stock else 56, tokenizer_max_length=200 if stock else 64,
                        dtype="float32", device="cpu", tokenizer_dir=str(shipped_tokenizer_dir()))
    result: dict = {"variant": args.variant, "dtype": pcfg.dtype, "device": "cpu", "threads": torch.get_num_threads(),
                    "cameras": cams, "camera_shape": features[cams[0]]["shape"],
                    "tokenizer_max_length": pcfg.tokenizer_max_length, "torch": torch.__version__}
    t0 = time.perf_counter()
    if (ckpt / "eventvla.json").is_file():
        handle = load_policy(ckpt, expect_variant=args.variant, device="cpu")
        result["loaded_s"] = round(time.perf_counter() - t0, 1)
    else:
        from policy_pi05_gpu import _stats  # unit normalisation: random weights need no real statistics

        handle = build_policy(pcfg, features, _stats(features["action"]["shape"][0]), seed=args.seed)
        result["build_s"] = round(time.perf_counter() - t0, 1)
        result["build_peak_rss_gib"] = _peak_rss_gib()
        t0 = time.perf_counter()
        with atomic_dir(ckpt, overwrite=True) as tmp:
            save_policy(handle, tmp)
        result["save_s"] = round(time.perf_counter() - t0, 1)
    result["checkpoint_bytes"] = _bytes(ckpt)
    result["parameters"] = handle.num_parameters()
    vision = handle.policy.model.paligemma_with_expert.paligemma.model
    result["vision_parameters"] = sum(p.numel() for m in (vision.vision_tower, vision.multi_modal_projector)
                                      for p in m.parameters())
    result["feature_shape"] = list(handle.feature_shape)

    g = torch.Generator().manual_seed(args.seed)
    h, w = features[cams[0]]["shape"][:2]
    frame = {**{c: torch.rand(3, h, w, generator=g) for c in cams},
             "observation.state": torch.rand(features["observation.state"]["shape"][0], generator=g) * 2 - 1,
             "task": "pick up the red cube and place it on the plate"}
    with torch.no_grad():
        batch = handle.make_batch([frame])
        t0 = time.perf_counter()
        chunk = handle.predict_chunk(batch, handle.flow_noise([args.seed]))
        result["chunk_forward_b1_s"] = round(time.perf_counter() - t0, 1)
        t0 = time.perf_counter()
        images = torch.stack([torch.stack([frame[c] for c in cams])])
        standalone = handle.vision_encoder()(images)
        result["vision_encoder_b1_s"] = round(time.perf_counter() - t0, 2)
    diff = float((chunk.features - standalone).abs().max())
    result["feature_hook"] = {"shape": list(chunk.features.shape), "max_abs_diff_vs_encoder": diff,
                              "equal": diff <= 1e-4 * max(1.0, float(standalone.abs().max()))}
    result["chunk_shape"] = list(chunk.actions.shape)
    result["chunk_finite"] = bool(torch.isfinite(chunk.actions).all())
    handle.attach_lora(16, 32)  # the default LoRA targets: what `finetune lora.enabled=true` trains
    result["lora_trainable_parameters"] = handle.num_parameters(trainable_only=True)
    result["peak_rss_gib"] = _peak_rss_gib()
    atomic_write_json(out / "base.json", result)
    if not (result["feature_hook"]["equal"] and result["chunk_finite"]):
        raise SystemExit(f"{out / 'base.json'}: feature hook or chunk check failed: {result['feature_hook']}")
    return result


def bundle(args: argparse.Namespace) -> dict:
    import torch

    root = Path(args.bundle)
    extra = {"bundle.json": ""}
    t0 = time.perf_counter()
    est = torch.jit.load(str(root / "estimator.pt"), map_location="cpu", _extra_files=extra)
    load_s = time.perf_counter() - t0
    meta = json.loads(extra["bundle.json"])
    n, (c, h, w) = len(meta["estimator"]["cameras"]), meta["estimator"]["image_shape"]
    g = torch.Generator().manual_seed(0)
    anchor = torch.randn(1, *meta["estimator"]["feature_shape"], generator=g)
    images = torch.rand(1, n, c, h, w, generator=g)
    weights = torch.ones(n) / n
    with torch.no_grad():
        est(anchor, images)  # warm-up (TorchScript's first call optimises the graph)
        score = _timed(lambda: est(anchor, images), args.runs)
        dist = _timed(lambda: est.feature_distance(anchor, images, weights), args.runs)
    result = {"bundle": str(root), "bundle_bytes": _bytes(root),
              "files_bytes": {p.name: p.stat().st_size for p in sorted(root.iterdir()) if p.is_file()},
              "load_s": round(load_s, 2), "estimator_parameters": sum(p.numel() for p in est.parameters()),
              "feature_shape": meta["estimator"]["feature_shape"], "images": [1, n, c, h, w],
              "estimator_b1": score, "feature_distance_b1": dist,
              "estimator_hz": round(1 / score["median_s"], 2), "threads": torch.get_num_threads(),
              "peak_rss_gib": _peak_rss_gib()}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return result


def compare_events(args: argparse.Namespace) -> dict:
    import numpy as np
    import pyarrow.compute as pc

    from eventvla.events.shards import EventStore

    fast, lit = EventStore(args.fast), EventStore(args.literal)
    episodes = sorted({int(e) for e in lit.pairs()["episode_index"].to_pylist()})

    def pairs(store):
        table = store.pairs(episodes)
        order = pc.sort_indices(table, sort_keys=[(c, "ascending") for c in ("episode_index", "anchor_frame", "k")])
        return table.take(order)

    a, b = pairs(fast), pairs(lit)
    same_rows = a.num_rows == b.num_rows > 0 and all(a[c].equals(b[c]) for c in ("episode_index", "anchor_frame", "k"))
    score_diff = float(np.abs(a["score"].to_numpy() - b["score"].to_numpy()).max()) if same_rows else None
    feat_diff = max(float(np.abs(fast.episode_features(e).astype(np.float32)
                                 - lit.episode_features(e).astype(np.float32)).max()) for e in episodes)
    per_frame = int(np.prod(fast.feature_shape))
    result = {"episodes": episodes, "pairs": a.num_rows, "same_pairs": same_rows, "score_max_abs_diff": score_diff,
              "feature_max_abs_diff": feat_diff, "feature_shape": list(fast.feature_shape),
              "feature_dtype": str(fast.episode_features(episodes[0]).dtype),
              "feature_values_per_frame": per_frame,
              "equal": bool(same_rows and score_diff <= 1e-6 and feat_diff <= 1e-3)}
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    if not result["equal"]:
        raise SystemExit(f"{args.out}: the fast build-events differs from the literal Algorithm 1: {result}")
    return result


def activations(args: argparse.Namespace) -> dict:
    import torch

    from eventvla.policy.adapter import load_policy

    handle = load_policy(args.checkpoint, device="cpu")
    handle.attach_lora(16, 32)
    info = json.loads((Path(args.dataset) / "meta" / "info.json").read_text())
    h, w = info["features"][handle.cameras[0]]["shape"][:2]
    g = torch.Generator().manual_seed(0)
    raw = {**{c: torch.rand(1, 3, h, w, generator=g) for c in handle.cameras},
           "observation.state": torch.rand(1, handle.state_dim, generator=g),
           "action": torch.rand(1, handle.chunk_size, handle.action_dim, generator=g),
           "action_is_pad": torch.zeros(1, handle.chunk_size, dtype=torch.bool),
           "task": ["pick up the red cube and place it on the plate"]}
    batch = handle.preprocess(raw)
    result = {"checkpoint": str(args.checkpoint), "variant": handle.variant, "dtype": "float32", "batch": 1,
              "gemma_layers": handle.spec.vlm.depth}
    handle.policy.train()
    weights = {t.untyped_storage().data_ptr() for t in [*handle.policy.parameters(), *handle.policy.buffers()]}
    for checkpointing in (False, True):
        if checkpointing:
            handle.policy.model.gradient_checkpointing_enable()
        seen: dict[int, int] = {}

        def pack(t: torch.Tensor, seen: dict[int, int] = seen) -> torch.Tensor:
            ptr = t.untyped_storage().data_ptr()
            if ptr not in weights:  # the weights are saved for the backward too, but they are not activations
                seen[ptr] = t.untyped_storage().nbytes()
            return t

        t0 = time.perf_counter()
        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            loss, _ = handle.policy(batch)
        result[f"saved_bytes_{'checkpointing' if checkpointing else 'plain'}"] = sum(seen.values())
        loss.backward()
        result[f"step_s_{'checkpointing' if checkpointing else 'plain'}"] = round(time.perf_counter() - t0, 1)
        handle.policy.zero_grad(set_to_none=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return result


def report(args: argparse.Namespace) -> dict:
    from eventvla.report import read_timings

    run = Path(args.run)

    def read(name: str) -> dict:
        path = run / name
        return json.loads(path.read_text()) if path.is_file() else {}

    rows = read_timings(run)
    lines = ["# Full-size pi05 on this CPU (pipelines/fullsize_cpu.sh)", "",
             "| stage | seconds | peak RSS GiB |", "|---|---:|---:|"]
    for fields in rows:
        rss = f"{int(fields[2]) / 1024:.1f}" if len(fields) > 2 and fields[2].isdigit() else ""
        lines.append(f"| {fields[0]} | {fields[1]} | {rss} |")
    total = sum(float(f[1]) for f in rows if len(f) > 1)
    lines += ["", f"Total stage time: {total / 60:.1f} min.", ""]
    doc = {"stages": rows, "total_minutes": round(total / 60, 1), "base_pi05": read("pi05/base.json"),
           "base_shallow": read("pi05_shallow/base.json"), "bundle": read("bundle_cpu.json"),
           "events_check": read("events_check.json"), "activations": read("activations.json")}
    for key, title in (("base_pi05", "pi05 (full depth)"), ("base_shallow", "pi05_shallow"), ("bundle", "bundle"),
                       ("events_check", "build-events against the literal Algorithm 1"),
                       ("activations", "bytes kept for the backward pass, one training sample")):
        if doc[key]:
            lines += [f"## {title}", "", "```json", json.dumps(doc[key], indent=2), "```", ""]
    (run / "fullsize.md").write_text("\n".join(lines))
    (run / "fullsize.json").write_text(json.dumps(doc, indent=2) + "\n")
    return {"report": str(run / "fullsize.md"), "total_minutes": doc["total_minutes"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="part", required=True)
    b = sub.add_parser("base", help="build (or load), one chunk forward, the feature hook, LoRA count, save")
    b.add_argument("--dataset", required=True, help="LeRobot dataset whose features the policy is built for")
    b.add_argument("--out", required=True, help="directory: base/ (the checkpoint) and base.json")
    b.add_argument("--variant", default="pi05",
                   help="pi05 (stock), pi05_shallow (stock widths, fewer layers), or tiny (a quick check of this path)")
    b.add_argument("--seed", type=int, default=0)
    u = sub.add_parser("bundle", help="load estimator.pt with torch alone and time the estimator at batch 1")
    u.add_argument("--bundle", required=True)
    u.add_argument("--out", required=True)
    u.add_argument("--runs", type=int, default=3)
    c = sub.add_parser("compare-events", help="fast build-events against the literal Algorithm 1 (pairs, features)")
    c.add_argument("--fast", required=True)
    c.add_argument("--literal", required=True)
    c.add_argument("--out", required=True)
    a = sub.add_parser("activations", help="bytes kept for backward per LoRA training sample, with/without checkpointing")
    a.add_argument("--checkpoint", required=True)
    a.add_argument("--dataset", required=True)
    a.add_argument("--out", required=True)
    r = sub.add_parser("report", help="RUN/fullsize.md and fullsize.json from the run's timings and JSONs")
    r.add_argument("--run", required=True)
    args = ap.parse_args()
    parts = {"base": base, "bundle": bundle, "compare-events": compare_events, "activations": activations,
             "report": report}
    print(json.dumps(parts[args.part](args), indent=2))


if __name__ == "__main__":
    main()
