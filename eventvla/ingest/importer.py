"""``eventvla import-logs``: teleop logs -> a LeRobot v3 dataset plus the eventvla sidecar.

Logs are decoded and written by :mod:`eventvla.ingest.writer` (in this process, or in parts by
``workers`` processes merged in input order). Everything is written into a temporary sibling of
``output_dir`` that is renamed into place only when complete, so an interrupted import leaves no
dataset behind and a rerun starts clean (stale temporary folders of dead runs are removed).

At scale the import shards by rank (``RANK`` / ``WORLD_SIZE`` as torchrun and Slurm arrays set them,
like ``eventvla build-events``): rank r imports its contiguous share of the logs into
``<output_dir>/.ranks/rank-<r:05d>`` (renamed into place when complete, with a ``_SUCCESS`` marker and
``rank.json``; a finished rank is skipped on rerun), and one ``aggregate`` step merges the finished
ranks into ``output_dir``: the dataset a single process would have written.

Usage:
    report = import_logs(ImportConfig(inputs=["runs/x/logs"], output_dir="runs/x/dataset"))
    report.exit_code   # 0 clean, 3 recovered with loss, 4 bad episodes skipped
    # on each of N machines: RANK=r WORLD_SIZE=N, then once:
    import_logs(ImportConfig(output_dir="runs/x/dataset", aggregate=True))
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from eventvla import stage
from eventvla.errors import InputError, OutputExistsError, UsageError
from eventvla.ingest.config import ON_GAP, ON_MISSING, START_METHODS, STATE_AT, ImportConfig
from eventvla.ingest.readers import find_logs
from eventvla.ingest.writer import (
    ImportReport,
    Part,
    account,
    add_episode,
    build_dataset,
    decoded,
    features,
    merge_parts,
    split_logs,
)
from eventvla.io import DONE_MARKER, is_done, temp_sibling
from eventvla.io import rank_and_world as io_rank_and_world

__all__ = ["ImportReport", "add_episode", "features", "import_logs", "rank_and_world"]

SUMMARY_FILE = "import_summary.json"
CONFIG_FILE = "import_config.yaml"
RANKS_DIR = ".ranks"
RANK_FILE = "rank.json"
#: Fields that change only where and how the work runs, not what is written.
_RUNTIME_FIELDS = ("workers", "start_method", "rank", "world_size", "aggregate", "overwrite", "dry_run")


def import_logs(cfg: ImportConfig) -> ImportReport:
    """Imports every log of ``cfg.inputs`` into the LeRobot dataset ``cfg.output_dir`` (with ranks: this
    rank's share into its rank folder; with ``aggregate``: the finished ranks into ``output_dir``).

    Returns:
        The report; ``report.exit_code`` is 0, 3 (recovered with loss) or 4 (episodes skipped).

    Raises:
        LogError, InputError: a bad log without ``skip_bad``, or a rank missing at aggregation (exit code 1).
        UsageError, OutputExistsError: a bad option or an existing output (exit code 2).
        Nothing is left in the output folder.
    """
    _check_options(cfg)
    if cfg.aggregate:
        return aggregate_ranks(cfg)
    if not cfg.inputs:
        raise UsageError("no input logs: give PATH... (files or folders)")
    rank, world = rank_and_world(cfg)
    out = Path(cfg.output_dir)
    logs = find_logs(cfg.inputs)  # LogError (an InputError) names a missing or unreadable input
    if cfg.dry_run:
        return _dry_run(rank_dir(out, rank) if world > 1 else out, split_logs(logs, world)[rank], cfg)
    fp = _fingerprint(cfg, logs)
    if world == 1:
        _remove_stale_tmp(out)
    if stage.answer(out, fp, overwrite=cfg.overwrite, error=OutputExistsError, atomic=True) == "done":
        return ImportReport.from_dict(json.loads((out / SUMMARY_FILE).read_text()))
    if world > 1:
        return _import_rank(cfg, logs, rank, world, fp)
    from eventvla.config import to_dict, to_yaml
    from eventvla.io import atomic_dir

    with atomic_dir(out, overwrite=True) as tmp, _progress(len(logs)) as bar, _scratch(out) as scratch:
        tmp.rmdir()  # LeRobot creates its root itself; the name stays reserved for atomic_dir's rename
        part = build_dataset(tmp, logs, cfg, scratch, on_log=bar.update)
        _require_episodes(part, len(logs))
        part.report.output_dir = str(out)
        _finish(tmp, part, to_dict(cfg), to_yaml(cfg), fp)
    return part.report


def rank_and_world(cfg: ImportConfig) -> tuple[int, int]:
    """(rank, world_size) from the config or the launcher's environment, as ``eventvla build-events``
    (``eventvla.io.rank_and_world``: ``RANK``/``WORLD_SIZE``, else ``LOCAL_RANK``/``LOCAL_WORLD_SIZE``)."""
    return io_rank_and_world(cfg.rank, cfg.world_size)


def rank_dir(output_dir: Path | str, rank: int) -> Path:
    """Where rank ``rank`` of a sharded import writes: ``<output_dir>/.ranks/rank-<rank:05d>``."""
    return Path(output_dir) / RANKS_DIR / f"rank-{rank:05d}"


def _check_options(cfg: ImportConfig) -> None:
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
    if cfg.workers < 1:
        raise UsageError(f"workers={cfg.workers}, expected 1 or more")
    if cfg.start_method not in START_METHODS:
        raise UsageError(f"start_method={cfg.start_method!r}, expected one of {START_METHODS}")


def _dry_run(out: Path, logs: list[Path], cfg: ImportConfig) -> ImportReport:
    report = ImportReport(str(out), logs=len(logs), dry_run=True)
    with _progress(len(logs)) as bar:
        for result in decoded(logs, cfg):
            account(report, result, first_index=report.episodes)
            bar.update()
    return report


def _require_episodes(part: Part, n_logs: int) -> None:
    if not part.report.episodes:
        raise InputError(f"no episode imported from {n_logs} log(s); skipped: "
                         + "; ".join(f"{s['source']}: {s['reason']}" for s in part.report.skipped))


def _finish(root: Path, part: Part, config: dict[str, Any], config_yaml: str, fp: dict[str, Any],
            **summary_extra: Any) -> None:
    """The eventvla files beside LeRobot's: sidecar, resolved config, summary, the run record
    (``run_config.json``) and ``_SUCCESS`` last."""
    from eventvla.episodes import write_episode_infos
    from eventvla.io import atomic_write_json, atomic_write_text, mark_done
    from eventvla.provenance import git_commit, versions

    report = part.report
    write_episode_infos(root, part.infos)
    atomic_write_text(root / CONFIG_FILE, config_yaml)
    summary = {**report.to_dict(), "config": config, "versions": versions(), "git": git_commit(), **summary_extra}
    atomic_write_json(root / SUMMARY_FILE, summary)
    stage.record(root, fp)
    mark_done(root, {"episodes": report.episodes, "frames": report.frames, "exit_code": report.exit_code})


@contextlib.contextmanager
def _progress(total: int) -> Iterator[Any]:
    from tqdm import tqdm

    bar = tqdm(total=total, desc="import-logs", unit="log", disable=None)
    try:
        yield bar
    finally:
        bar.close()


@contextlib.contextmanager
def _scratch(beside: Path) -> Iterator[Path]:
    """A temporary sibling of ``beside`` for the workers' sub-datasets, removed afterwards (a killed run's
    is removed as stale by the next import, like its output's)."""
    path = temp_sibling(beside)
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


# ---------------------------------------------------------------------------- ranks
def _fingerprint(cfg: ImportConfig, logs: list[Path]) -> dict[str, Any]:
    """The import (:func:`eventvla.stage.fingerprint`): the config less where the work runs, and the full
    log list by what each log holds (the share of each rank is cut from it), not by where it sits."""
    return stage.fingerprint(cfg, resumable=_RUNTIME_FIELDS, outputs=("output_dir", "inputs"),
                             extra={"logs": [stage.identify(p) for p in logs]})


def _import_rank(cfg: ImportConfig, logs: list[Path], rank: int, world: int, fp: dict[str, Any]) -> ImportReport:
    """Rank ``rank`` of ``world``: its share of ``logs`` into :func:`rank_dir`, skipped when complete."""
    from eventvla.config import to_dict, to_yaml
    from eventvla.io import atomic_dir, atomic_write_json, atomic_write_text, mark_done

    share = split_logs(logs, world)[rank]
    target = rank_dir(cfg.output_dir, rank)
    fingerprint = {**fp, "world_size": world}
    if is_done(target) and not cfg.overwrite:
        marker = json.loads((target / RANK_FILE).read_text())
        if marker["fingerprint"] != fingerprint:
            raise OutputExistsError(f"{target / RANK_FILE}: this rank was written by an import with other "
                                    f"{_differences(marker['fingerprint'], fingerprint)}; use the same inputs and "
                                    "options, a new output_dir, or overwrite=true")
        return Part.from_dict(target, marker["part"]).report  # already complete: nothing to do
    for stale in target.parent.glob(f".{target.name}.tmp-*"):  # a killed run of this rank (only it writes here)
        shutil.rmtree(stale, ignore_errors=True)
    with atomic_dir(target, overwrite=True) as tmp, _progress(len(share)) as bar, _scratch(target) as scratch:
        tmp.rmdir()
        part = build_dataset(tmp, share, cfg, scratch, on_log=bar.update)
        tmp.mkdir(exist_ok=True)  # a rank whose logs were all skipped still finishes (no dataset)
        part.report.output_dir = str(target)
        atomic_write_text(tmp / CONFIG_FILE, to_yaml(cfg))
        atomic_write_json(tmp / RANK_FILE, {"rank": rank, "world_size": world, "fingerprint": fingerprint,
                                            "config": to_dict(cfg), "logs": [str(p) for p in share],
                                            "part": part.to_dict()})
        mark_done(tmp, {"rank": rank, "world_size": world, "episodes": part.report.episodes})
    return part.report


def _differences(old: dict[str, Any], new: dict[str, Any]) -> str:
    if old.get("logs") != new.get("logs"):
        return f"logs ({len(old.get('logs', []))} before, {len(new.get('logs', []))} now, or other contents)"
    return stage.differences(old, new) or "settings"


def aggregate_ranks(cfg: ImportConfig) -> ImportReport:
    """Merges the finished ranks of ``<output_dir>/.ranks`` into the dataset ``output_dir``, in rank order
    (the dataset, sidecar and summary of a single-process import of the same logs); the rank folders
    are removed with the old contents of ``output_dir`` once the merged dataset is in place.

    Raises:
        InputError: no finished rank, a rank missing or unfinished (named), or ranks of different
            imports (world size, options or logs).
        OutputExistsError: ``output_dir`` already holds a finished dataset and not ``overwrite``.
    """
    from eventvla.io import atomic_dir

    out = Path(cfg.output_dir)
    ranks = out / RANKS_DIR
    markers = {}
    for d in sorted(ranks.glob("rank-*")) if ranks.is_dir() else []:
        if re.fullmatch(r"rank-\d{5}", d.name) and is_done(d):
            markers[int(d.name[5:])] = json.loads((d / RANK_FILE).read_text())
    _, world = rank_and_world(cfg)
    worlds = {m["world_size"] for m in markers.values()} | ({world} if world > 1 else set())
    if not worlds:
        raise InputError(f"{ranks}: no finished rank to aggregate (expected rank-00000 ... each with {DONE_MARKER}, "
                         "written by `eventvla import-logs` under RANK/WORLD_SIZE with this output)")
    if len(worlds) > 1:
        raise InputError(f"{ranks}: ranks of different world sizes {sorted(worlds)} "
                         f"({ {r: m['world_size'] for r, m in markers.items()} }); rerun them with one world size")
    world = worlds.pop()
    missing = [r for r in range(world) if r not in markers]
    if missing:
        raise InputError(f"{ranks}: rank(s) {missing} of world_size {world} not finished (no "
                         f"{rank_dir(out, missing[0]) / DONE_MARKER}); run them (RANK={missing[0]} WORLD_SIZE={world}, "
                         "same inputs and output) before aggregating")
    for r in range(1, world):
        if markers[r]["fingerprint"] != markers[0]["fingerprint"]:
            raise InputError(f"{rank_dir(out, r) / RANK_FILE}: rank {r} imported with other "
                             f"{_differences(markers[0]['fingerprint'], markers[r]['fingerprint'])} than rank 0")
    fp = {k: v for k, v in markers[0]["fingerprint"].items() if k != "world_size"}
    if stage.answer(out, fp, overwrite=cfg.overwrite, error=OutputExistsError, atomic=True) == "done":
        return ImportReport.from_dict(json.loads((out / SUMMARY_FILE).read_text()))
    parts = [Part.from_dict(rank_dir(out, r), markers[r]["part"]) for r in range(world)]
    n_logs = len(markers[0]["fingerprint"]["logs"])
    _remove_stale_tmp(out)
    with atomic_dir(out, overwrite=True) as tmp:
        tmp.rmdir()
        merged = merge_parts(tmp, parts, markers[0]["config"]["repo_id"])
        _require_episodes(merged, n_logs)
        merged.report.output_dir = str(out)
        config_yaml = (rank_dir(out, 0) / CONFIG_FILE).read_text()
        _finish(tmp, merged, markers[0]["config"], config_yaml, fp, ranks=world)
    return merged.report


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
