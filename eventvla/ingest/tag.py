"""``eventvla tag-episodes``: a dataset recorded with lerobot -> the per-episode tags every later stage reads.

``lerobot-record`` writes a LeRobot v3 dataset with cameras, state, action and one task string per
episode, but nothing says which episodes are the static demonstrations (what ``finetune`` trains on
and ``calibrate`` thresholds on) and which were perturbed. This stage adds that: each episode's
condition (``static`` / ``dynamic``), its task name and, optionally, the frames at which the scene was
perturbed. It writes them as ``import-logs`` does (the same feature specs and sidecar writer,
:mod:`eventvla.episodes`): the ``episode.condition`` / ``episode.task`` / ``event.perturbation`` data
columns, which lerobot's dataset tools keep, through lerobot's own ``modify_features`` (the copy
``lerobot-edit-dataset`` makes), and ``meta/eventvla_episodes.jsonl``.

Where the tags come from: per episode and field, the first source that gives a value. The condition:
episode ranges (``static``, ``dynamic``), rules on lerobot's task string (``match``), a CSV or JSON
file (``tags_file``), the dataset's own tags (so a second run changes only what it names); an episode
left without one is an error. The task name: ``task_names`` rules, ``task``, the file, the dataset's
own, else lerobot's task string as an identifier (``"Pick the cube"`` -> ``pick_the_cube``). The
perturbation frames: ``perturbations``, the file, the dataset's own, else none.

In place (the default) the new dataset replaces the old by a rename once complete; ``output_dir``
writes a new one beside it, as ``lerobot-edit-dataset --new_root`` does. The same tags twice give the
same dataset.

Usage:
    eventvla tag-episodes runs/lab/dataset static=[0-19] dynamic=[20-39] task=pick_place
    eventvla tag-episodes runs/lab/dataset --tags tags.csv --output runs/lab/tagged
    tag_episodes(TagConfig(dataset_dir="runs/lab/dataset", match={"move": "dynamic"}, static=["all"]))
"""

from __future__ import annotations

import csv
import json
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eventvla.episodes import (
    CONDITION_COLUMN,
    CONDITIONS,
    EPISODE_FEATURES,
    EVENT_FEATURE,
    PERTURBATION_COLUMN,
    SIDECAR,
    TASK_COLUMN,
    EpisodeInfo,
    episode_column_values,
    infos_from_columns,
    read_episode_infos,
    write_episode_infos,
)
from eventvla.errors import InputError, MissingInputError, OutputExistsError, UsageError

#: Columns of a tags file (CSV header or JSON keys); ``episode_index`` is required.
TAG_FIELDS = ("episode_index", "condition", "task", "perturbation_frames")
CONFIG_FILE = "tag_config.yaml"
#: What lerobot writes at a dataset's root (the rest, e.g. import-logs' summary, is carried over).
LEROBOT_ENTRIES = ("meta", "data", "videos", "images")


class TagError(InputError):
    """A tag that names what the dataset does not hold, or a value that is not a tag (exit code 1)."""


@dataclass(frozen=True)
class TagConfig:
    """``eventvla tag-episodes``.

    Attributes:
        dataset_dir: The LeRobot v3 dataset (as lerobot-record wrote it, or one tagged before).
        output_dir: Where the tagged dataset goes; empty = in place (replaced atomically).
        tags_file: CSV (header ``episode_index,condition,task,perturbation_frames``, frames separated
            by spaces) or JSON (a list of objects with those keys); empty cells keep the tag as it is.
        static: Episodes that are static demonstrations: indices and inclusive ranges
            (``[0-19,25]``) or ``[all]``.
        dynamic: Episodes whose scene was perturbed, the same way.
        match: ``{text: condition}``: episodes whose lerobot task string contains ``text``
            (case-insensitive) take that condition.
        task: The task name of every episode (empty: ``task_names``, the file, the dataset's own,
            else lerobot's task string as an identifier).
        task_names: ``{text: name}``: episodes whose lerobot task string contains ``text`` take that
            task name (wins over ``task``).
        perturbations: ``{episode: [frames]}``: frames (0-based, on the dataset's fps grid) at which the
            scene changed; dynamic episodes only.
        overwrite: Replace an existing ``output_dir``.
    """

    dataset_dir: str = ""
    output_dir: str = ""
    tags_file: str = ""
    static: list[str] = field(default_factory=list)
    dynamic: list[str] = field(default_factory=list)
    match: dict[str, str] = field(default_factory=dict)
    task: str = ""
    task_names: dict[str, str] = field(default_factory=dict)
    perturbations: dict[int, list[int]] = field(default_factory=dict)
    overwrite: bool = False


