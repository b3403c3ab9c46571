"""Per-episode metadata that LeRobot's own episode table has no column for.

A LeRobot v3 dataset written by ``eventvla import-logs`` carries, beside lerobot's ``meta/``, one
JSON Lines sidecar ``meta/eventvla_episodes.jsonl`` with one :class:`EpisodeInfo` per episode:
the task name, the condition (``static`` or ``dynamic``) that later stages select on, the frames at
which the scene was perturbed, and where the episode came from. See data/README.md.

Usage:
    infos = read_episode_infos(dataset_root)
    static = [e.episode_index for e in infos if e.condition == "static"]
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from eventvla.errors import MissingInputError
from eventvla.io import atomic_write_text

SIDECAR = Path("meta") / "eventvla_episodes.jsonl"
CONDITIONS = ("static", "dynamic")
#: Per-frame data columns that carry the episode's condition (int8 index into CONDITIONS) and task
#: name (string): lerobot's dataset tools keep data columns (not the sidecar), so the sidecar is
#: rebuilt from them when it is missing.
CONDITION_COLUMN = "episode.condition"
TASK_COLUMN = "episode.task"
PERTURBATION_COLUMN = "event.perturbation"
#: The LeRobot feature specs of the episode columns (data/README.md section 2): ``import-logs`` creates
#: its datasets with them, ``tag-episodes`` adds them to a dataset lerobot recorded.
EPISODE_FEATURES = {CONDITION_COLUMN: {"dtype": "int8", "shape": (1,), "names": None},  # index into CONDITIONS
                    TASK_COLUMN: {"dtype": "string", "shape": (1,), "names": None}}
#: The spec of an ``event.<name>`` column (``event.perturbation``: 1 on a perturbation's frame, else 0).
EVENT_FEATURE = {"dtype": "int8", "shape": (1,), "names": None}


@dataclass(frozen=True)
class EpisodeInfo:
    """What eventvla knows of one episode.

    Attributes:
        episode_index: LeRobot's episode index.
        task: Task name (``pick_place`` or ``moving_target`` in the sim world; free text elsewhere).
        instruction: The language instruction given to the policy.
        condition: ``static`` or ``dynamic``.
        num_frames: Frames kept after resampling.
        perturbation_frames: Frame indices (on the dataset's fps grid) at which the scene changed.
        perturbation_kinds: Kind of each perturbation (``obstacle_moved``, ``plate_moved``, ...).
        distractor_frames: Frame indices at which a distractor started: a scene change that needs no
            reaction (the sim world's ``walker``, ``object``, ``light``); never a perturbation.
        distractor_kinds: Kind of each distractor.
        source: Path of the log the episode was imported from.
        summary: Import statistics (frames dropped, per-stream latency), free-form.
    """

    episode_index: int
    task: str
    instruction: str
    condition: str
    num_frames: int
    perturbation_frames: tuple[int, ...] = ()
    perturbation_kinds: tuple[str, ...] = ()
    distractor_frames: tuple[int, ...] = ()
    distractor_kinds: tuple[str, ...] = ()
    source: str = ""
    summary: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.condition not in CONDITIONS:
            raise ValueError(f"episode {self.episode_index}: condition {self.condition!r}, expected one of {CONDITIONS}")


def episode_column_values(condition: str, task: str) -> dict:
    """One frame's values of the :data:`EPISODE_FEATURES` columns (``add_frame``'s form)."""
    import numpy as np

    return {CONDITION_COLUMN: np.array([CONDITIONS.index(condition)], np.int8), TASK_COLUMN: task}


#: Sidecar fields written only when not empty (the sidecars of distractor-free datasets stay as they were).
_OPTIONAL_FIELDS = ("distractor_frames", "distractor_kinds")
_TUPLE_FIELDS = ("perturbation_frames", "perturbation_kinds", *_OPTIONAL_FIELDS)


def _row(info: EpisodeInfo) -> dict:
    row = dataclasses.asdict(info)
    return {k: v for k, v in row.items() if k not in _OPTIONAL_FIELDS or v}


def write_episode_infos(root: Path | str, infos: list[EpisodeInfo]) -> Path:
    """Writes the sidecar of the dataset at ``root`` (one :class:`EpisodeInfo` per line, by episode index)."""
    lines = [json.dumps(_row(e), sort_keys=True) for e in sorted(infos, key=lambda e: e.episode_index)]
    return atomic_write_text(Path(root) / SIDECAR, "\n".join(lines) + "\n")


def read_episode_infos(root: Path | str) -> list[EpisodeInfo]:
    """Reads the sidecar of the dataset at ``root``, rebuilding it from the data columns when missing.

    A dataset edited by lerobot's tools (``lerobot-edit-dataset --operation.type=delete_episodes``)
    has no sidecar but keeps the ``episode.condition`` / ``episode.task`` / ``event.perturbation``
    columns: the sidecar is rebuilt from them (and written, where the dataset is writable).

    Raises:
        MissingInputError: the dataset has neither the sidecar nor the ``episode.condition`` column
            (neither ``eventvla import-logs`` nor ``eventvla tag-episodes`` wrote it), so the static/dynamic
            condition of its episodes is unknown.
        InputError: a LeRobot v2.1 dataset (the message gives lerobot's conversion command).
        ValueError: a line is malformed; the message names the file, the line and the field.
    """
    path = Path(root) / SIDECAR
    if not path.is_file():
        from eventvla.lerobot_datasets import require_v3

        require_v3(root)  # a v2.1 dataset: lerobot's conversion command, not "no condition column"
        infos = infos_from_columns(root)
        with contextlib.suppress(OSError):  # a read-only dataset: the rebuilt infos still serve this process
            write_episode_infos(root, infos)
        return infos
    infos = []
    names = {f.name for f in dataclasses.fields(EpisodeInfo)}
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            raw = json.loads(line)
            unknown = set(raw) - names
            if unknown:
                raise ValueError(f"unknown field(s) {sorted(unknown)}")
            for name in _TUPLE_FIELDS:
                raw[name] = tuple(raw.get(name, ()))
            infos.append(EpisodeInfo(**raw))
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path}:{lineno}: {err}") from err
    return infos


def infos_from_columns(root: Path | str) -> list[EpisodeInfo]:
    """The episode infos of the dataset at ``root`` from its per-frame columns and lerobot's task table.

    What the columns cannot give: perturbation kinds (``"unknown"``), the source log (``""``) and the
    import statistics (``summary`` says ``{"rebuilt_from_columns": true}``).

    Raises:
        FileNotFoundError: no ``episode.condition`` column (see :func:`read_episode_infos`).
        ValueError: an episode whose condition or task changes between frames, or an unknown code.
    """
    import numpy as np
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    root = Path(root)
    files = sorted((root / "data").rglob("*.parquet"))
    schema = pq.read_schema(files[0]) if files else None
    if schema is None or CONDITION_COLUMN not in schema.names:
        raise MissingInputError(
            f"{root / SIDECAR}: missing, and {root / 'data'} has no {CONDITION_COLUMN!r} column: the dataset "
            "has no per-episode condition (static/dynamic); tag its episodes with `eventvla tag-episodes "
            f"{root} static=[...] dynamic=[...]` (a dataset recorded with lerobot), or import the logs with "
            "`eventvla import-logs` (see data/README.md).")
    wanted = [c for c in ("episode_index", "frame_index", "task_index", CONDITION_COLUMN, TASK_COLUMN,
                          PERTURBATION_COLUMN) if c in schema.names]
    table = pa.concat_tables([pq.read_table(f, columns=wanted) for f in files])
    tasks = pq.read_table(root / "meta" / "tasks.parquet").to_pylist()
    instruction = {int(t["task_index"]): str(t["task"]) for t in tasks}  # lerobot writes the task as a column
    infos = []
    episodes = np.asarray(table["episode_index"])
    for e in np.unique(episodes):
        rows = table.filter(pc.equal(table["episode_index"], int(e)))
        where = f"{root / 'data'}: episode {int(e)}"
        fields = {}
        for column, out in ((CONDITION_COLUMN, "condition"), (TASK_COLUMN, "task"), ("task_index", "instruction")):
            if column not in rows.column_names:  # a dataset of an older import: no task column
                fields[out] = ""
                continue
            values = rows[column].unique().to_pylist()
            if len(values) != 1:
                raise ValueError(f"{where}: column {column!r} changes within the episode ({values}), "
                                 "expected one value per episode")
            fields[out] = values[0]
        if not 0 <= fields["condition"] < len(CONDITIONS):
            raise ValueError(f"{where}: {CONDITION_COLUMN}={fields['condition']}, expected an index into "
                             f"{CONDITIONS}")
        order = np.argsort(np.asarray(rows["frame_index"]))
        flags = (np.asarray(rows[PERTURBATION_COLUMN])[order] if PERTURBATION_COLUMN in rows.column_names
                 else np.zeros(len(order)))
        frames = tuple(int(f) for f in np.flatnonzero(flags))
        infos.append(EpisodeInfo(episode_index=int(e), task=str(fields["task"] or instruction[fields["instruction"]]),
                                 instruction=instruction[fields["instruction"]],
                                 condition=CONDITIONS[fields["condition"]], num_frames=len(order),
                                 perturbation_frames=frames, perturbation_kinds=("unknown",) * len(frames),
                                 summary={"rebuilt_from_columns": True}))
    return infos
