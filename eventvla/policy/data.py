"""The policy's view of a LeRobot v3 dataset: episode selection by condition, action chunks, stats.

pi05 trains on action chunks (H future actions per frame, via ``delta_timestamps``); its
normalisation uses quantiles (``q01``/``q99``). With relative actions the model's action statistics
are those of ``action - state`` over valid chunks (lerobot's ``compute_relative_action_stats``); the
absolute action statistics are kept too, as the label space of ``PolicyHandle.normalize_actions``.

Usage:
    episodes = select_episodes(root, "static")
    dataset = open_dataset(root, episodes, chunk_size=50)
    stats = policy_stats(dataset, chunk_size=50, relative=True)
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from eventvla.episodes import read_episode_infos
from eventvla.errors import MissingInputError
from eventvla.keys import ACTION, STATE, TASK

SELECTIONS = ("static", "dynamic", "all", "none")
#: Keys of a dataset item that the policy uses (the rest, e.g. stamps, stays out of batches).


def select_episodes(root: Path | str, condition: str, exclude: list[int] | tuple[int, ...] = (),
                    by_task: dict[str, str] | None = None) -> list[int]:
    """Episode indices of a condition (``static``, ``dynamic`` or ``all``) from the sidecar.

    ``by_task`` maps a task to the condition its episodes are selected by instead (e.g.
    ``{"moving_target": "all"}``, or ``none`` to leave the task out); tasks it does not name take
    ``condition``.

    Raises:
        ValueError: unknown condition, a task the dataset does not hold, or no episode matches.
        MissingInputError: the dataset has no ``meta/eventvla_episodes.jsonl``.
    """
    by_task = dict(by_task or {})
    for key, value in [("episodes", condition)] + [(f"episodes_by_task.{t}", c) for t, c in by_task.items()]:
        if value not in SELECTIONS:
            raise ValueError(f"{key}={value!r}: expected one of {SELECTIONS}")
    infos = read_episode_infos(root)
    unknown = sorted(set(by_task) - {e.task for e in infos})
    if unknown:
        raise ValueError(f"{Path(root)}/meta/eventvla_episodes.jsonl: episodes_by_task names {unknown}, "
                         f"expected tasks of the dataset {sorted({e.task for e in infos})}")
    chosen = sorted(e.episode_index for e in infos if e.episode_index not in set(exclude)
                    and by_task.get(e.task, condition) in ("all", e.condition))
    if not chosen:
        chosen_by = f"{condition}" + (f" (episodes_by_task={by_task})" if by_task else "")
        raise ValueError(f"{Path(root)}/meta/eventvla_episodes.jsonl: no episodes selected by episodes={chosen_by} "
                         f"(of {len(infos)}) left to train on")
    return chosen


def split_heldout(episodes: list[int], n_heldout: int, tasks: dict[int, str] | None = None) -> tuple[list[int], list[int]]:
    """(train, held-out): ``n_heldout`` episodes held out, the last ones by index of each task in turn
    (so every task is represented when ``tasks`` maps episode -> task)."""
    if n_heldout >= len(episodes):
        raise ValueError(f"heldout_episodes={n_heldout} leaves none of {len(episodes)} episodes to train on")
    order = balanced_order(sorted(episodes, reverse=True), tasks)
    heldout = sorted(order[:n_heldout])
    return [e for e in episodes if e not in set(heldout)], heldout


def balanced_order(episodes: list[int], tasks: dict[int, str] | None) -> list[int]:
    """``episodes`` interleaved task by task (round robin, each task's order kept)."""
    if not tasks:
        return list(episodes)
    groups: dict[str, list[int]] = {}
    for e in episodes:
        groups.setdefault(tasks.get(e, ""), []).append(e)
    out, lists = [], [groups[k] for k in sorted(groups)]
    for i in range(max(map(len, lists), default=0)):
        out.extend(g[i] for g in lists if i < len(g))
    return out


def balanced_by_task(dataset, tasks: dict[int, str]):
    """``dataset`` with each task's frames repeated until every task has as many as the largest (a
    ``Subset`` of repeated indices, so that shuffled batches sample the tasks equally often).

    Args:
        dataset: A dataset of :func:`open_dataset` (its ``hf_dataset`` rows are its items, in order).
        tasks: Episode index -> task.
    """
    import torch

    from eventvla.policy.memory import arrow_table, column_array

    rows: dict[str, list[int]] = {}
    for i, episode in enumerate(column_array(arrow_table(dataset.hf_dataset), "episode_index").tolist()):
        rows.setdefault(tasks.get(int(episode), ""), []).append(i)
    most = max(map(len, rows.values()), default=0)
    index = [i for r in rows.values() for i in r * (most // len(r)) + r[: most % len(r)]]
    return torch.utils.data.Subset(dataset, sorted(index))


def open_dataset(root: Path | str, episodes: list[int] | None, chunk_size: int, with_chunks: bool = True,
                 in_memory: bool = True):
    """A ``LeRobotDataset`` over ``episodes`` whose items carry the H-step action chunk.

    With ``in_memory`` (and PNG frames rather than video), the items come from
    :class:`eventvla.policy.memory.InMemoryChunks`: the same items, decoded once (lerobot's per-item
    reads dominated the CPU training step).

    Frames near an episode's end get chunks padded with the last action (``action_is_pad`` marks them).
    """
    from eventvla.lerobot_datasets import lerobot_dataset

    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise MissingInputError(f"{root}/meta/info.json: missing; expected a LeRobot v3 dataset directory")
    probe = lerobot_dataset(repo_id=f"local/{root.name}", root=root, episodes=episodes[:1] if episodes else None)
    fps = probe.meta.fps
    delta = {ACTION: [i / fps for i in range(chunk_size)]} if with_chunks else None
    dataset = lerobot_dataset(repo_id=f"local/{root.name}", root=root, episodes=episodes, delta_timestamps=delta)
    has_video = any(ft["dtype"] == "video" for ft in dataset.meta.features.values())
    if in_memory and with_chunks and not has_video:
        from eventvla.policy.memory import InMemoryChunks

        return InMemoryChunks(dataset, chunk_size)
    return dataset


def policy_stats(dataset, chunk_size: int, relative: bool, exclude_joints: tuple[str, ...] = ("gripper",)) -> dict:
    """Normalisation statistics for the policy: state, (relative) action chunks, absolute actions.

    Computed over the dataset's selected episodes (the training subset), as numpy arrays. Relative
    chunk statistics cover every frame's chunk as training sees it (past an episode's end the last
    action repeats, as lerobot pads it), so episodes shorter than H count too.
    """
    from eventvla.policy.adapter import ABS_ACTION_STATS
    from eventvla.policy.memory import arrow_table, column_array

    # Straight from arrow: indexing the formatted hf_dataset by column decoded every row's images too.
    table = arrow_table(dataset.hf_dataset)
    state = column_array(table, STATE).astype(np.float64)
    action = column_array(table, ACTION).astype(np.float64)
    stats = {STATE: _quantile_stats(state), ABS_ACTION_STATS: _quantile_stats(action)}
    if not relative:
        stats[ACTION] = stats[ABS_ACTION_STATS]
        return stats
    names = dataset.meta.features[ACTION].get("names") or []
    mask = np.array([not any(x in str(n).lower() for x in exclude_joints) for n in names] or [True] * action.shape[1])
    episode = column_array(table, "episode_index")
    chunks = []
    for ep in np.unique(episode):
        rows = np.flatnonzero(episode == ep)
        a, s = action[rows], state[rows]
        idx = np.minimum(np.arange(len(rows))[:, None] + np.arange(chunk_size)[None, :], len(rows) - 1)
        chunks.append((a[idx] - s[:, None, :] * mask[None, None, :]).reshape(-1, a.shape[1]))
    stats[ACTION] = _quantile_stats(np.concatenate(chunks))
    return stats


def _quantile_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    q = {f"q{p:02d}": np.quantile(x, p / 100, axis=0) for p in (1, 10, 50, 90, 99)}
    return {"mean": x.mean(0), "std": x.std(0), "min": x.min(0), "max": x.max(0), "count": np.array([len(x)]), **q}


def batch_for_policy(item_batch: dict[str, Any], cameras: tuple[str, ...]) -> dict[str, Any]:
    """The keys of a collated dataset batch that the pre-processor needs.

    ``action_is_pad`` marks the chunk steps past the episode end; lerobot 0.7's pi05 leaves them out
    of the loss (0.6 trained on the repeated last action).
    """
    keep = (*cameras, STATE, ACTION, f"{ACTION}_is_pad", TASK)
    return {k: item_batch[k] for k in keep if k in item_batch}


class Rehearsal:
    """Frames of another dataset (the base corpus) mixed into every training batch: ``count`` of them,
    drawn with a generator seeded by ``(seed, step)``, so a resumed run draws what the uninterrupted
    one would have, with no sampler state to save.

    Usage:
        rehearsal = Rehearsal(open_dataset(base_corpus, episodes, 50), count=8, seed=0)
        raw = rehearsal.mix(raw, step)
    """

    def __init__(self, dataset, count: int, seed: int):
        self.dataset, self.count, self.seed = dataset, int(count), int(seed)

    def mix(self, batch: dict[str, Any], step: int) -> dict[str, Any]:
        """``batch`` (a collated dict) with ``count`` rehearsal frames appended along the batch axis.

        Raises:
            ValueError: the rehearsal frames lack keys of ``batch`` (datasets of other features).
        """
        import torch
        from torch.utils.data import default_collate

        g = torch.Generator().manual_seed(self.seed * 1_000_003 + int(step))
        picks = torch.randint(len(self.dataset), (self.count,), generator=g).tolist()
        extra = default_collate([self.dataset[i] for i in picks])
        missing = sorted(set(batch) - set(extra))
        if missing:
            raise ValueError(f"rehearsal frames have no {missing} (the fine-tune's dataset has them)")
        return {k: torch.cat([v, extra[k].to(v.dtype)]) if isinstance(v, torch.Tensor) else list(v) + list(extra[k])
                for k, v in batch.items()}
