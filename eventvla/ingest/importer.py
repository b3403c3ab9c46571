"""``eventvla import-logs``: teleop logs -> a LeRobot v3 dataset plus the eventvla sidecar.

Logs are decoded and resampled in worker processes (one log per task, results in input order); the
parent writes frames into LeRobot sequentially. Everything is written into a temporary sibling of
``output_dir`` that is renamed into place only when complete, so an interrupted import leaves no
dataset behind and a rerun starts clean (stale temporary folders of dead runs are removed).

Usage:
    report = import_logs(ImportConfig(inputs=["runs/x/logs"], output_dir="runs/x/dataset"))
    report.exit_code   # 0 clean, 3 recovered with loss, 4 bad episodes skipped
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import re
import shutil
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from eventvla.episodes import CONDITION_COLUMN, CONDITIONS, TASK_COLUMN, EpisodeInfo, write_episode_infos
from eventvla.errors import InputError, OutputExistsError, UsageError
from eventvla.ingest.config import ON_GAP, ON_MISSING, STATE_AT, ImportConfig
from eventvla.ingest.decode import Episode, LogResult, decode_log
from eventvla.ingest.errors import (
    EXIT_OK,
    EXIT_RECOVERED_WITH_LOSS,
    EXIT_SKIPPED,
    LogError,
)
from eventvla.ingest.readers import find_logs

SUMMARY_FILE = "import_summary.json"
CONFIG_FILE = "import_config.yaml"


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


def features(cfg: ImportConfig, names: dict[str, list[str]]) -> dict[str, dict]:
    """The LeRobot feature spec of the dataset (data/README.md section 2)."""
    tm = cfg.topic_map
    out: dict[str, dict] = {}
    for cam, spec in tm.cameras.items():
        h, w = spec.image_size or tm.image_size
        out[f"observation.images.{cam}"] = {"dtype": "video" if cfg.use_videos else "image",
                                            "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    out["observation.state"] = {"dtype": "float32", "shape": (len(names["state"]),), "names": names["state"]}
    out["action"] = {"dtype": "float32", "shape": (len(names["action"]),), "names": names["action"]}
    for stream in [*tm.cameras, "state", "action"]:
        out[f"stamp.{stream}"] = {"dtype": "float64", "shape": (1,), "names": None}
    for event in tm.events:
        out[f"event.{event}"] = {"dtype": "int8", "shape": (1,), "names": None}
    # The episode's own metadata, on every frame, so that lerobot's dataset tools (which keep data
    # columns but not extra files) keep it: the sidecar is rebuilt from these (eventvla.episodes).
    out[CONDITION_COLUMN] = {"dtype": "int8", "shape": (1,), "names": None}  # index into CONDITIONS
    out[TASK_COLUMN] = {"dtype": "string", "shape": (1,), "names": None}
    if cfg.on_gap == "keep":
        out["valid"] = {"dtype": "int8", "shape": (1,), "names": None}
    return out


def import_logs(cfg: ImportConfig) -> ImportReport:
    """Imports every log of ``cfg.inputs`` into the LeRobot dataset ``cfg.output_dir``.

    Returns:
        The report; ``report.exit_code`` is 0, 3 (recovered with loss) or 4 (episodes skipped).

    Raises:
        LogError, InputError: a bad log without ``skip_bad`` (exit code 1).
        UsageError, OutputExistsError: a bad option or an existing output (exit code 2).
        Nothing is left in the output folder.
    """
    if cfg.on_missing not in ON_MISSING:
        raise UsageError(f"on_missing={cfg.on_missing!r}, expected one of {ON_MISSING}")
    if cfg.on_gap not in ON_GAP:
        raise UsageError(f"on_gap={cfg.on_gap!r}, expected one of {ON_GAP}")
    for name, size in [("topic_map.image_size", cfg.topic_map.image_size)] + [
            (f"topic_map.cameras.{c}.image_size", s.image_size) for c, s in cfg.topic_map.cameras.items() if s.image_size]:
        if len(size) != 2 or min(size) < 1:
            raise UsageError(f"{name}={list(size)}, expected [height, width] (two positive ints)")
    if cfg.topic_map.state_at not in STATE_AT:
        raise UsageError(f"topic_map.state_at={cfg.topic_map.state_at!r}, expected one of {STATE_AT}")
    if not cfg.inputs:
        raise UsageError("no input logs: give PATH... (files or folders)")
    out = Path(cfg.output_dir)
    _remove_stale_tmp(out)
    if out.exists() and not cfg.overwrite and not cfg.dry_run:
        raise OutputExistsError(f"{out} already exists (pass overwrite=true to replace it)")
    logs = find_logs(cfg.inputs)  # LogError (an InputError) names a missing or unreadable input
    report = ImportReport(str(out), logs=len(logs), dry_run=cfg.dry_run)
    if cfg.dry_run:
        for result in _decoded(logs, cfg):
            _account(report, result, first_index=report.episodes)
        return report
    from eventvla.io import atomic_dir

    with atomic_dir(out, overwrite=cfg.overwrite) as tmp:
        _write(tmp, logs, cfg, report)
    return report


def _write(tmp: Path, logs: list[Path], cfg: ImportConfig, report: ImportReport) -> None:
    from eventvla.config import save_resolved, to_dict
    from eventvla.io import atomic_write_json, mark_done
    from eventvla.lerobot_datasets import create_lerobot_dataset
    from eventvla.provenance import git_commit, versions

    tmp.rmdir()  # LeRobot creates its root itself; the name stays reserved for atomic_dir's rename
    dataset, infos = None, []
    for result in _decoded(logs, cfg):
        for ep in _account(report, result, first_index=len(infos)):
            if dataset is None:
                dataset = create_lerobot_dataset(cfg.repo_id, cfg.topic_map.fps, features(cfg, result.names),
                                                 root=tmp, robot_type=cfg.topic_map.robot_type,
                                                 use_videos=cfg.use_videos)
            add_episode(dataset, ep)
            infos.append(_info(len(infos), ep))
    if dataset is None:
        raise InputError(f"no episode imported from {len(logs)} log(s); skipped: "
                        + "; ".join(f"{s['source']}: {s['reason']}" for s in report.skipped))
    dataset.finalize()
    images = tmp / "images"
    if images.is_dir() and not any(f.is_file() for f in images.rglob("*")):
        # LeRobot's emptied staging folders of the frames it encoded to video or embedded in Parquet
        shutil.rmtree(images)
    write_episode_infos(tmp, infos)
    save_resolved(cfg, tmp, CONFIG_FILE)
    summary = {**report.to_dict(), "config": to_dict(cfg), "versions": versions(), "git": git_commit()}
    atomic_write_json(tmp / SUMMARY_FILE, summary)
    mark_done(tmp, {"episodes": report.episodes, "frames": report.frames, "exit_code": report.exit_code})


def _decoded(logs: list[Path], cfg: ImportConfig) -> Iterator[LogResult]:
    """Decoded logs in input order, from ``cfg.workers`` processes; bad logs end the import unless skip_bad."""
    from tqdm import tqdm

    bar = tqdm(total=len(logs), desc="import-logs", unit="log", disable=None)
    try:
        yield from _results(logs, cfg, bar)
    finally:
        bar.close()


def _results(logs: list[Path], cfg: ImportConfig, bar) -> Iterator[LogResult]:
    if cfg.workers <= 1 or len(logs) == 1:
        for p in logs:
            r = _decode_one(p, cfg)
            bar.update()
            yield r
        return
    import multiprocessing as mp

    # spawn: the parent holds torch/lerobot threads, which fork does not carry safely.
    workers = min(cfg.workers, len(logs))
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        # A bounded window of logs in flight: decoded episodes wait in memory only until written.
        pending: deque = deque()
        todo = iter(logs)
        for p in itertools.islice(todo, 2 * workers):
            pending.append(pool.submit(_decode_one, p, cfg))
        while pending:
            r = pending.popleft().result()
            for p in itertools.islice(todo, 1):
                pending.append(pool.submit(_decode_one, p, cfg))
            bar.update()
            yield r


def _decode_one(path: Path, cfg: ImportConfig) -> LogResult:
    try:
        return decode_log(path, cfg)
    except LogError as err:
        if not cfg.skip_bad:
            raise
        return LogResult(str(path), skipped=[{"source": str(path), "episode": err.episode, "reason": err.problem}])


def _account(report: ImportReport, result: LogResult, first_index: int) -> list[Episode]:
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


def add_episode(dataset, ep: Episode) -> None:
    """Writes one decoded episode into a LeRobot dataset created with :func:`features`: its frames plus
    the per-frame episode columns (condition, task), with the instruction as LeRobot's ``task``."""
    keys = list(ep.frames)
    episode_columns = {CONDITION_COLUMN: np.array([CONDITIONS.index(ep.condition)], np.int8), TASK_COLUMN: ep.task}
    for t in range(ep.num_frames):
        dataset.add_frame({**{k: ep.frames[k][t] for k in keys}, **episode_columns, "task": ep.instruction})
    dataset.save_episode()


def _info(index: int, ep: Episode) -> EpisodeInfo:
    frames = sorted(ep.events.get("perturbation", []))
    return EpisodeInfo(episode_index=index, task=ep.task, instruction=ep.instruction, condition=ep.condition,
                       num_frames=ep.num_frames, perturbation_frames=tuple(f for f, _ in frames),
                       perturbation_kinds=tuple(k for _, k in frames), source=ep.source,
                       summary={**ep.summary, "events": {k: v for k, v in ep.events.items()}})


def _remove_stale_tmp(out: Path) -> None:
    """Removes temporary siblings (``.<name>.tmp-<pid>-<hex>``) left by imports that were killed."""
    if not out.parent.is_dir():
        return
    pattern = re.compile(rf"^\.{re.escape(out.name)}\.tmp-(\d+)-[0-9a-f]+$")
    for p in out.parent.iterdir():
        m = pattern.match(p.name)
        if m and not _alive(int(m.group(1))):
            shutil.rmtree(p, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
