"""``eventvla build-events``: Algorithm 1 over a LeRobot dataset, written as event shards.

For every episode of the dataset (static and dynamic) and every anchor j = 0 .. T - H: one batched
policy call with flow noise seeded by (seed, episode, j), the anchor frame's vision features from that
same call, and all H - d prefix-MSE labels from one cumulative sum (:mod:`eventvla.events.labels`).
The last H - 1 frames of an episode are never anchors; their features come from
``policy.vision_encoder()``, once. Output: data/README.md section 3 (:mod:`eventvla.events.shards`).

Work is split by (rank, world_size) from the torchrun/Accelerate environment (``RANK``/``WORLD_SIZE``,
else ``LOCAL_RANK``/``LOCAL_WORLD_SIZE``), episodes round-robin; each rank commits groups of
``episodes_per_group`` episodes, so a rerun with the same output_dir skips what is complete. The
last rank to finish aggregates the manifest (or run ``aggregate=true`` afterwards).

Usage:
    cfg = BuildEventsConfig(dataset_dir="runs/x/dataset", policy_dir="runs/x/finetune/final",
                            output_dir="runs/x/events")
    manifest = build_events(cfg)
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from eventvla.errors import InputError
from eventvla.events import labels as L
from eventvla.events.shards import (
    RankWriter,
    ShardLayout,
    aggregate,
    feature_table,
    pairs_table,
    ranks_done,
)
from eventvla.io import atomic_write_json, rank_and_world
from eventvla.keys import ACTION
from eventvla.stage import RUN_CONFIG

SEED_RULE = "int.from_bytes(blake2b(f'{seed}:{episode}:{anchor}', digest_size=8), 'little') >> 1"
#: Where a pair's label comes from (``BuildEventsConfig.labels``).
LABELS = ("algorithm1", "annotated", "expert")
#: Fields that do not change what is written (where and how the work is split): free to differ on resume.
_RUNTIME_FIELDS = ("rank", "world_size", "aggregate", "overwrite")


@dataclass(frozen=True)
class BuildEventsConfig:
    """Schema of ``conf/build_events.yaml``.

    Attributes:
        dataset_dir: Root of the LeRobot v3 dataset (with ``meta/eventvla_episodes.jsonl``).
        repo_id: The dataset's repo id (a label; nothing is downloaded).
        policy_dir: A policy checkpoint directory ``load_policy`` accepts (the fine-tuned policy); the key
            was ``checkpoint`` (still read, with a warning, for one release).
        output_dir: The events directory written (data/README.md section 3).
        variant: Expected policy variant (``tiny`` | ``pi05``); empty accepts the checkpoint's.
        device: Overrides the checkpoint's device (``cpu``, ``cuda``, ``auto``); empty keeps it.
        delay_steps: d: prefixes k = 1 .. H - d are labelled (H is the checkpoint's chunk size).
        batch_size: Anchors per policy call (also frames per vision-encoder call).
        pool: Average-pool the square token grid by pool x pool before storing (1 = off).
        seed: Base seed of the flow noise; anchor j of episode e uses ``anchor_seed(seed, e, j)``.
        noise_scale: Scale of that flow noise (``PolicyHandle.noise_scale``): label with the sampler the
            deployment runs (1 = pi05's standard normal; 0 = the deterministic flow from zero noise).
        labels: What labels a pair: ``algorithm1`` (the paper: MSE of the demonstrated chunk against the
            policy's Â_j), ``annotated`` (1 when a perturbation marker of the log, the topic map's
            ``events.perturbation``, falls after the anchor and by the current frame, else 0: no policy
            prediction; a deviation from the paper, docs/events.md) or ``expert`` (sim logs only: Algorithm 1
            with the scripted operator answering the anchor's chunk request, the clean-label diagnostic;
            :mod:`eventvla.sim.expert_labels`). Every frame's features are the policy's either way.
        noise_samples: Â_j is the mean of this many flow-noise draws (``algorithm1``; 1 = the paper's one
            draw; sample s > 0 of anchor j seeds ``blake2b(f'{seed}:{episode}:{j}:{s}')``).
        label_dims: Names of the action dims (the dataset's ``features.action.names``) the label's
            prefix MSE averages over; empty = all of them, Algorithm 1 as written. The embedded
            world labels ``[x, y]``: its events displace the path in the table's plane, while z and the
            binary gripper follow the task's phase (descent, grasp, release), whose timing differs
            between policy and demonstrator in static scenes too (docs/events.md, "Event labels").
        episodes: Episode indices to label (empty = all).
        conditions: Conditions to label.
        short_episodes: ``skip`` (reported in the manifest) or ``error`` for episodes shorter than H.
        literal: Label with the literal Algorithm 1 (per-pair encoder passes; for checking, slow).
        episodes_per_group: Episodes per committed shard group (the resume granularity).
        rank: This worker's rank; -1 reads ``RANK`` / ``LOCAL_RANK`` (default 0).
        world_size: Number of workers; -1 reads ``WORLD_SIZE`` / ``LOCAL_WORLD_SIZE`` (default 1).
        aggregate: Only aggregate finished ranks into the manifest.
        overwrite: Delete an existing output_dir first (single process only).
        row_group_mib: Target uncompressed row-group size.
        max_file_mib: Shard files are rotated at this size.
        compression_level: zstd level.
    """

    dataset_dir: str = ""
    repo_id: str = "eventvla/dataset"
    policy_dir: str = ""
    output_dir: str = "events"
    variant: str = ""
    device: str = ""
    delay_steps: int = 5
    batch_size: int = 16
    pool: int = 1
    seed: int = 0
    noise_scale: float = 1.0
    labels: str = "algorithm1"
    noise_samples: int = 1
    label_dims: list[str] = field(default_factory=list)
    episodes: list[int] = field(default_factory=list)
    conditions: list[str] = field(default_factory=lambda: ["static", "dynamic"])
    short_episodes: str = "skip"
    literal: bool = False
    episodes_per_group: int = 4
    rank: int = -1
    world_size: int = -1
    aggregate: bool = False
    overwrite: bool = False
    row_group_mib: float = 32.0
    max_file_mib: float = 1024.0
    compression_level: int = 3
    RENAMED_KEYS: ClassVar[dict[str, str]] = {"checkpoint": "policy_dir"}


class BuildEventsError(InputError):
    """Bad input to the build (dataset, sidecar, checkpoint, output_dir)."""


def dist_env(cfg: BuildEventsConfig) -> tuple[int, int]:
    """(rank, world_size) from the config or the torchrun / Accelerate environment (``eventvla.io.rank_and_world``)."""
    return rank_and_world(cfg.rank, cfg.world_size)


class EpisodeFrames(Sequence):
    """The frames of one episode as ``LeRobotDataset[i]`` dicts, read on access (optionally cached)."""

    def __init__(self, dataset, start: int, stop: int, cache: bool = False):
        self.dataset, self.start, self.stop = dataset, start, stop
        self._cache: dict[int, dict] | None = {} if cache else None

    def __len__(self) -> int:
        return self.stop - self.start

    def __getitem__(self, i: int) -> dict:
        if not 0 <= i < len(self):
            raise IndexError(i)
        if self._cache is None:
            return self.dataset[self.start + i]
        if i not in self._cache:
            self._cache[i] = self.dataset[self.start + i]
        return self._cache[i]


def episode_ranges(dataset) -> dict[int, tuple[int, int]]:
    """episode_index -> (first, last + 1) absolute frame index in the dataset."""
    eps = dataset.meta.episodes
    return {int(e): (int(a), int(b)) for e, a, b in
            zip(eps["episode_index"], eps["dataset_from_index"], eps["dataset_to_index"], strict=True)}


def episode_actions(dataset, start: int, stop: int) -> np.ndarray:
    """(T, action_dim) demonstrated actions of one episode, in robot units."""
    return np.asarray(dataset.hf_dataset.with_format("numpy", columns=[ACTION])[start:stop][ACTION],
                      dtype=np.float32)


def _open_output(cfg: BuildEventsConfig, out: Path, ckpt: Path, world: int) -> str:
    """The answer to what ``output_dir`` holds (:func:`eventvla.stage.answer`): "done", "resume" or "new"
    (recorded). The fingerprint, ``run_config.json``, is the config without the per-rank fields, with the
    dataset and the checkpoint by what they hold, and the world size (how episodes map to ranks), which
    the aggregation reads back."""
    from eventvla import stage
    from eventvla.config import to_dict
    from eventvla.provenance import sha256_tree

    fp = stage.fingerprint(cfg, resumable=_RUNTIME_FIELDS, inputs=("dataset_dir", "policy_dir"),
                           extra={"world_size": world})
    state = stage.answer(out, fp, overwrite=cfg.overwrite, error=BuildEventsError,
                         legacy=lambda: {**stage.legacy_record(to_dict(cfg), _RUNTIME_FIELDS, cfg.RENAMED_KEYS),
                                         "checkpoint_sha256": sha256_tree(ckpt), "world_size": world})
    if state == "new":
        stage.record(out, fp)
    return state


def _select_episodes(cfg: BuildEventsConfig, root: Path, ranges: dict[int, tuple[int, int]]):
    from eventvla.episodes import SIDECAR, read_episode_infos

    try:
        infos = read_episode_infos(root)
    except (FileNotFoundError, ValueError) as err:
        raise BuildEventsError(str(err)) from err
    by_index = {e.episode_index: e for e in infos}
    missing = sorted(set(ranges) - set(by_index))
    if missing:
        raise BuildEventsError(f"{root / SIDECAR}: no entry for episodes {missing[:10]} of the dataset")
    for e in infos:
        if e.episode_index in ranges and e.num_frames != ranges[e.episode_index][1] - ranges[e.episode_index][0]:
            raise BuildEventsError(f"{root / SIDECAR}: episode {e.episode_index} num_frames={e.num_frames}, "
                                   f"the dataset has {ranges[e.episode_index][1] - ranges[e.episode_index][0]}")
    unknown = sorted(set(cfg.episodes) - set(ranges))
    if unknown:
        raise BuildEventsError(f"episodes={unknown}: not in the dataset {root} ({len(ranges)} episodes)")
    wanted = sorted(cfg.episodes) if cfg.episodes else sorted(ranges)
    return [by_index[e] for e in wanted if by_index[e].condition in cfg.conditions]


def label_dim_indices(label_dims: Sequence[str], names: Sequence[str] | None, info_path: Path) -> list[int] | None:
    """The indices of ``label_dims`` among the action's dim names (None = all dims).

    Raises:
        BuildEventsError: a name is unknown or repeated, or the dataset names no action dims.
    """
    if not label_dims:
        return None
    if not names:
        raise BuildEventsError(f"label_dims={list(label_dims)}: {info_path} names no dims for "
                               f"features.{ACTION}.names (expected a list of dim names)")
    unknown = [d for d in label_dims if d not in names]
    if unknown or len(set(label_dims)) != len(label_dims):
        raise BuildEventsError(f"label_dims={list(label_dims)}: expected distinct names among {info_path} "
                               f"features.{ACTION}.names = {list(names)}" + (f"; unknown {unknown}" if unknown else ""))
    return [list(names).index(d) for d in label_dims]


def _literal_chunks(policy, frames, actions, episode: int, cfg: BuildEventsConfig, passes: L.Passes,
                    dims: list[int] | None):
    """The literal algorithm's pairs recast as the fast path's chunks (each frame's first encoding)."""
    lit = L.label_episode_literal(policy, frames, actions, episode, cfg.seed, cfg.delay_steps, cfg.pool, passes,
                                  dims, cfg.noise_samples)
    num_k = policy.chunk_size - cfg.delay_steps
    per_frame: dict[int, np.ndarray] = {}
    for j, f, za, zc in zip(lit.anchor_frame, lit.current_frame, lit.z_anchor, lit.z_current, strict=True):
        per_frame.setdefault(int(j), za)
        per_frame.setdefault(int(f), zc)
    anchors = np.unique(lit.anchor_frame)
    frames_idx = np.arange(len(frames))
    # Frames T-d+1 .. T-1 are in no pair (k stops at H - d) but are stored like every frame.
    unused = [int(f) for f in frames_idx if int(f) not in per_frame]
    if unused:
        encoded = L.CountingEncoder(policy, passes)(L.stack_images([frames[f] for f in unused], policy.cameras))
        per_frame.update(zip(unused, L.pool_tokens(encoded, cfg.pool), strict=True))
    yield L.EpisodeChunk(frames_idx, np.stack([per_frame[int(f)] for f in frames_idx]), anchors,
                         lit.score.reshape(len(anchors), num_k))


def validate(cfg: BuildEventsConfig) -> None:
    """Raises BuildEventsError naming the config key whose value is out of range."""
    if cfg.short_episodes not in ("skip", "error"):
        raise BuildEventsError(f"short_episodes={cfg.short_episodes!r}: expected 'skip' or 'error'")
    if cfg.pool < 1 or cfg.batch_size < 1 or cfg.episodes_per_group < 1:
        raise BuildEventsError("pool, batch_size and episodes_per_group must be >= 1")
    if not cfg.noise_scale >= 0:
        raise BuildEventsError(f"noise_scale={cfg.noise_scale}: expected >= 0")
    if cfg.labels not in LABELS or cfg.noise_samples < 1 or (cfg.literal and cfg.labels != "algorithm1"):
        raise BuildEventsError(f"labels={cfg.labels!r} (one of {LABELS}; literal=true labels algorithm1 only), "
                               f"noise_samples={cfg.noise_samples} (>= 1)")


def build_events(cfg: BuildEventsConfig, hook: Callable[[str, int], None] | None = None) -> dict[str, Any]:
    """Runs this rank's share of the build; the last rank to finish writes the manifest.

    Args:
        cfg: The resolved config.
        hook: Called as ``hook("chunk", episode)`` after each written chunk and ``hook("group", g)``
            after each committed group (tests use it to interrupt a run).

    Returns:
        The manifest when this call aggregated, else this rank's summary.

    Raises:
        BuildEventsError: bad dataset, sidecar, checkpoint or output_dir (the message names which).
    """
    from eventvla.config import save_resolved

    out = Path(cfg.output_dir)
    rank, world = dist_env(cfg)
    if cfg.aggregate:
        return _aggregate_only(out)
    validate(cfg)
    root, ckpt = Path(cfg.dataset_dir), Path(cfg.policy_dir)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise BuildEventsError(f"dataset_dir={root}: no meta/info.json (expected a LeRobot v3 dataset)")
    action_names = (json.loads(info_path.read_text()).get("features", {}).get(ACTION) or {}).get("names")
    dims = label_dim_indices(cfg.label_dims, action_names, info_path)  # before anything is written
    policy = _load(cfg, ckpt)
    horizon, num_k = policy.chunk_size, policy.chunk_size - cfg.delay_steps
    if num_k < 1:
        raise BuildEventsError(f"delay_steps={cfg.delay_steps}: must be below the checkpoint's chunk size {horizon}")
    if cfg.labels == "annotated":
        _check_markers(cfg, root)  # before anything is written
    if _open_output(cfg, out, ckpt, world) == "done":
        return json.loads((out / "manifest.json").read_text())

    dataset, ranges = _open_dataset(cfg, policy, root)
    selected = _select_episodes(cfg, root, ranges)
    run_info = _run_info(cfg, policy, dataset, ckpt, root, dims, action_names)
    atomic_write_json(out / "ranks" / "run_info.json", run_info)
    layout = ShardLayout(row_group_bytes=int(cfg.row_group_mib * 2**20), max_file_bytes=int(cfg.max_file_mib * 2**20),
                         compression_level=cfg.compression_level)
    writer = RankWriter(out, rank, world, layout)
    mine = selected[rank::world]
    groups = [mine[i:i + cfg.episodes_per_group] for i in range(0, len(mine), cfg.episodes_per_group)]
    pending = [(g, eps) for g, eps in enumerate(groups) if not writer.is_complete(g)]
    short = [e.episode_index for _, eps in pending for e in eps if e.num_frames < horizon]
    if short and cfg.short_episodes == "error":
        raise BuildEventsError(f"episodes {short} are shorter than the chunk size H={horizon} "
                               "(short_episodes=skip reports and skips them)")
    passes, started = L.Passes(), time.perf_counter()
    total = sum(L.num_anchors(e.num_frames, horizon) for _, eps in pending for e in eps)
    from tqdm.auto import tqdm

    with tqdm(total=total, unit="anchor", desc=f"build-events rank {rank}/{world}", dynamic_ncols=True) as bar:
        for g, eps in pending:
            rows = [_episode_row(e, horizon) for e in eps]
            with writer.group(g, rows) as gw:
                for info in eps:
                    if info.num_frames < horizon:
                        continue
                    _label_one(policy, dataset, ranges, info, cfg, passes, gw, bar, hook, dims)
            if hook:
                hook("group", g)
    wall = time.perf_counter() - started
    summary = {"rank": rank, "world_size": world, "anchors": total, "wall_s": round(wall, 3),
               "anchors_per_s": round(total / wall, 2) if wall > 0 else None, "passes": dataclasses.asdict(passes),
               "skipped_short": short}
    save_resolved(cfg, out)
    writer.finish(summary)
    if ranks_done(out, world):
        return aggregate(out, world, run_info)
    return summary


def _open_dataset(cfg: BuildEventsConfig, policy, root: Path):
    """The dataset and its episode frame ranges, checked against the policy's cameras and feature grid."""
    from eventvla.lerobot_datasets import lerobot_dataset

    dataset = lerobot_dataset(cfg.repo_id, root=root)
    missing_cams = [c for c in policy.cameras if c not in dataset.meta.features]
    if missing_cams:
        raise BuildEventsError(f"{root}: the policy's cameras {missing_cams} are not dataset features")
    tokens = policy.feature_shape[1]
    side = int(round(tokens ** 0.5))
    if cfg.pool > 1 and (side * side != tokens or side % cfg.pool):
        raise BuildEventsError(f"pool={cfg.pool}: the {tokens} tokens per camera do not form a grid divisible by it")
    return dataset, episode_ranges(dataset)


def _run_info(cfg: BuildEventsConfig, policy, dataset, ckpt: Path, root: Path, dims, action_names) -> dict[str, Any]:
    """``ranks/run_info.json``: what the aggregation writes into the manifest (the labels' settings and
    provenance)."""
    from eventvla.config import to_dict
    from eventvla.provenance import git_commit, sha256_tree, versions

    horizon = policy.chunk_size
    n_cams, tokens, width = policy.feature_shape
    return {
        "chunk_size": horizon, "delay_steps": cfg.delay_steps, "num_prefix": horizon - cfg.delay_steps, "fps": float(dataset.meta.fps),
        "cameras": list(policy.cameras), "feature_shape": [n_cams, tokens // cfg.pool ** 2, width],
        "pool": cfg.pool, "variant": policy.variant, "checkpoint": str(ckpt),
        "checkpoint_sha256": sha256_tree(ckpt), "dataset_dir": str(root), "base_seed": cfg.seed,
        "seed_rule": SEED_RULE, "noise_scale": float(cfg.noise_scale), "literal": cfg.literal,
        "labels": cfg.labels, "noise_samples": cfg.noise_samples,
        "label_space": "policy.normalize_actions (absolute-action q01/q99 -> [-1, 1])",
        "label_dims": list(cfg.label_dims) if dims is not None else list(action_names or []),
        "feature_source": "anchor frames: the predict call's own forward (projector output); "
                          "frames T-H+1..T-1: policy.vision_encoder()",
        "config": {k: v for k, v in to_dict(cfg).items() if k not in ("rank", "world_size")},
        "versions": versions(), "git": git_commit(),
    }


def _load(cfg: BuildEventsConfig, ckpt: Path):
    from eventvla.policy.adapter import PolicyCheckpointError, load_policy

    if not ckpt.is_dir():
        raise BuildEventsError(f"policy_dir={ckpt}: not a directory (expected a policy checkpoint)")
    try:
        policy = load_policy(ckpt, expect_variant=cfg.variant or None, device=cfg.device or None)
    except PolicyCheckpointError as err:
        raise BuildEventsError(f"policy_dir: {err}") from err
    policy.noise_scale = float(cfg.noise_scale)
    return policy


def _episode_row(info, horizon: int) -> dict:
    row = {"episode_index": info.episode_index, "task": info.task, "condition": info.condition,
           "num_frames": info.num_frames, "perturbation_frames": list(info.perturbation_frames),
           "distractor_frames": list(info.distractor_frames)}
    if info.num_frames < horizon:
        row["skipped"] = f"{info.num_frames} frames < chunk size {horizon}"
    return row


def _label_one(policy, dataset, ranges, info, cfg: BuildEventsConfig, passes, gw, bar, hook,
               dims: list[int] | None) -> None:
    policy.use_task(info.task)  # a policy with one LoRA adapter per task labels with the episode's
    start, stop = ranges[info.episode_index]
    frames = EpisodeFrames(dataset, start, stop, cache=cfg.literal)
    actions = episode_actions(dataset, start, stop)
    ep = info.episode_index
    if cfg.literal:
        chunks = _literal_chunks(policy, frames, actions, ep, cfg, passes, dims)
    else:
        reference = _expert_reference(info, actions, policy.chunk_size) if cfg.labels == "expert" else None
        marked = list(info.perturbation_frames) if cfg.labels == "annotated" else None
        chunks = L.label_episode(policy, frames, actions, ep, cfg.seed, cfg.delay_steps, cfg.batch_size, cfg.pool,
                                 passes, dims, cfg.noise_samples, reference, marked)
    for chunk in chunks:
        gw.write_features(feature_table(ep, chunk.frames, policy.cameras, chunk.features))
        if chunk.scores is not None:
            gw.write_pairs(pairs_table(ep, info.task, info.condition, chunk.anchors, chunk.scores,
                                       policy.chunk_size, cfg.delay_steps))
            bar.update(len(chunk.anchors))
        if hook:
            hook("chunk", ep)


def _check_markers(cfg: BuildEventsConfig, root: Path) -> None:
    """``labels=annotated`` needs perturbation markers in the episodes it labels."""
    from eventvla.episodes import SIDECAR, read_episode_infos

    try:
        infos = read_episode_infos(root)
    except (FileNotFoundError, ValueError) as err:
        raise BuildEventsError(str(err)) from err
    chosen = [e for e in infos if (not cfg.episodes or e.episode_index in cfg.episodes) and e.condition in cfg.conditions]
    if not any(e.perturbation_frames for e in chosen):
        raise BuildEventsError(f"labels=annotated: no selected episode of {root / SIDECAR} has a perturbation marker "
                               "(perturbation_frames, from the topic map's events.perturbation): this rig records "
                               "none; label with labels=algorithm1")


def _expert_reference(info, actions: np.ndarray, horizon: int) -> np.ndarray:
    """The scripted expert's chunk at every anchor of a sim episode (``labels=expert``), re-simulated from its log."""
    from eventvla.sim.expert_labels import ExpertLabelError, expert_chunks

    try:
        return expert_chunks(info.source, actions, horizon)
    except ExpertLabelError as err:
        raise BuildEventsError(f"labels=expert, episode {info.episode_index}: {err}") from err


def _aggregate_only(out: Path) -> dict[str, Any]:
    run_path, info_path = out / RUN_CONFIG, out / "ranks" / "run_info.json"
    if not run_path.is_file() or not info_path.is_file():
        raise BuildEventsError(f"{out}: no {RUN_CONFIG} / ranks/run_info.json: nothing was built there")
    world = json.loads(run_path.read_text())["world_size"]
    try:
        return aggregate(out, world, json.loads(info_path.read_text()))
    except ValueError as err:
        raise BuildEventsError(str(err)) from err
