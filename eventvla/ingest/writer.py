"""Logs -> one LeRobot v3 dataset, in this process or in parts written by worker processes.

With one worker the logs are decoded and written here, one after the other. With ``workers=N`` the
logs are cut into N contiguous shares (balanced by file size); each worker process decodes *and*
writes its share into a sub-dataset of its own, and the parent merges the sub-datasets in input
order with lerobot's own ``aggregate_datasets``. Contiguous shares merged in order give the episode
order, task indices and content of the one-worker import (tests/ingest/test_parallel.py).

Usage:
    part = build_dataset(root, logs, cfg, scratch=tmp_dir)  # root must not exist; LeRobot creates it
    part.report.episodes, part.infos                      # what import_logs writes beside it
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import queue
import shutil
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eventvla.episodes import EPISODE_FEATURES, EVENT_FEATURE, EpisodeInfo, episode_column_values
from eventvla.ingest.config import ImportConfig, vector_streams
from eventvla.ingest.decode import DISTRACTOR_EVENT, Episode, LogResult, decode_log
from eventvla.ingest.errors import EXIT_OK, EXIT_RECOVERED_WITH_LOSS, EXIT_SKIPPED, LogError
from eventvla.keys import ACTION, ENV_STATE, STAMP_PREFIX, STATE, image_key


@dataclass
class ImportReport:
    """What an import did (also written as ``import_summary.json``)."""

    output_dir: str
    logs: int = 0
    episodes: int = 0
    frames: int = 0
    frames_dropped: int = 0
    zero_stamps: dict[str, int] = field(default_factory=dict)  # stream -> messages that took their log time
    skipped: list[dict] = field(default_factory=list)
    losses: list[dict] = field(default_factory=list)
    episode_summaries: list[dict] = field(default_factory=list)
    dry_run: bool = False

    @property
    def exit_code(self) -> int:
        if self.skipped:
            return EXIT_SKIPPED
        return EXIT_RECOVERED_WITH_LOSS if self.losses else EXIT_OK

    def to_dict(self) -> dict[str, Any]:
        return {**dataclasses.asdict(self), "exit_code": self.exit_code}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ImportReport:
        return cls(**{f.name: data[f.name] for f in dataclasses.fields(cls)})

    def extend(self, other: ImportReport) -> None:
        """Appends the report of the logs that follow this report's (episode indices shifted)."""
        offset = self.episodes
        self.logs += other.logs
        self.episodes += other.episodes
        self.frames += other.frames
        self.frames_dropped += other.frames_dropped
        for stream, n in other.zero_stamps.items():
            self.zero_stamps[stream] = self.zero_stamps.get(stream, 0) + n
        self.skipped.extend(other.skipped)
        self.losses.extend(other.losses)
        self.episode_summaries.extend({**s, "episode_index": s["episode_index"] + offset}
                                      for s in other.episode_summaries)


@dataclass
class Part:
    """A dataset written from a run of consecutive logs, and what the sidecar and the summary need.

    Attributes:
        root: The LeRobot root (none exists there when no episode was written).
        report: Its report (episode indices from 0).
        infos: Its sidecar rows (episode indices from 0).
        names: The state and action names its features were created with.
        names_source: The log those names came from.
    """

    root: str
    report: ImportReport
    infos: list[EpisodeInfo] = field(default_factory=list)
    names: dict[str, list[str]] = field(default_factory=dict)
    names_source: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"report": self.report.to_dict(), "infos": [dataclasses.asdict(i) for i in self.infos],
                "names": self.names, "names_source": self.names_source}

    @classmethod
    def from_dict(cls, root: Path | str, data: dict[str, Any]) -> Part:
        tuples = ("perturbation_frames", "perturbation_kinds", "distractor_frames", "distractor_kinds")
        infos = [EpisodeInfo(**{**i, **{k: tuple(i.get(k, ())) for k in tuples}}) for i in data["infos"]]
        return cls(str(root), ImportReport.from_dict(data["report"]), infos, data["names"], data["names_source"])


