"""Training speed of the tiny preset: the full train-base loop vs a bare model step (baseline).

The loop (``eventvla.policy.train.train``: LeRobotDataset chunks, pre-processor, Accelerate, AdamW,
logging, checkpoints) is timed on a small synthetic dataset; the baseline repeats forward + backward +
AdamW on one pre-processed batch (no data loading), so the ratio is the loop's overhead.

Usage:
    OMP_NUM_THREADS=2 python benchmarks/policy_train_speed.py [--steps 30] [--batch 32]
Prints one JSON object.
"""

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--image-size", type=int, default=56, help="policy resolution (56 or 112)")
    args = ap.parse_args()
    import torch

    from eventvla.config import load_config
    from eventvla.policy.adapter import load_policy
    from eventvla.policy.data import batch_for_policy, open_dataset, select_episodes
    from eventvla.policy.synthetic import make_synthetic_dataset
    from eventvla.policy.train import TrainConfig, train

    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "2")))
    with tempfile.TemporaryDirectory() as tmp:
        root = make_synthetic_dataset(Path(tmp) / "ds", n_static=8, n_dynamic=0, frames=60)
        out = Path(tmp) / "run"
        cfg = load_config("train_base", TrainConfig, [
            f"dataset_dir={root}", f"output_dir={out}", f"steps={args.steps}", f"batch_size={args.batch}",
            "log_every=1", f"checkpoint_every={args.steps}", "policy.device=cpu", f"policy.image_size={args.image_size}"])
        train(cfg)
        metrics = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
        skip = min(5, args.steps // 3)  # warm-up steps (allocations, first batches)
        loop_sps = (len(metrics) - 1 - skip) / (metrics[-1]["elapsed_s"] - metrics[skip]["elapsed_s"])

        policy = load_policy(out, device="cpu")
        ds = open_dataset(root, select_episodes(root, "static"), policy.chunk_size)
        raw = torch.utils.data.default_collate([ds[i] for i in range(args.batch)])
        batch = policy.preprocess(batch_for_policy(raw, policy.cameras))
        model = policy.policy.train()
        opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
        n = max(args.steps - skip, 5)
        for i in range(n + skip):
            if i == skip:
                t0 = time.perf_counter()
            loss, _ = model(batch)
            loss.backward()
            opt.step()
            opt.zero_grad()
        bare_sps = n / (time.perf_counter() - t0)
    print(json.dumps({"preset": "tiny", "batch_size": args.batch, "image_size": args.image_size,
                      "steps_timed": len(metrics) - 1 - skip, "loop_steps_per_s": loop_sps,
                      "bare_model_steps_per_s": bare_sps, "loop_over_bare": loop_sps / bare_sps,
                      "parameters": policy.num_parameters(),
                      "threads": torch.get_num_threads(), "load_avg_1min": os.getloadavg()[0]}, indent=2))


if __name__ == "__main__":
    main()
