"""Full-size pi05 on a GPU (random weights, bf16): chunk latency and vision-feature throughput.

Self-contained (no hub, no dataset, no tokenizer download: prompts are tokenised with the shipped tiny
tokenizer and padded to pi05's 200 tokens, which is what the latency depends on). Under 3 minutes.

Usage:
    python benchmarks/policy_pi05_gpu.py                       # needs CUDA; prints JSON
    python benchmarks/policy_pi05_gpu.py --variant tiny --device cpu --runs 2   # smoke test on a CPU
    python benchmarks/policy_pi05_gpu.py --lora-steps 5 --lora-batch 8           # and LoRA steps/s
"""

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

CAMS = ("observation.images.front", "observation.images.wrist")
NAMES = ["x", "y", "z", "gripper"]


def _features(size):
    feats = {c: {"shape": (size, size, 3), "names": ["height", "width", "channels"]} for c in CAMS}
    return {**feats, "observation.state": {"shape": (4,), "names": NAMES}, "action": {"shape": (4,), "names": NAMES}}


def _stats(dims: int = 4):
    import numpy as np

    from eventvla.policy.adapter import ABS_ACTION_STATS

    one = np.ones(dims)
    block = {"q01": -one, "q99": one, "mean": 0 * one, "std": one, "min": -one, "max": one}
    return {"observation.state": block, "action": block, ABS_ACTION_STATS: block}


def _timed(fn, sync, runs, warmup=2):
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t)
    return {"median_ms": 1e3 * statistics.median(times), "min_ms": 1e3 * min(times),
            "max_ms": 1e3 * max(times), "runs": runs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="pi05")
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--camera-px", type=int, default=224, help="camera image size fed to the policy")
    ap.add_argument("--lora-steps", type=int, default=0,
                    help="also time this many LoRA training steps (default targets, AdamW, bf16 autocast on CUDA)")
    ap.add_argument("--lora-batch", type=int, default=8)
    args = ap.parse_args()
    import torch

    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print(json.dumps({"skipped": "CUDA not available"}))
        return
    from eventvla.policy.adapter import build_policy
    from eventvla.policy.tokenizer import shipped_tokenizer_dir
    from eventvla.policy.variants import PolicyConfig

    big = args.variant == "pi05"
    pcfg = PolicyConfig(variant=args.variant, image_size=224 if big else 56, tokenizer_max_length=200 if big else 64,
                        dtype="bfloat16" if big else "float32", device=args.device,
                        tokenizer_dir=str(shipped_tokenizer_dir()))
    cuda = args.device.startswith("cuda")

    def sync():
        if cuda:
            torch.cuda.synchronize()

    t0 = time.perf_counter()
    policy = build_policy(pcfg, _features(args.camera_px), _stats(), seed=0)
    sync()
    build_s = time.perf_counter() - t0
    g = torch.Generator().manual_seed(0)

    def frames(n):
        return [{**{c: torch.rand(3, args.camera_px, args.camera_px, generator=g) for c in CAMS},
                 "observation.state": torch.rand(4, generator=g) * 2 - 1,
                 "task": "pick up the cube and place it on the plate"} for _ in range(n)]

    result = {"variant": args.variant, "device": torch.cuda.get_device_name() if cuda else "cpu",
              "dtype": pcfg.dtype, "parameters": policy.num_parameters(), "build_s": round(build_s, 2),
              "chunk_size": policy.chunk_size, "flow_steps": pcfg.num_inference_steps,
              "feature_shape": list(policy.feature_shape), "torch": torch.__version__}
    with torch.no_grad():
        for b in (1, 8):
            batch = policy.make_batch(frames(b))
            noise = policy.flow_noise(range(b))
            result[f"chunk_latency_b{b}"] = _timed(lambda x=batch, n=noise: policy.predict_chunk(x, n), sync, args.runs)
        batch1, noise1 = policy.make_batch(frames(1)), policy.flow_noise([0])
        left = policy.predict_chunk(batch1, noise1).actions_model[0, 20:]
        twin = policy.rtc(execution_horizon=28)
        result["rtc_chunk_latency_b1"] = _timed(
            lambda: twin.predict_chunk(batch1, noise1, inference_delay=8, prev_chunk_left_over=left), sync, args.runs)
        encoder = policy.vision_encoder()
        for b in (1, 32):
            images = torch.rand(b, len(CAMS), 3, args.camera_px, args.camera_px, device=policy.device)
            stat = _timed(lambda x=images: encoder(x), sync, args.runs)
            stat["frames_per_s"] = b / (stat["median_ms"] / 1e3)
            result[f"vision_features_b{b}"] = stat
    if args.lora_steps:
        result["lora_train"] = _lora_steps(policy, frames, args, cuda, sync)
    if cuda:
        result["max_memory_gib"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
    print(json.dumps(result, indent=2))


def _lora_steps(policy, frames, args, cuda: bool, sync) -> dict:
    """Steps/s of LoRA fine-tuning (the finetune defaults: r 16, alpha 32, the default targets) at
    ``--lora-batch``, forward + backward + AdamW, gradient checkpointing on, on random frames."""
    import torch

    policy.attach_lora(16, 32)
    policy.policy.model.gradient_checkpointing_enable()
    policy.policy.train()
    params = [p for p in policy.policy.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-5)
    g = torch.Generator().manual_seed(1)
    raw = []
    for f in frames(args.lora_batch):
        f["action"] = torch.rand(policy.chunk_size, 4, generator=g) * 2 - 1
        f["action_is_pad"] = torch.zeros(policy.chunk_size, dtype=torch.bool)
        raw.append(f)
    batch = policy.preprocess(torch.utils.data.default_collate(raw))
    autocast = torch.autocast("cuda", dtype=torch.bfloat16) if cuda else torch.autocast("cpu", enabled=False)

    def step():
        with autocast:
            loss, _ = policy.policy(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    stat = _timed(step, sync, args.lora_steps, warmup=1)
    stat.update(batch=args.lora_batch, steps_per_s=1e3 / stat["median_ms"],
                trainable_parameters=sum(p.numel() for p in params))
    return stat


if __name__ == "__main__":
    main()