def features(cfg: ImportConfig, names: dict[str, list[str]]) -> dict[str, dict]:
    """The LeRobot feature spec of the dataset (data/README.md section 2)."""
    tm = cfg.topic_map
    out: dict[str, dict] = {}
    for cam, spec in tm.cameras.items():
        h, w = spec.image_size or tm.image_size
        out[image_key(cam)] = {"dtype": "video" if cfg.use_videos else "image",
                                            "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    out[STATE] = {"dtype": "float32", "shape": (len(names["state"]),), "names": names["state"]}
    out[ACTION] = {"dtype": "float32", "shape": (len(names["action"]),), "names": names["action"]}
    if "environment_state" in names:
        out[ENV_STATE] = {"dtype": "float32", "shape": (len(names["environment_state"]),),
                          "names": names["environment_state"]}
    for stream in [*tm.cameras, *(v for v in vector_streams(tm) if v in names)]:  # (an optional one: when imported)
        out[STAMP_PREFIX + stream] = {"dtype": "float64", "shape": (1,), "names": None}
    for event in tm.events:
        out[f"event.{event}"] = dict(EVENT_FEATURE)
    # The episode's own metadata, on every frame, so that lerobot's dataset tools (which keep data
    # columns but not extra files) keep it: the sidecar is rebuilt from these (eventvla.episodes).
    out.update({key: dict(spec) for key, spec in EPISODE_FEATURES.items()})
    if cfg.on_gap == "keep":
        out["valid"] = {"dtype": "int8", "shape": (1,), "names": None}
    return out


def add_episode(dataset, ep: Episode) -> None:
    """Writes one decoded episode into a LeRobot dataset created with :func:`features`: its frames plus
    the per-frame episode columns (condition, task), with the instruction as LeRobot's ``task``."""
    keys = list(ep.frames)
    episode_columns = episode_column_values(ep.condition, ep.task)
    for t in range(ep.num_frames):
        dataset.add_frame({**{k: ep.frames[k][t] for k in keys}, **episode_columns, "task": ep.instruction})
    dataset.save_episode()


def split_logs(logs: list[Path], parts: int) -> list[list[Path]]:
    """``parts`` contiguous runs of ``logs`` (input order kept), balanced by file size: a log goes to
    the part its byte midpoint falls in. Deterministic for the same files; a part may be empty."""
    sizes = [max(_size(p), 1) for p in logs]
    total, acc = sum(sizes), 0
    out: list[list[Path]] = [[] for _ in range(parts)]
    for path, size in zip(logs, sizes, strict=True):
        out[min(parts - 1, (2 * acc + size) * parts // (2 * total))].append(path)
        acc += size
    return out


def _size(path: Path) -> int:
    if path.is_dir():  # a rosbag2 folder
        return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())
    return path.stat().st_size


def build_dataset(root: Path, logs: list[Path], cfg: ImportConfig, scratch: Path,
                  on_log: Callable[[], Any] | None = None) -> Part:
    """Writes the episodes of ``logs`` into a new LeRobot dataset at ``root``, in input order.

    Args:
        root: The dataset root; must not exist (LeRobot creates it). Nothing is created there when
            no episode is written (every log skipped).
        scratch: A folder for the workers' sub-datasets (``part-00000`` ...); the caller removes it.
        on_log: Called once per log done (progress).

    Raises:
        LogError: a bad log without ``skip_bad``, or logs whose state/action names differ; for the
            same logs the error a one-worker import raises.
    """
    shares = [s for s in split_logs(logs, max(1, min(cfg.workers, len(logs)))) if s]
    if len(shares) <= 1:
        return write_dataset(root, logs, cfg, on_log)
    parts = _write_parts(scratch, shares, cfg, on_log)
    return merge_parts(root, parts, cfg.repo_id, consume=True)


def write_dataset(root: Path, logs: list[Path], cfg: ImportConfig, on_log: Callable[[], Any] | None = None) -> Part:
    """Decodes ``logs`` one after the other and writes their episodes into a new dataset at ``root``."""
    from eventvla.lerobot_datasets import create_lerobot_dataset

    part = Part(str(root), ImportReport(str(root), logs=len(logs)))
    dataset = None
    for path in logs:
        result = decode_one(path, cfg)
        if on_log is not None:
            on_log()
        if dataset is not None and result.episodes:
            check_names(part, result.names, result.path)
        for ep in account(part.report, result, first_index=len(part.infos)):
            if dataset is None:
                dataset = create_lerobot_dataset(cfg.repo_id, cfg.topic_map.fps, features(cfg, result.names),
                                                 root=root, robot_type=cfg.topic_map.robot_type,
                                                 use_videos=cfg.use_videos, encoder_threads=_threads)
                part.names, part.names_source = result.names, result.path
            add_episode(dataset, ep)
            part.infos.append(episode_info(len(part.infos), ep))
    if dataset is not None:
        dataset.finalize()
        images = root / "images"
        if images.is_dir() and not any(f.is_file() for f in images.rglob("*")):
            # LeRobot's emptied staging folders of the frames it encoded to video or embedded in Parquet
            shutil.rmtree(images)
    return part


def check_names(first: Part, names: dict[str, list[str]], source: str) -> None:
    """Raises LogError when ``names`` (of the log ``source``) differ from those ``first`` was created with."""
    for stream in ("state", "action", "environment_state"):
        if names.get(stream) != first.names.get(stream):
            raise LogError(source, f"{stream} names {names.get(stream)} differ from {first.names.get(stream)} of "
                           f"{first.names_source}: one dataset needs the same names in every log "
                           f"(topic_map.{stream}.names selects and orders them)")


def merge_parts(root: Path, parts: list[Part], repo_id: str, consume: bool = False) -> Part:
    """Merges parts (datasets of consecutive runs of logs, in input order) into a new dataset at ``root``
    with lerobot's ``aggregate_datasets``; reports and sidecar rows are concatenated with their episode
    indices shifted. The parts' folders are left to the caller; with ``consume`` a single part with
    episodes is moved to ``root`` rather than merged.

    Raises:
        LogError: two parts were written with other state/action names.
    """
    merged = Part(str(root), ImportReport(str(root)))
    written = []
    for part in parts:
        offset = merged.report.episodes
        if part.report.episodes:
            if written:
                check_names(merged, part.names, part.names_source)
            else:
                merged.names, merged.names_source = part.names, part.names_source
            written.append(part)
        merged.report.extend(part.report)
        merged.infos.extend(dataclasses.replace(i, episode_index=i.episode_index + offset) for i in part.infos)
    if len(written) == 1 and consume:
        os.replace(written[0].root, root)
    elif written:  # (one part too: lerobot's merge copies only LeRobot's files)
        from eventvla.lerobot_datasets import aggregate_lerobot_datasets

        aggregate_lerobot_datasets([Path(p.root) for p in written], root, repo_id)
    return merged


# ---------------------------------------------------------------------------- worker processes
_progress = None  # in a worker: the queue that counts finished logs for the parent's progress bar
_threads: int | None = None  # in a worker: its share of the CPUs (None: the libraries' own defaults)


def _init_worker(q, threads: int) -> None:
    """A worker's progress queue, and its share of the CPUs for every library that would otherwise
    start one thread per core in each worker: the video encoder (SVT-AV1's ``lp``), OpenCV and torch."""
    global _progress, _threads
    _progress, _threads = q, threads
    import cv2
    import torch

    cv2.setNumThreads(threads)
    torch.set_num_threads(threads)


def _write_part(root: Path, logs: list[Path], cfg: ImportConfig) -> Part:
    return write_dataset(root, logs, cfg, on_log=lambda: _progress.put(1) if _progress is not None else None)


def _write_parts(scratch: Path, shares: list[list[Path]], cfg: ImportConfig, on_log) -> list[Part]:
    """One worker process per share writes ``scratch/part-<k:05d>``. Results are taken in input order,
    so the first failure reported is the first a one-worker import would meet."""
    import multiprocessing as mp

    ctx = mp.get_context(_start_method(cfg.start_method))
    done = ctx.Queue()
    scratch.mkdir(parents=True, exist_ok=True)
    threads = max(1, (os.cpu_count() or 1) // len(shares))
    with ProcessPoolExecutor(len(shares), mp_context=ctx, initializer=_init_worker, initargs=(done, threads)) as pool:
        futures = [pool.submit(_write_part, scratch / f"part-{k:05d}", share, cfg) for k, share in enumerate(shares)]
        parts: list[Part] = []
        first: Part | None = None  # the first part with episodes: every later one needs its names
        while len(parts) < len(futures):
            _count_done(done, on_log, timeout_s=0.1)
            for f in futures[len(parts):]:
                if not f.done():
                    break
                part = f.result()  # a worker's LogError is raised here, in input order
                if part.report.episodes and first is not None:
                    check_names(first, part.names, part.names_source)
                first = first or (part if part.report.episodes else None)
                parts.append(part)
    _count_done(done, on_log, timeout_s=0)
    return parts


def _start_method(name: str) -> str:
    """``auto``: ``fork`` on Linux, ``spawn`` elsewhere. A spawned worker imports lerobot's dataset code
    afresh (about 6 s of CPU: torch, torchvision, transformers), the sequential cost that kept 2 workers
    below 1 worker on 2 cores; a forked one starts with the parent's imports in a few ms. The workers
    are forked before this import creates any dataset, encoder or thread of its own (the fork that
    PyTorch's DataLoader makes on Linux, after the same imports)."""
    import sys

    if name == "auto":
        return "fork" if sys.platform.startswith("linux") else "spawn"
    return name


def _count_done(q, on_log, timeout_s: float) -> None:
    """Passes the logs the workers have finished to ``on_log``; waits up to ``timeout_s`` for the first."""
    try:
        q.get(timeout=timeout_s) if timeout_s else q.get_nowait()
        while True:
            if on_log is not None:
                on_log()
            q.get_nowait()
    except queue.Empty:
        pass


# ---------------------------------------------------------------------------- decoding
def decoded(logs: list[Path], cfg: ImportConfig) -> Iterator[LogResult]:
    """Decoded logs in input order, from ``cfg.workers`` processes (a dry run: nothing is written)."""
    if cfg.workers <= 1 or len(logs) == 1:
        for p in logs:
            yield decode_one(p, cfg)
        return
    import multiprocessing as mp

    workers = min(cfg.workers, len(logs))
    # spawn: the parent may hold threads of its own here (decode-only workers need not be fast to start).
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        # A bounded window of logs in flight: decoded episodes wait in memory only until accounted.
        pending: deque = deque()
        todo = iter(logs)
        for p in itertools.islice(todo, 2 * workers):
            pending.append(pool.submit(decode_one, p, cfg))
        while pending:
            r = pending.popleft().result()
            for p in itertools.islice(todo, 1):
                pending.append(pool.submit(decode_one, p, cfg))
            yield r


def decode_one(path: Path, cfg: ImportConfig) -> LogResult:
    """``decode_log``; with ``skip_bad`` a bad log comes back as a result listing it as skipped."""
    try:
        return decode_log(path, cfg)
    except LogError as err:
        if not cfg.skip_bad:
            raise
        return LogResult(str(path), skipped=[{"source": str(path), "episode": err.episode, "reason": err.problem}])


def account(report: ImportReport, result: LogResult, first_index: int) -> list[Episode]:
    """Adds one log's result to ``report``; returns its episodes (to be written from ``first_index``)."""
    report.skipped.extend(result.skipped)
    if result.loss:
        report.losses.append({"source": result.path, **result.loss})
    for k, ep in enumerate(result.episodes):
        report.episodes += 1
        report.frames += ep.num_frames
        report.frames_dropped += ep.summary["frames_dropped"]
        if ep.summary["piece"] == 0:  # counted over the log episode, repeated in each piece
            for stream, n in ep.summary["zero_stamps_fallback"].items():
                report.zero_stamps[stream] = report.zero_stamps.get(stream, 0) + n
        report.episode_summaries.append({"episode_index": first_index + k, "source": ep.source,
                                         "condition": ep.condition, "task": ep.task, **ep.summary})
    return result.episodes


def episode_info(index: int, ep: Episode) -> EpisodeInfo:
    """The sidecar row of an episode written as ``index``."""
    frames = sorted(ep.events.get("perturbation", []))
    distractors = sorted(ep.events.get(DISTRACTOR_EVENT, []))
    return EpisodeInfo(episode_index=index, task=ep.task, instruction=ep.instruction, condition=ep.condition,
                       num_frames=ep.num_frames, perturbation_frames=tuple(f for f, _ in frames),
                       perturbation_kinds=tuple(k for _, k in frames),
                       distractor_frames=tuple(f for f, _ in distractors),
                       distractor_kinds=tuple(k for _, k in distractors), source=ep.source,
                       summary={**ep.summary, "events": {k: v for k, v in ep.events.items()}})