def tag_episodes(cfg: TagConfig) -> list[EpisodeInfo]:
    """Tags every episode of ``cfg.dataset_dir`` and writes the tagged dataset; returns the sidecar rows.

    Raises:
        TagError: an episode or frame the dataset does not hold, an unknown condition, a tags file with
            an unknown column, a dataset without lerobot's task column, an episode left untagged.
        InputError: a LeRobot v2.1 dataset (the message gives lerobot's conversion command).
        OutputExistsError: ``output_dir`` exists and not ``overwrite``.
    """
    from eventvla.config import to_yaml
    from eventvla.io import atomic_dir, atomic_write_text
    from eventvla.lerobot_datasets import edit_features, episode_rows, require_v3

    if not cfg.dataset_dir:
        raise UsageError("no dataset: give DATASET (a LeRobot v3 dataset folder)")
    root = Path(cfg.dataset_dir)
    info = require_v3(root)
    _require_task_column(root, info)
    episodes = episode_rows(root)
    infos = resolve_tags(cfg, episodes, existing_tags(root))
    out = Path(cfg.output_dir) if cfg.output_dir else root
    in_place = out.resolve() == root.resolve()
    if not in_place and out.exists() and not cfg.overwrite:
        raise OutputExistsError(f"{out} already exists (pass overwrite=true to replace it)")
    add = _columns(root, infos)
    remove = [c for c in add if c in info["features"]]
    with atomic_dir(out, overwrite=True) as tmp:
        tmp.rmdir()  # lerobot creates the new root itself
        edit_features(root, tmp, add, remove)
        for entry in sorted(root.iterdir()):  # what is not lerobot's (import-logs' summary, a README)
            if entry.name not in LEROBOT_ENTRIES and not (tmp / entry.name).exists():
                (shutil.copytree if entry.is_dir() else shutil.copy2)(entry, tmp / entry.name)
        write_episode_infos(tmp, infos)
        atomic_write_text(tmp / CONFIG_FILE, to_yaml(cfg))
    return infos


def existing_tags(root: Path) -> dict[int, EpisodeInfo]:
    """The dataset's own tags by episode (its sidecar, else its episode columns; none when untagged)."""
    if (root / SIDECAR).is_file():
        return {e.episode_index: e for e in read_episode_infos(root)}
    try:  # the columns directly: read_episode_infos would also write a sidecar into the source dataset
        return {e.episode_index: e for e in infos_from_columns(root)}
    except MissingInputError:  # no episode.condition column: an untagged dataset
        return {}


def resolve_tags(cfg: TagConfig, episodes: list[dict], existing: dict[int, EpisodeInfo]) -> list[EpisodeInfo]:
    """Each episode's tags from the layers the module docstring lists, checked against the dataset.

    Args:
        episodes: lerobot's episode rows (``episode_index``, ``length``, ``tasks``).
        existing: The dataset's own tags by episode.
    """
    lengths = {e["episode_index"]: e["length"] for e in episodes}
    instruction = {e["episode_index"]: (e["tasks"] or [""])[0] for e in episodes}
    tags: dict[int, dict[str, Any]] = {i: {} for i in lengths}
    for i, old in existing.items():
        if i in tags:
            tags[i] = {"condition": old.condition, "task": old.task, "perturbation_frames": list(old.perturbation_frames)}
    for i, row in _read_tags_file(cfg.tags_file, lengths).items():
        tags[i].update(row)
    for i in lengths:
        condition = _matching(cfg.match, instruction[i], "match", i)
        if condition is not None:
            tags[i]["condition"] = condition
    named = {}
    for key in ("static", "dynamic"):
        for i in _episodes(getattr(cfg, key), key, lengths):
            if named.setdefault(i, key) != key:
                raise TagError(f"episode {i} is in both static= and dynamic=; give each episode one condition")
            tags[i]["condition"] = key
    for i in lengths:
        name = _matching(cfg.task_names, instruction[i], "task_names", i) or cfg.task or tags[i].get("task")
        tags[i]["task"] = name or _identifier(instruction[i]) or "task"
    for key, frames in cfg.perturbations.items():
        (i,) = _episodes([str(key)], f"perturbations.{key}", lengths)
        tags[i]["perturbation_frames"] = list(frames)
    return [_info(i, tags[i], lengths[i], instruction[i], existing.get(i)) for i in sorted(lengths)]


