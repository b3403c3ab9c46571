"""What a policy's frozen vision features know of the scene: a linear read-out, in mm, of the cube, the
plate and the hand (the obstacle) from the per-frame features, against predicting the mean.

The features are the bundle's (``PolicyHandle.vision_encoder``: resize, SigLIP, projector), of every
``--stride``-th frame of the dataset's episodes, flattened over cameras and tokens. A ridge regression
(its penalty picked on a validation share of the training episodes) is fit on 80 % of the episodes and
scored on the other 20 % (split by episode, seeded). The targets are ``observation.environment_state``
(the sim's ``/sim/scene_state``, metres). Run it on the base before and after a recipe change, on the
same dataset: lower is better; the mean's error is what knowing nothing gives.

Usage:
    .venv/bin/python benchmarks/scene_probe.py --dataset runs/default/dataset \
        --checkpoint before=pipelines/base/default/final --checkpoint after=runs/x/base \
        [--episodes 80] [--stride 3] [--out runs/x/scene_probe.json]
Prints one JSON object: {label: {group: rmse_mm, ...}, "mean": {...}}.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

#: Target groups (names of the sim's scene state) and the dims they cover.
GROUPS = {"cube_xyz": ("cube_x", "cube_y", "cube_z"), "plate_xy": ("plate_x", "plate_y"),
          "hand_xy": ("obstacle_x", "obstacle_y")}


def _frames(dataset_dir: str, episodes: int, stride: int, seed: int):
    """(images per camera uint8 (N, H, W, 3), targets (N, D), episode of each row, names)."""
    from eventvla.keys import ENV_STATE
    from eventvla.policy.data import open_dataset

    probe = open_dataset(dataset_dir, None, chunk_size=1, with_chunks=False)
    if ENV_STATE not in probe.meta.features:
        raise SystemExit(f"{dataset_dir}: no {ENV_STATE} feature (record with the scene-state topic and import "
                         "with topic_map=sim)")
    names = list(probe.meta.features[ENV_STATE]["names"])
    total = probe.meta.total_episodes
    chosen = sorted(np.random.default_rng(seed).permutation(total)[:min(episodes, total)].tolist())
    data = open_dataset(dataset_dir, chosen, chunk_size=1)  # decoded once into memory
    rows = np.arange(0, len(data), stride)
    env = data.columns[ENV_STATE][rows].astype(np.float64)
    ep = data.columns["episode_index"][rows]
    return {cam: imgs[rows] for cam, imgs in data.images.items()}, env, ep, names


def _features(checkpoint: str, images: dict[str, np.ndarray], batch: int = 256) -> np.ndarray:
    import torch

    from eventvla.policy.adapter import load_policy

    handle = load_policy(checkpoint, device="cpu")
    encoder = handle.vision_encoder()
    out = []
    with torch.no_grad():
        for start in range(0, len(next(iter(images.values()))), batch):
            x = torch.stack([torch.from_numpy(images[c][start:start + batch]).permute(0, 3, 1, 2).float() / 255.0
                             for c in handle.cameras], dim=1)
            out.append(encoder(x).flatten(1).numpy())
    return np.concatenate(out).astype(np.float64)


def _ridge(x: np.ndarray, y: np.ndarray, lam: float) -> np.ndarray:
    xm, ym = x.mean(0), y.mean(0)
    xc = x - xm
    # the dual form: n x n, cheaper than the d x d normal equations when features outnumber frames
    if x.shape[1] > x.shape[0]:
        k = xc @ xc.T
        alpha = np.linalg.solve(k + lam * np.eye(len(k)), y - ym)
        w = xc.T @ alpha
    else:
        w = np.linalg.solve(xc.T @ xc + lam * np.eye(x.shape[1]), xc.T @ (y - ym))
    return np.vstack([w, ym - xm @ w])


def _predict(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    return x @ w[:-1] + w[-1]


def _rmse_mm(pred: np.ndarray, y: np.ndarray, names: list[str]) -> dict[str, float]:
    out = {}
    for group, dims in GROUPS.items():
        idx = [names.index(d) for d in dims if d in names]
        if idx:
            out[group] = round(float(np.sqrt(((pred[:, idx] - y[:, idx]) ** 2).sum(1).mean())) * 1000, 1)
    return out


def probe(features: np.ndarray, env: np.ndarray, episodes: np.ndarray, names: list[str], seed: int) -> dict:
    eps = np.unique(episodes)
    order = np.random.default_rng(seed + 1).permutation(eps)
    test_eps = set(order[: max(1, len(eps) // 5)].tolist())
    val_eps = set(order[len(test_eps): len(test_eps) + max(1, len(eps) // 5)].tolist())
    test = np.isin(episodes, list(test_eps))
    val = np.isin(episodes, list(val_eps))
    fit = ~test & ~val
    mu, sd = features[~test].mean(0), features[~test].std(0) + 1e-6
    z = (features - mu) / sd
    scores = {}
    for lam in (1e-2, 1e-1, 1e0, 1e1, 1e2, 1e3, 1e4):
        pred = _predict(_ridge(z[fit], env[fit], lam * fit.sum() / 100), z[val])
        scores[lam] = float(((pred - env[val]) ** 2).mean())
    lam = min(scores, key=scores.get)
    w = _ridge(z[~test], env[~test], lam * (~test).sum() / 100)
    return {**_rmse_mm(_predict(w, z[test]), env[test], names), "ridge_lambda": lam,
            "frames_fit": int((~test).sum()), "frames_test": int(test.sum())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", required=True, help="a LeRobot dataset with observation.environment_state")
    ap.add_argument("--checkpoint", action="append", required=True, metavar="LABEL=DIR",
                    help="a policy checkpoint (or training run dir) to probe, labelled; repeat to compare")
    ap.add_argument("--episodes", type=int, default=80, help="episodes drawn from the dataset (seeded)")
    ap.add_argument("--stride", type=int, default=3, help="every N-th frame")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="", help="also write the JSON here")
    args = ap.parse_args()
    images, env, episodes, names = _frames(args.dataset, args.episodes, args.stride, args.seed)
    test = np.isin(episodes, np.random.default_rng(args.seed + 1).permutation(np.unique(episodes))
                   [: max(1, len(np.unique(episodes)) // 5)])
    result: dict = {"dataset": str(Path(args.dataset).resolve()), "frames": len(env), "names": names,
                    "mean": _rmse_mm(np.broadcast_to(env[~test].mean(0), env[test].shape), env[test], names)}
    for spec in args.checkpoint:
        label, _, path = spec.partition("=")
        result[label] = {"checkpoint": path, **probe(_features(path, images), env, episodes, names, args.seed)}
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
