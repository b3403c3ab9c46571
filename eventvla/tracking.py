"""Training curves to Weights & Biases: the one place train-base, finetune and train-decoder send them.

Off by default. The keys are lerobot's ``wandb`` section (``wandb.enable=true``, ``wandb.project``,
``wandb.entity``, ``wandb.notes``, ``wandb.run_id``, ``wandb.mode=online|offline|disabled``), and so are
the metric names: ``train/loss``, ``train/lr``, ``train/grad_norm`` (the training loops' own values at
their ``log_every``), ``eval/...`` (the decoder's validation: ``eval/auroc_event_vs_static``,
``eval/val_loss``, ``eval/spearman``). wandb is an optional extra (``pip install 'eventvla[wandb]'``;
``tools/bootstrap.sh`` installs it beside the shared environment); nothing imports it while
``wandb.enable`` is false.

A run's wandb id is kept in ``<output_dir>/wandb_run.json``: a training resumed in the same output
directory reopens the same wandb run (``resume="allow"``) and logs at its own step counter, so the
curve continues where the checkpoint left it. ``wandb.mode=offline`` needs no network: the run is
written under ``<output_dir>/wandb/offline-run-*`` (one folder per invocation, all with the run's id;
``wandb sync`` uploads them later), and :func:`read_offline_history` reads its curves back.

Usage:
    tracker = start_tracking(cfg.wandb, cfg.output_dir, to_dict(cfg), job="finetune")
    tracker.log({"train/loss": 0.31, "train/lr": 1e-4, "train/grad_norm": 0.8}, step=10)
    tracker.finish()
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from eventvla.errors import UsageError

MODES = ("online", "offline", "disabled")
RUN_FILE = "wandb_run.json"


@dataclass(frozen=True)
class WandbSettings:
    """Where a training run's curves go (lerobot's ``wandb`` keys).

    Attributes:
        enable: Log the training curves to wandb.
        project: wandb project.
        entity: wandb entity (team or user); empty = the account's default.
        notes: Free text attached to the run.
        run_id: The run to log to; empty = the id kept in ``<output_dir>/wandb_run.json``, else a new one.
        mode: ``online``, ``offline`` (no network; ``wandb sync`` later) or ``disabled``.
    """

    enable: bool = False
    project: str = "eventvla"
    entity: str = ""
    notes: str = ""
    run_id: str = ""
    mode: str = "online"


class Tracker:
    """A started wandb run, or nothing (``wandb.enable=false``, or a process other than the main one)."""

    def __init__(self, run: Any = None):
        self.run = run

    def log(self, metrics: dict[str, float], step: int) -> None:
        """Logs ``metrics`` at the training step ``step`` (the loop's own counter, so a resume continues it)."""
        if self.run is not None:
            self.run.log({k: float(v) for k, v in metrics.items() if v is not None}, step=int(step))

    def finish(self) -> None:
        if self.run is not None:
            self.run.finish()
            self.run = None


def start_tracking(settings: WandbSettings, output_dir: Path | str, config: dict[str, Any], job: str) -> Tracker:
    """Starts (or, for a resumed run, reopens) the wandb run of the training run in ``output_dir``.

    Args:
        config: The resolved config, recorded with the run.
        job: ``train-base``, ``finetune`` or ``train-decoder`` (wandb's job type).

    Raises:
        UsageError: a mode that is not one of :data:`MODES`, wandb missing, or wandb refusing to start
            (e.g. online without a login): the message says what to do.
    """
    if not settings.enable:
        return Tracker()
    if settings.mode not in MODES:
        raise UsageError(f"wandb.mode={settings.mode!r}, expected one of {MODES}")
    try:
        import wandb
    except ImportError as err:
        raise UsageError("wandb.enable=true needs wandb: pip install 'eventvla[wandb]' (tools/bootstrap.sh "
                         "installs it), or wandb.enable=false") from err
    from eventvla.io import atomic_write_json

    out = Path(output_dir)
    out.mkdir(parents=True, exist_ok=True)
    saved = json.loads((out / RUN_FILE).read_text()) if (out / RUN_FILE).is_file() else {}
    run_id = settings.run_id or saved.get("run_id") or _new_run_id()
    atomic_write_json(out / RUN_FILE, {"run_id": run_id, "project": settings.project, "entity": settings.entity})
    try:
        run = wandb.init(id=run_id, resume="allow", project=settings.project, entity=settings.entity or None,
                         notes=settings.notes or None, mode=settings.mode, dir=str(out), name=out.name,
                         job_type=job, config=config, settings=wandb.Settings(console="off"))
    except Exception as err:  # noqa: BLE001 (wandb raises its own errors for login, network, permissions)
        raise UsageError(f"wandb.init for {out} (wandb.mode={settings.mode}) failed: {err}; wandb.mode=offline "
                         "logs without a network (wandb sync uploads later)") from err
    return Tracker(run)


def _new_run_id() -> str:
    """Eight characters of wandb's run-id alphabet (lower-case letters and digits)."""
    import secrets
    import string

    return "".join(secrets.choice(string.ascii_lowercase + string.digits) for _ in range(8))


def read_offline_history(output_dir: Path | str) -> list[dict[str, Any]]:
    """The logged rows of the offline wandb runs under ``<output_dir>/wandb``, in the order they were
    written: one ``{"_run_id": id, "_step": step, key: value, ...}`` per logged step.

    wandb keeps an offline run in its transaction log (``run-<id>.wandb``: LevelDB's log format of
    ``wandb_internal.proto`` records); it ships no Python reader for it, so this one reads the
    history records with wandb's own protobuf classes.
    """
    from wandb.proto import wandb_internal_pb2

    rows = []
    for path in sorted(Path(output_dir).glob("wandb/offline-run-*/run-*.wandb")):
        for data in _log_records(path.read_bytes()):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(data)
            if record.WhichOneof("record_type") != "history":
                continue
            row = {"_run_id": path.stem.removeprefix("run-")}
            for item in record.history.item:
                row[item.key or "/".join(item.nested_key)] = json.loads(item.value_json)
            rows.append(row)
    return rows


def _log_records(data: bytes, block: int = 32768) -> Iterator[bytes]:
    """The records of a LevelDB-format log (wandb's: a 7-byte ``:W&B`` header, then 32 KiB blocks of
    chunks ``crc32 (4) | length (2, little-endian) | type (1: full, 2: first, 3: middle, 4: last)``)."""
    if data[:4] != b":W&B":
        raise ValueError("not a wandb transaction log (no :W&B header)")
    pos, pending = 7, b""
    while pos + 7 <= len(data):
        if block - pos % block < 7:  # a block's tail too short for a chunk header is padding
            pos += block - pos % block
            continue
        length, kind = int.from_bytes(data[pos + 4:pos + 6], "little"), data[pos + 6]
        chunk, pos = data[pos + 7:pos + 7 + length], pos + 7 + length
        if kind in (1, 2):
            pending = chunk
        elif kind in (3, 4):
            pending += chunk
        if kind in (1, 4):
            yield pending
            pending = b""
