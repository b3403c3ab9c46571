"""Held-out action-chunk error of a policy checkpoint vs holding still (static and dynamic episodes).

Usage:
    python benchmarks/policy_eval.py --checkpoint runs/x/finetune --dataset runs/x/dataset [--stride 10]
Prints one JSON object (see eventvla.policy.evaluate.evaluate_policy).
"""

import argparse
import json
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--stride", type=int, default=10)
    ap.add_argument("--max-episodes", type=int, default=20)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--noise-scale", type=float, default=1.0, help="flow-noise scale (0: deterministic flow)")
    ap.add_argument("--static-episodes", default="", help="comma-separated static episodes to score "
                    "(default: the checkpoint's held-out ones)")
    args = ap.parse_args()
    from eventvla.policy.evaluate import evaluate_policy

    report = evaluate_policy(args.checkpoint, args.dataset, anchor_stride=args.stride,
                             max_episodes=args.max_episodes, device=args.device,
                             static_episodes=[int(x) for x in args.static_episodes.split(",") if x] or None,
                             noise_scale=args.noise_scale)
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
