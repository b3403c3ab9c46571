"""Eager against SDPA attention in lerobot's pi05, side by side in one process on the same inputs.

For each variant it builds one random-init policy at the default preset's 84 px policy images and
times, alternating the two kernels round by round (so that the machine's drift falls on both):

* ``chunk``: ``predict_chunk`` at batch 1 (a closed-loop request: the prefix and 10 flow steps);
* ``chunk_b8``: the same at batch 8 (the lockstep benchmark's batched requests);
* ``train``: a training step at batch ``--train-batch`` (forward, backward and the optimizer's step;
  32 is train-base's batch, so its ratios between variants project train-base's time).

It also reports the largest difference of the chunk between the two kernels. One torch thread, the
benchmark worker's setting (``--threads`` to change it).

Usage:
    .venv/bin/python benchmarks/attention.py --variants tiny small medium --rounds 5
Prints one JSON document.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "policy"))


def _timed(fn, repeats: int) -> float:
    fn()  # warm-up (allocator, lazy processors)
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t0) / repeats


def _jobs(handle, torch, frames, train_batch_size: int):
    one, eight = handle.make_batch(frames(1)), handle.make_batch(frames(8))
    noise1, noise8 = handle.flow_noise([0]), handle.flow_noise(list(range(8)))
    n = train_batch_size
    raw = {k: torch.stack([f[k] for f in frames(n, seed=1)]) for k in frames(1)[0] if k != "task"}
    raw["task"] = ["pick the cube"] * n
    raw["action"] = torch.rand(n, handle.pcfg.chunk_size, raw["observation.state"].shape[1]) * 0.2 - 0.1
    raw["action_is_pad"] = torch.zeros(n, handle.pcfg.chunk_size, dtype=torch.bool)
    train_batch = handle.preprocess(raw)
    optimizer = torch.optim.AdamW(handle.policy.parameters(), lr=1e-5)

    def chunk(batch, noise):
        def run():
            handle.policy.eval()
            with torch.no_grad():
                return handle.predict_chunk(batch, noise).actions
        return run

    def train_step():
        handle.policy.train()
        loss, _ = handle.policy(train_batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)

    return {"chunk": chunk(one, noise1), "chunk_b8": chunk(eight, noise8), "train": train_step}


def measure(variant: str, rounds: int, repeats: int, train_batch_size: int = 8) -> dict:
    import torch
    from policy_helpers import FEATURES, frames, synthetic_stats

    from eventvla.policy.adapter import build_policy
    from eventvla.policy.adapter.attention import use_attention
    from eventvla.policy.variants import PolicyConfig

    handle = build_policy(PolicyConfig(variant=variant, device="cpu", image_size=84), FEATURES, synthetic_stats())
    jobs = _jobs(handle, torch, frames, train_batch_size)
    diffs = {}
    for kind in ("eager", "sdpa"):
        use_attention(handle.policy, kind)
        diffs[kind] = jobs["chunk_b8"]()
    seconds = {job: {"eager": [], "sdpa": []} for job in jobs}
    for _ in range(rounds):
        for job, fn in jobs.items():
            for kind in ("eager", "sdpa"):
                use_attention(handle.policy, kind)
                seconds[job][kind].append(_timed(fn, repeats))
    out = {"parameters": handle.num_parameters(), "chunk_max_abs_diff": float((diffs["eager"] - diffs["sdpa"]).abs().max())}
    for job, by_kind in seconds.items():
        eager, sdpa = (sorted(by_kind[k])[len(by_kind[k]) // 2] for k in ("eager", "sdpa"))
        out[job] = {"eager_s": round(eager, 5), "sdpa_s": round(sdpa, 5), "speedup": round(eager / sdpa, 3)}
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--variants", nargs="+", default=["tiny", "small", "medium"])
    parser.add_argument("--rounds", type=int, default=5, help="alternating eager/SDPA rounds (the median is kept)")
    parser.add_argument("--repeats", type=int, default=5, help="calls per timed round")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--train-batch", type=int, default=8, help="batch of the timed training step")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    result = {"threads": args.threads, "image_size": 84, "train_batch": args.train_batch, "torch": torch.__version__,
              "variants": {v: measure(v, args.rounds, args.repeats, args.train_batch) for v in args.variants}}
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
