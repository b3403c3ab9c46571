"""How well a policy checkpoint reproduces the demonstrations: action-chunk error per condition.

For anchors ``j`` of each episode (every ``anchor_stride`` frames, full chunks only) the policy predicts
``Â_j`` from frame ``j`` (flow noise seeded per (episode, anchor)); the error is the MSE between ``Â_j`` and
the demonstrated ``A_j`` over all H steps and action dims, in the policy's normalised action space (the
event-label space). The trivial baseline holds still: every action equals the current state. Static
episodes are the checkpoint's held-out ones when it has any; dynamic anchors are split by whether the
chunk window contains a perturbation (there the demo reacts and a static-trained policy should not).

Usage:
    report = evaluate_policy("runs/x/finetune", "runs/x/dataset")
    python benchmarks/policy_eval.py --checkpoint runs/x/finetune --dataset runs/x/dataset
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eventvla.episodes import read_episode_infos


def evaluate_policy(checkpoint: Path | str, dataset_root: Path | str, anchor_stride: int = 10,
                    max_episodes: int = 20, batch_size: int = 16, device: str = "cpu",
                    static_episodes: list[int] | None = None) -> dict:
    """Chunk MSE of the policy and of holding still, per condition.

    Args:
        static_episodes: Static episodes to score; default: the checkpoint's held-out static episodes
            when it was trained on this dataset, else its training episodes (``static_source='train'``),
            else every static episode (``'all_static'``: a checkpoint trained on another dataset).

    Returns:
        ``{"static": {...}, "dynamic": {...}, "dynamic_perturbed": {...}, "dynamic_unperturbed": {...},
        "static_source": str, ...}``; each block: ``policy_mse``, ``hold_mse``, ``ratio_to_hold``,
        ``anchors``, ``episodes``.
    """
    import torch

    from eventvla.policy.adapter import load_policy
    from eventvla.policy.data import balanced_order

    policy = load_policy(checkpoint, device=device)
    infos = {e.episode_index: e for e in read_episode_infos(dataset_root)}
    training = policy.metadata.get("training", {})
    if training.get("dataset_root") != str(Path(dataset_root).resolve()):
        training = {}  # trained on another dataset (e.g. a base corpus): its episode lists do not apply
    source = "given"
    if static_episodes is None:
        static_episodes, source = list(training.get("heldout_episodes") or []), "heldout"
        if not static_episodes:
            static_episodes, source = list(training.get("train_episodes") or []), "train"
        if not static_episodes:
            static_episodes, source = [i for i, e in infos.items() if e.condition == "static"], "all_static"
    tasks = {i: e.task for i, e in infos.items()}
    dynamic = [i for i, e in sorted(infos.items()) if e.condition == "dynamic"]
    # Balanced over tasks when capped, so that both conditions cover the same tasks.
    chosen = {"static": sorted(balanced_order(sorted(static_episodes), tasks)[:max_episodes]),
              "dynamic": sorted(balanced_order(dynamic, tasks)[:max_episodes])}
    rows: dict[str, list] = {k: [] for k in ("static", "dynamic_perturbed", "dynamic_unperturbed")}
    for condition, episodes in chosen.items():
        if not episodes:
            continue
        with torch.no_grad():
            scored = list(_score(policy, dataset_root, episodes, anchor_stride, batch_size))
        for ep, j, err_p, err_h in scored:
            if condition == "static":
                rows["static"].append((ep, err_p, err_h))
            else:
                window = range(j, j + policy.chunk_size)
                hit = any(p in window for p in infos[ep].perturbation_frames)
                rows["dynamic_perturbed" if hit else "dynamic_unperturbed"].append((ep, err_p, err_h))
    rows["dynamic"] = rows["dynamic_perturbed"] + rows["dynamic_unperturbed"]
    report = {k: _summary(v) for k, v in rows.items()}
    report.update({"static_source": source, "checkpoint": str(checkpoint), "dataset_root": str(dataset_root),
                   "anchor_stride": anchor_stride, "space": "normalize_actions (dataset q01/q99 -> [-1, 1])",
                   "variant": policy.variant})
    return report


def _score(policy, root, episodes, stride, batch_size):
    """Yields (episode, anchor, policy MSE, hold MSE) for full-chunk anchors of ``episodes``."""
    import torch

    from eventvla.policy.data import open_dataset

    ds = open_dataset(root, episodes, policy.chunk_size)
    ep_col = np.asarray(ds.hf_dataset["episode_index"])
    frame_col = np.asarray(ds.hf_dataset["frame_index"])
    todo = []
    for ep in episodes:
        rows = np.flatnonzero(ep_col == ep)
        n = len(rows)
        for j in range(0, n - policy.chunk_size + 1, stride):
            todo.append((int(ep), int(frame_col[rows[j]]), int(rows[j])))
    for start in range(0, len(todo), batch_size):
        part = todo[start:start + batch_size]
        items = [ds[r] for _, _, r in part]
        out = policy.predict_chunk(policy.make_batch(items), policy.flow_noise([ep * 100_003 + j for ep, j, _ in part]))
        demo = torch.stack([it["action"] for it in items]).float()
        state = torch.stack([it["observation.state"] for it in items]).float()
        hold = state[:, None, : policy.action_dim].expand_as(demo)
        nd, npred, nhold = (policy.normalize_actions(x) for x in (demo, out.actions, hold))
        err_p = ((npred - nd) ** 2).mean(dim=(1, 2))
        err_h = ((nhold - nd) ** 2).mean(dim=(1, 2))
        for (ep, j, _), ep_err, h_err in zip(part, err_p.tolist(), err_h.tolist(), strict=True):
            yield ep, j, ep_err, h_err


def _summary(rows: list) -> dict:
    if not rows:
        return {"anchors": 0, "episodes": 0}
    p = np.array([r[1] for r in rows])
    h = np.array([r[2] for r in rows])
    return {"policy_mse": float(p.mean()), "hold_mse": float(h.mean()), "ratio_to_hold": float(p.mean() / max(h.mean(), 1e-12)),
            "policy_mse_median": float(np.median(p)), "anchors": len(rows), "episodes": len({r[0] for r in rows})}