def _info(index: int, tag: dict[str, Any], length: int, instruction: str, old: EpisodeInfo | None) -> EpisodeInfo:
    """One episode's sidecar row; what the tags leave unchanged (kinds, source, summary) is kept."""
    condition = tag.get("condition")
    if condition is None:
        raise TagError(f"episode {index} has no condition: name it in static= or dynamic=, a match= rule or the "
                       f"tags file (condition one of {CONDITIONS})")
    if condition not in CONDITIONS:
        raise TagError(f"episode {index}: condition {condition!r}, expected one of {CONDITIONS}")
    frames = tuple(sorted({int(f) for f in tag.get("perturbation_frames", ())}))
    bad = [f for f in frames if not 0 <= f < length]
    if bad:
        raise TagError(f"episode {index}: perturbation frames {bad} outside its {length} frames (0..{length - 1})")
    if frames and condition == "static":
        raise TagError(f"episode {index}: static, but with perturbation frames {list(frames)}; tag it dynamic "
                       "or drop the frames")
    kinds = old.perturbation_kinds if old is not None and old.perturbation_frames == frames else ("unknown",) * len(frames)
    return EpisodeInfo(episode_index=index, task=str(tag["task"]), instruction=instruction, condition=condition,
                       num_frames=length, perturbation_frames=frames, perturbation_kinds=tuple(kinds),
                       source=old.source if old is not None else "", summary=dict(old.summary) if old is not None else {})


def _episodes(selectors: list[str], key: str, lengths: dict[int, int]) -> list[int]:
    """Episode indices of ``["0-19", "25"]`` or ``["all"]``.

    Raises:
        UsageError: a selector that is neither an index, a range nor ``all``.
        TagError: an episode the dataset does not hold.
    """
    out: list[int] = []
    for selector in selectors:
        text = str(selector).strip()
        if text == "all":
            out += sorted(lengths)
            continue
        m = re.fullmatch(r"(\d+)(?:\s*-\s*(\d+))?", text)
        if not m:
            raise UsageError(f"{key}: {text!r} is not an episode index, a range (0-19) or 'all'")
        lo, hi = int(m.group(1)), int(m.group(2) or m.group(1))
        missing = [i for i in range(lo, hi + 1) if i not in lengths]
        if missing or hi < lo:
            raise TagError(f"{key}: episode(s) {text} not in the dataset, which holds episodes "
                           f"{min(lengths)}..{max(lengths)} ({len(lengths)} episodes)")
        out += list(range(lo, hi + 1))
    return out


def _matching(rules: dict[str, str], instruction: str, key: str, index: int) -> str | None:
    """The value of the rules whose text lerobot's task string contains (None: no rule matches)."""
    hits = {value for text, value in rules.items() if str(text).lower() in instruction.lower()}
    if len(hits) > 1:
        raise TagError(f"{key}: episode {index} (task {instruction!r}) matches rules with different values "
                       f"{sorted(hits)}; make the texts more specific")
    return hits.pop() if hits else None


def _identifier(text: str) -> str:
    """``"Pick the cube."`` -> ``pick_the_cube``."""
    return re.sub(r"[^0-9a-z]+", "_", text.lower()).strip("_")


