"""Which action dims make the Algorithm 1 label see an event: the label's AUROC per action dim and task.

For the decoder's validation episodes (every ``--anchor-stride``-th anchor), the policy predicts each
anchor's chunk with the build's own seeded flow noise, and the prefix MSE of every pair is taken over
each single action dim, over every dim (Algorithm 1 as written, ``label_dims=[]``) and over the
subsets given with ``--subset``. Each is scored as an event detector (post-perturbation vs static
pairs, the decoder's positives), the way ``per_task.label_auroc_event_vs_static`` scores the stored
label. Use it to pick ``eventvla build-events label_dims=[...]`` for a rig's action space.

Usage:
    .venv/bin/python benchmarks/label_probe.py --events runs/default/events --decoder runs/default/decoder \
        --subset x,y --subset x,y,z
Prints one JSON object: {dims: {task: auroc}}.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--events", required=True, help="build-events output (its dataset, checkpoint and seed are used)")
    ap.add_argument("--decoder", required=True, help="train-decoder output (its split and reaction delay)")
    ap.add_argument("--subset", action="append", default=[], help="comma-separated dim names (repeatable)")
    ap.add_argument("--anchor-stride", type=int, default=3, help="every n-th anchor (the decoder's validation stride)")
    args = ap.parse_args()
    import torch
    from tqdm import tqdm

    from eventvla.events import labels as L
    from eventvla.events.build import EpisodeFrames, episode_actions, episode_ranges
    from eventvla.events.metrics import auroc
    from eventvla.events.shards import EventStore
    from eventvla.events.train import event_pair_mask, load_pairs
    from eventvla.keys import ACTION
    from eventvla.lerobot_datasets import lerobot_dataset
    from eventvla.policy.adapter import load_policy

    torch.set_num_threads(2)
    store = EventStore(args.events)
    man = store.manifest
    meta = json.loads((Path(args.decoder) / "decoder.json").read_text())["metadata"]
    policy = load_policy(man["checkpoint"])
    policy.noise_scale = float(man.get("noise_scale", 1.0))
    dataset = lerobot_dataset(man["config"]["repo_id"], root=man["dataset_dir"])
    names = list(dataset.meta.features[ACTION]["names"])
    horizon, num_k = policy.chunk_size, policy.chunk_size - int(man["delay_steps"])
    ranges = episode_ranges(dataset)
    # The stored pairs of those anchors (index columns only), and per episode the per-dim prefix MSE
    # of each kept anchor: (anchors, H - d, dims), row i = anchor i * stride.
    pairs = load_pairs(store, meta["split"]["val"], args.anchor_stride)
    per_episode: dict[int, np.ndarray] = {}
    for ep in tqdm(meta["split"]["val"], desc="episodes"):
        start, stop = ranges[ep]
        frames, actions = EpisodeFrames(dataset, start, stop), episode_actions(dataset, start, stop)
        demo = L.normalized(policy, L.demo_chunks(actions, horizon))
        anchors = np.arange(0, L.num_anchors(stop - start, horizon), args.anchor_stride)
        parts = []
        for s in range(0, len(anchors), 16):
            js = anchors[s:s + 16]
            seeds = [L.anchor_seed(int(man["base_seed"]), ep, int(j)) for j in js]
            pred, _ = L.predict(policy, [frames[int(j)] for j in js], seeds, L.Passes())
            parts.append(np.stack([L.prefix_mse(demo[js], pred, num_k, [d]) for d in range(len(names))], axis=-1))
        per_episode[ep] = np.concatenate(parts)
    err = np.stack([per_episode[int(e)][int(a) // args.anchor_stride, int(k) - 1]
                    for e, a, k in zip(pairs["episode_index"], pairs["anchor_frame"], pairs["k"], strict=True)])
    positives = event_pair_mask(pairs, store.episodes, meta["reaction_delay_frames"])
    static = pairs["condition"] == "static"
    subsets = {d: [d] for d in names} | {"all": names} | {s: s.split(",") for s in args.subset}
    out: dict[str, dict[str, float]] = {}
    for label, dims in subsets.items():
        unknown = [d for d in dims if d not in names]
        if unknown:
            raise SystemExit(f"--subset {label}: unknown dims {unknown}; the action's dims are {names}")
        score = err[:, [names.index(d) for d in dims]].mean(axis=1)
        out[label] = {t: round(auroc(score[positives & (pairs["task"] == t)], score[static & (pairs["task"] == t)]), 4)
                      for t in sorted(set(pairs["task"].tolist()))}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
