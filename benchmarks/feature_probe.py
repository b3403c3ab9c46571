"""How well the raw vision features see an event: AUROC of ||z_now - z_anchor|| per camera and task.

The same pairs and positives as the decoder's validation (post-perturbation vs static pairs of the
decoder's validation episodes), scored without any training: the distance between the anchor's and
the current frame's stored features, per camera and over all cameras. Compare with the decoder's
``per_task.auroc_event_vs_static`` and the label's ``label_auroc_event_vs_static`` in its metrics.json.

Usage:
    .venv/bin/python benchmarks/feature_probe.py --events runs/default/events --decoder runs/default/decoder
Prints one JSON object: {camera: {task: auroc}}.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--events", required=True, help="build-events output")
    ap.add_argument("--decoder", required=True, help="train-decoder output (its split and reaction delay)")
    args = ap.parse_args()
    from eventvla.events.metrics import auroc
    from eventvla.events.shards import EventStore
    from eventvla.events.train import event_pair_mask, load_pairs

    store = EventStore(args.events)
    meta = json.loads((Path(args.decoder) / "decoder.json").read_text())["metadata"]
    val = load_pairs(store, meta["split"]["val"])
    positives = event_pair_mask(val, store.episodes, meta["reaction_delay_frames"])
    static = val["condition"] == "static"
    features = {e: store.episode_features(e).astype(np.float32) for e in np.unique(val["episode_index"])}
    cams = store.manifest["cameras"]
    out: dict[str, dict[str, float]] = {}
    for name, cam in [*((c, i) for i, c in enumerate(cams)), ("all", slice(None))]:
        dist = np.array([np.linalg.norm(features[e][t, cam] - features[e][a, cam])
                         for e, a, t in zip(val["episode_index"], val["anchor_frame"], val["current_frame"],
                                            strict=True)])
        out[name] = {task: round(auroc(dist[positives & (val["task"] == task)], dist[static & (val["task"] == task)]), 4)
                     for task in sorted(set(val["task"].tolist()))}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