def _read_tags_file(path_text: str, lengths: dict[int, int]) -> dict[int, dict[str, Any]]:
    """Rows of a tags file by episode: only the cells that are given.

    Raises:
        TagError: a missing file, an unknown column, a row without ``episode_index`` or naming an
            episode the dataset does not hold, a malformed value; the message names the file and row.
    """
    if not path_text:
        return {}
    path = Path(path_text).expanduser()
    if not path.is_file():
        raise TagError(f"tags_file={path_text}: no such file")
    if path.suffix.lower() == ".json":
        try:
            rows = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise TagError(f"{path}: not JSON ({err})") from err
        if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
            raise TagError(f"{path}: expected a JSON list of objects with keys {list(TAG_FIELDS)}")
    elif path.suffix.lower() == ".csv":
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    else:
        raise TagError(f"tags_file={path_text}: expected a .csv or .json file")
    out: dict[int, dict[str, Any]] = {}
    for n, row in enumerate(rows, 1):
        where = f"{path}: row {n}"
        unknown = sorted(set(row) - set(TAG_FIELDS))
        if unknown:
            raise TagError(f"{where}: unknown column(s) {unknown}, expected {list(TAG_FIELDS)}")
        try:
            index = int(row.get("episode_index", ""))
        except (TypeError, ValueError) as err:
            raise TagError(f"{where}: episode_index {row.get('episode_index')!r}, expected an integer") from err
        if index not in lengths:
            raise TagError(f"{where}: episode {index} not in the dataset, which holds episodes "
                           f"{min(lengths)}..{max(lengths)}")
        cells = {k: v for k, v in row.items() if k != "episode_index" and v not in (None, "")}
        if isinstance(cells.get("perturbation_frames"), str):
            try:
                cells["perturbation_frames"] = [int(f) for f in re.split(r"[\s;,]+", cells["perturbation_frames"].strip())]
            except ValueError as err:
                raise TagError(f"{where}: perturbation_frames {row['perturbation_frames']!r}, expected frame "
                               "indices separated by spaces") from err
        out[index] = cells
    return out


def _require_task_column(root: Path, info: dict) -> None:
    """lerobot's task of each frame (``task_index`` into ``meta/tasks.parquet``): the instruction."""
    if "task_index" not in info.get("features", {}) or not (root / "meta" / "tasks.parquet").is_file():
        raise TagError(f"{root / 'meta' / 'info.json'}: no 'task_index' feature or no meta/tasks.parquet: the "
                       "dataset has no task column (lerobot's language instruction of each frame); record it with "
                       "lerobot-record --dataset.single_task=... or LeRobotDataset.add_frame(..., task=...)")


def _columns(root: Path, infos: list[EpisodeInfo]) -> dict[str, tuple[Any, dict]]:
    """The episode columns' values for every frame, in the order lerobot's ``modify_features`` reads the
    data files (sorted), with their specs."""
    import numpy as np
    import pyarrow as pa
    import pyarrow.parquet as pq

    files = sorted((root / "data").glob("*/*.parquet"))
    table = pa.concat_tables([pq.read_table(f, columns=["episode_index", "frame_index"]) for f in files])
    episode, frame = table["episode_index"].to_numpy(), table["frame_index"].to_numpy()
    by_index = {e.episode_index: e for e in infos}
    codes = np.zeros(len(episode), np.int8)
    tasks = np.empty(len(episode), dtype=object)
    flags = np.zeros(len(episode), np.int8)
    for i, e in by_index.items():
        rows = episode == i
        values = episode_column_values(e.condition, e.task)
        codes[rows], tasks[rows] = values[CONDITION_COLUMN][0], values[TASK_COLUMN]
        flags[rows & np.isin(frame, list(e.perturbation_frames))] = 1
    columns = {CONDITION_COLUMN: codes, TASK_COLUMN: tasks, PERTURBATION_COLUMN: flags}
    specs = {**EPISODE_FEATURES, PERTURBATION_COLUMN: EVENT_FEATURE}
    return {name: (columns[name], dict(specs[name])) for name in columns}

