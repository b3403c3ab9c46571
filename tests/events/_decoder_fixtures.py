"""Synthetic event shards with a planted signal, written with the events engineer's writer.

Each frame's features are noise around a per-episode base plus an "object position" written into
a few planted channels; in dynamic episodes the position jumps at each perturbation frame. The
label of a pair is small static noise plus the squared position change between the anchor and
the current frame once the (simulated) demonstrator has reacted, so the score depends on a feature
difference that a decoder can learn.
"""

from __future__ import annotations

import numpy as np

from eventvla.events.shards import RankWriter, ShardLayout, aggregate, feature_table, pairs_table

CAMS = ("observation.images.front", "observation.images.wrist")
H, D = 8, 2
SHAPE = (2, 4, 8)  # n_cams, tokens (2 x 2 grid), width
REACT = 3  # frames between a perturbation and the demonstrator's reaction in the labels


def episode_arrays(ep: int, condition: str, num_frames: int, perturbations: list[int], seed: int = 0,
                   distractors: tuple[int, ...] = ()):
    """Features with planted channels that a perturbation shifts (and the labels follow, after REACT) and,
    for a distractor, other channels that shift while the labels do not (nobody reacts)."""
    rng = np.random.default_rng([seed, ep])
    base = rng.standard_normal(SHAPE) * 0.5
    pos = np.zeros(num_frames)
    for p in perturbations:
        pos[p + 1:] += rng.choice([-1.0, 1.0]) * rng.uniform(1.5, 2.5)  # visible from the frame after p
    feats = base[None] + rng.standard_normal((num_frames, *SHAPE)) * 0.1
    feats[:, :, :, :2] += pos[:, None, None, None]  # planted channels, every camera and token
    for q in distractors:
        feats[q + 1:, :, :, 2:4] += 2.0  # a visible change that needs no reaction: no label moves
    # What the demonstrator has reacted to by frame t: a perturbation at p shows from t = p + REACT.
    seen = np.concatenate([np.zeros(REACT - 1), pos])[:num_frames]
    anchors = np.arange(num_frames - H + 1)
    k = np.arange(1, H - D + 1)
    change = seen[anchors[:, None] + k[None, :]] - pos[anchors][:, None]
    scores = 0.01 * rng.lognormal(0.0, 0.3, (len(anchors), len(k))) + 0.2 * change**2
    return feats.astype(np.float16), anchors, scores.astype(np.float32)


def build(out, episodes: list[dict], seed: int = 0):
    """Writes an events directory; ``episodes`` are dicts (episode_index, task, condition,
    num_frames, perturbation_frames). Returns ``out``."""
    writer = RankWriter(out, 0, 1, ShardLayout(row_group_bytes=20_000, max_file_bytes=200_000))
    for group, info in enumerate(episodes):
        feats, anchors, scores = episode_arrays(info["episode_index"], info["condition"], info["num_frames"],
                                                info["perturbation_frames"], seed, info.get("distractor_frames", ()))
        with writer.group(group, [info]) as g:
            g.write_features(feature_table(info["episode_index"], range(info["num_frames"]), CAMS, feats))
            g.write_pairs(pairs_table(info["episode_index"], info["task"], info["condition"], anchors, scores, H, D))
    writer.finish({})
    aggregate(out, 1, {"cameras": list(CAMS), "feature_shape": list(SHAPE), "chunk_size": H, "delay_steps": D,
                       "fps": 30})
    return out


def episodes_spec(tasks=("pick_place",), n_static: int = 4, n_dynamic: int = 4, num_frames: int = 40,
                  n_distractor: int = 0):
    """Episode dicts: per task ``n_static`` static and ``n_dynamic`` dynamic episodes, then ``n_distractor``
    static episodes with distractors (``distractor_frames``)."""
    eps, idx = [], 0
    for task in tasks:
        for cond, n, distracted in (("static", n_static, False), ("dynamic", n_dynamic, False),
                                    ("static", n_distractor, True)):
            for i in range(n):
                pert = [8 + 2 * (i % 3), 24 + 2 * (i % 3)] if cond == "dynamic" else []
                eps.append({"episode_index": idx, "task": task, "condition": cond, "num_frames": num_frames,
                            "perturbation_frames": pert, **({"distractor_frames": [10 + i % 3, 26]} if distracted else {})})
                idx += 1
    return eps
