"""How well a policy checkpoint reproduces the demonstrations: action-chunk error per condition.

For anchors ``j`` of each episode (every ``anchor_stride`` frames, full chunks only) the policy predicts
``Â_j`` from frame ``j`` (flow noise seeded per (episode, anchor)) and is compared with the demonstrated
``A_j`` two ways:

* the MSE over all H steps and action dims in the policy's normalised action space (the event-label
  space), and
* in units a person can judge: the mean absolute error of x, y and z in mm (over the chunk, and of
  its first action, where a bias shows), and the gripper's open/close agreement (the share of steps
  where predicted and demonstrated gripper commands fall on the same side of 0.5).

The trivial baseline holds still, holding the *command* the robot was executing at frame ``j`` (the
demonstrated action of frame ``j - 1``; frame 0: its own), as a robot told to wait would: holding the
measured state instead would count the gripper's squeeze on a held cube as an error. Static episodes are
the checkpoint's held-out ones when it has any; dynamic anchors are split by whether the chunk window
contains a perturbation (there the demo reacts and a static-trained policy should not).

Usage:
    report = evaluate_policy("runs/x/finetune", "runs/x/dataset")
    python benchmarks/policy_eval.py --checkpoint runs/x/finetune --dataset runs/x/dataset
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from eventvla.episodes import read_episode_infos
from eventvla.keys import ACTION

# Chunk steps whose x-y-z error is reported on its own (``policy_mm_step<k>``, ``hold_mm_step<k>``).
MM_STEPS = (0, 10, 25, 45)


def evaluate_policy(checkpoint: Path | str, dataset_root: Path | str, anchor_stride: int = 10,
                    max_episodes: int = 20, batch_size: int = 16, device: str = "cpu",
                    static_episodes: list[int] | None = None, noise_scale: float = 1.0) -> dict:
    """Chunk MSE of the policy and of holding still, per condition.

    Args:
        static_episodes: Static episodes to score; default: the checkpoint's held-out static episodes
            when it was trained on this dataset, else its training episodes (``static_source='train'``),
            else every static episode (``'all_static'``: a checkpoint trained on another dataset).
        noise_scale: The policy's flow-noise scale (``PolicyHandle.noise_scale``).

    Returns:
        ``{"static": {...}, "dynamic": {...}, "dynamic_perturbed": {...}, "dynamic_unperturbed": {...},
        "static_source": str, ...}``; each block: ``policy_mse``, ``hold_mse``, ``ratio_to_hold``
        (normalised space, all dims), ``policy_mse_xyz``, ``hold_mse_xyz``, ``ratio_to_hold_xyz``
        (without the gripper), ``policy_mm`` / ``hold_mm`` (mean abs x, y, z error in mm over the chunk),
        ``policy_mm_step<k>`` / ``hold_mm_step<k>`` for k in ``MM_STEPS`` (the k-th action of the chunk;
        the first action's signed mean in ``policy_bias_mm_step0``),
        ``policy_gripper_agreement`` / ``hold_gripper_agreement`` (0..1), ``anchors``, ``episodes``.
    """
    import torch

    from eventvla.policy.adapter import load_policy
    from eventvla.policy.data import balanced_order

    policy = load_policy(checkpoint, device=device)
    policy.noise_scale = float(noise_scale)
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
        for row in scored:
            ep, j = row["episode"], row["anchor"]
            if condition == "static":
                rows["static"].append(row)
            else:
                window = range(j, j + policy.chunk_size)
                hit = any(p in window for p in infos[ep].perturbation_frames)
                rows["dynamic_perturbed" if hit else "dynamic_unperturbed"].append(row)
    rows["dynamic"] = rows["dynamic_perturbed"] + rows["dynamic_unperturbed"]
    report = {k: _summary(v) for k, v in rows.items()}
    report.update({"noise_scale": float(noise_scale), "static_source": source, "checkpoint": str(checkpoint), "dataset_root": str(dataset_root),
                   "anchor_stride": anchor_stride, "space": "normalize_actions (dataset q01/q99 -> [-1, 1])",
                   "hold": "the command being executed at the anchor (demonstrated action of the previous frame)",
                   "variant": policy.variant})
    return report


def _score(policy, root, episodes, stride, batch_size):
    """Yields one row per full-chunk anchor of ``episodes``: the errors of the policy and of holding
    (task by task: a policy with one LoRA adapter per task predicts each episode with its task's)."""
    import torch

    from eventvla.episodes import read_episode_infos
    from eventvla.policy.data import open_dataset
    from eventvla.policy.memory import arrow_table, column_array

    ds = open_dataset(root, episodes, policy.chunk_size)
    table = arrow_table(ds.hf_dataset)
    ep_col, frame_col = column_array(table, "episode_index"), column_array(table, "frame_index")
    action_col = column_array(table, ACTION).astype(np.float32)
    task_of = {e.episode_index: e.task for e in read_episode_infos(root)}
    todo: dict[str, list] = {}
    for ep in episodes:
        rows = np.flatnonzero(ep_col == ep)
        n = len(rows)
        for j in range(0, n - policy.chunk_size + 1, stride):
            prev = rows[max(j - 1, 0)]  # the command being executed when frame j was observed
            todo.setdefault(task_of[int(ep)], []).append((int(ep), int(frame_col[rows[j]]), int(rows[j]), action_col[prev]))
    xyz = slice(0, min(3, policy.action_dim))
    parts = []
    for task, anchors in todo.items():
        parts += [(task, anchors[k:k + batch_size]) for k in range(0, len(anchors), batch_size)]
    for task, part in parts:
        policy.use_task(task)
        items = [ds[r] for _, _, r, _ in part]
        out = policy.predict_chunk(policy.make_batch(items),
                                   policy.flow_noise([ep * 100_003 + j for ep, j, _, _ in part]))
        demo = torch.stack([it[ACTION] for it in items]).float()
        hold = torch.as_tensor(np.stack([cmd for *_, cmd in part]))[:, None, :].expand_as(demo)
        for (ep, j, _, _), d, p, h in zip(part, demo, out.actions.float(), hold, strict=True):
            yield {"episode": ep, "anchor": j, **_errors(policy, d, p, "policy", xyz), **_errors(policy, d, h, "hold", xyz)}


def _errors(policy, demo, pred, name: str, xyz: slice) -> dict[str, float]:
    """One chunk's errors of ``pred`` against ``demo`` (both (H, action_dim) robot units)."""
    nd, npred = policy.normalize_actions(demo), policy.normalize_actions(pred)
    diff_mm = (pred[:, xyz] - demo[:, xyz]) * 1000.0
    out = {f"{name}_mse": float(((npred - nd) ** 2).mean()),
           f"{name}_mse_xyz": float(((npred[:, xyz] - nd[:, xyz]) ** 2).mean()),
           f"{name}_mm": float(diff_mm.abs().mean()), f"{name}_bias_mm_step0": float(diff_mm[0].mean())}
    # by step index: how far into the chunk the open-loop prediction stays usable (the longest gap runs
    # H - d of these actions without a new observation)
    out.update({f"{name}_mm_step{k}": float(diff_mm[k].abs().mean()) for k in MM_STEPS if k < len(diff_mm)})
    if policy.action_dim > 3:  # the gripper: the last action dimension, a 0 (closed) .. 1 (open) command
        out[f"{name}_gripper_agreement"] = float(((pred[:, -1] > 0.5) == (demo[:, -1] > 0.5)).float().mean())
    return out


def _summary(rows: list[dict]) -> dict:
    if not rows:
        return {"anchors": 0, "episodes": 0}
    out = {k: float(np.mean([r[k] for r in rows])) for k in rows[0] if k not in ("episode", "anchor")}
    out["ratio_to_hold"] = out["policy_mse"] / max(out["hold_mse"], 1e-12)
    out["ratio_to_hold_xyz"] = out["policy_mse_xyz"] / max(out["hold_mse_xyz"], 1e-12)
    out["policy_mse_median"] = float(np.median([r["policy_mse"] for r in rows]))
    out.update(anchors=len(rows), episodes=len({r["episode"] for r in rows}))
    return out
