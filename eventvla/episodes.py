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

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from eventvla.errors import MissingInputError
from eventvla.io import atomic_write_text

SIDECAR = Path("meta") / "eventvla_episodes.jsonl"
CONDITIONS = ("static", "dynamic")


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
    source: str = ""
    summary: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.condition not in CONDITIONS:
            raise ValueError(f"episode {self.episode_index}: condition {self.condition!r}, expected one of {CONDITIONS}")


def write_episode_infos(root: Path | str, infos: list[EpisodeInfo]) -> Path:
    lines = [json.dumps(dataclasses.asdict(e), sort_keys=True) for e in sorted(infos, key=lambda e: e.episode_index)]
    return atomic_write_text(Path(root) / SIDECAR, "\n".join(lines) + "\n")


def read_episode_infos(root: Path | str) -> list[EpisodeInfo]:
    """Reads the sidecar of the dataset at ``root``.

    Raises:
        MissingInputError: the dataset has no sidecar (it was not written by ``eventvla import-logs``),
            so the static/dynamic condition of its episodes is unknown.
        ValueError: a line is malformed; the message names the file, the line and the field.
    """
    path = Path(root) / SIDECAR
    if not path.is_file():
        raise MissingInputError(
            f"{path}: missing. The dataset has no per-episode condition (static/dynamic); "
            "import it with `eventvla import-logs` or write the sidecar (see data/README.md).")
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
            raw["perturbation_frames"] = tuple(raw.get("perturbation_frames", ()))
            raw["perturbation_kinds"] = tuple(raw.get("perturbation_kinds", ()))
            infos.append(EpisodeInfo(**raw))
        except (TypeError, ValueError) as err:
            raise ValueError(f"{path}:{lineno}: {err}") from err
    return infos
