"""What every stage does with its output folder: one fingerprint of "this run", one answer to an output
that is already there (plain Python; no torch, no lerobot).

A stage's fingerprint (:func:`fingerprint`) is its config as it differs from the schema's defaults
(:func:`eventvla.config.non_default`: a field added later with a default that keeps the old behaviour
leaves an earlier run the same run), less the fields that may change between invocations of one run
(``resumable``: a step budget, a thread count, ``overwrite``), less where the folders sit: the outputs are
dropped and every input path is replaced by what it holds (:func:`identify`). A run folder moved or
copied elsewhere is therefore the same run, and a rebuilt input makes a different one.

The answer to an output folder (:func:`answer`), the same for every stage:

    nothing recorded there          "new"     run, and record the fingerprint (:func:`record`)
    the same run, not finished      "resume"  go on from the stage's checkpoints
    the same run, finished          "done"    nothing is rewritten; the command exits 0
    another run                     exit 2    the message names the keys that differ and overwrite=true
    overwrite=true                  "new"     the folder is cleared first, or replaced on commit by a stage
                                              that writes it atomically (only a stage's output folder)

The record is ``<output>/run_config.json``: ``{"fingerprint_version": 2, ...}``. A record written before
version 2 (the config with absolute paths) is still the same run when the config, paths included, is.

Usage:
    fp = fingerprint(cfg, resumable=("steps", "overwrite"), inputs=("dataset_dir",))
    state = answer(out, fp, overwrite=cfg.overwrite, error=TrainError, legacy=legacy_record(cfg, ignore))
    if state == "done": return ...
    if state == "new": record(out, fp)
"""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Literal

from eventvla.errors import EXIT_USAGE, EventvlaError

RUN_CONFIG = "run_config.json"
FINGERPRINT_VERSION = 2
#: Files up to this size are identified by their whole content; larger ones (dataset shards, full-size
#: weights) by their size and the hash of their first and last MiB, so that identifying an input is cheap.
WHOLE_FILE_BYTES = 4 << 20
_EDGE_BYTES = 1 << 20

State = Literal["new", "resume", "done"]
Legacy = dict[str, Any] | Callable[[], dict[str, Any]] | None


def identify(path: str | Path) -> str:
    """What an input path holds, independent of where it sits: ``""`` for an unset path, the path itself
    when nothing is there (the stage's own check names it), ``run:<hash>`` for a stage output (the hash
    of its ``run_config.json``, which identifies its own inputs in turn), ``file:<hash>`` for a file and
    ``tree:<hash>`` for a folder (relative paths, sizes and contents; see ``WHOLE_FILE_BYTES``).
    Hidden entries (a killed write's temporaries) are left out."""
    if str(path) == "":
        return ""
    p = Path(path)
    if not p.exists():
        return str(path)
    if p.is_file():
        return "file:" + _file_digest(p)
    if (p / RUN_CONFIG).is_file():
        return "run:" + hashlib.sha256((p / RUN_CONFIG).read_bytes()).hexdigest()[:16]
    h = hashlib.sha256()
    for f in sorted(p.rglob("*")):
        rel = f.relative_to(p)
        if f.is_file() and not any(part.startswith(".") for part in rel.parts):
            h.update(f"{rel.as_posix()}\0{_file_digest(f)}\0".encode())
    return "tree:" + h.hexdigest()[:16]


def _file_digest(path: Path) -> str:
    size = path.stat().st_size
    h = hashlib.sha256(str(size).encode())
    with path.open("rb") as fh:
        if size <= WHOLE_FILE_BYTES:
            h.update(fh.read())
        else:
            h.update(fh.read(_EDGE_BYTES))
            fh.seek(size - _EDGE_BYTES)
            h.update(fh.read(_EDGE_BYTES))
    return h.hexdigest()[:16]


def fingerprint(cfg: Any, *, resumable: Iterable[str] = (), inputs: Iterable[str] = (),
                outputs: Iterable[str] = ("output_dir",), extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The run a stage's config (a dataclass) describes, as JSON data (see the module docstring).

    Args:
        resumable: Fields (top level) that may change between invocations of one run.
        inputs: Path fields (dotted for nested ones, e.g. ``rehearsal.dataset_dir``; a list of paths is
            identified element by element) replaced by :func:`identify`.
        outputs: Path fields of what the stage writes: left out.
        extra: What else fixes the run and is not in the config (a world size, a checkpoint's hash).
    """
    from eventvla.config import non_default

    doc = non_default(cfg)
    for key in (*resumable, *outputs):
        _pop(doc, key)
    for key in inputs:
        value = _get(cfg, key)
        if value is not None:
            _set(doc, key, [identify(v) for v in value] if isinstance(value, list | tuple) else identify(value))
    doc = json.loads(json.dumps({**doc, **(extra or {})}, default=str, sort_keys=True))
    return {"fingerprint_version": FINGERPRINT_VERSION, **doc}


def legacy_record(config: dict[str, Any], ignore: Iterable[str] = (),
                  renamed: dict[str, str] | None = None) -> dict[str, Any]:
    """What a stage recorded before fingerprint version 2: its whole config (paths as given) less ``ignore``,
    under the names of then (``renamed``: old name -> new name, the schema's ``RENAMED_KEYS``)."""
    ignored = set(ignore)
    doc = {k: v for k, v in json.loads(json.dumps(config, default=str)).items() if k not in ignored}
    for old, new in (renamed or {}).items():
        if new in doc:
            doc[old] = doc.pop(new)
    return doc


def changes(out_dir: Path | str, fp: dict[str, Any], legacy: Legacy = None) -> str | None:
    """How ``fp`` differs from the run recorded in ``<out_dir>/run_config.json``: ``""`` when it is the same
    run, the changed keys (``key: before -> now``, at most five) when not, None when none is recorded.
    A record older than version 2 is compared with ``legacy`` (:func:`legacy_record`, or a function that
    makes it, when it is costly) when given."""
    saved = Path(out_dir) / RUN_CONFIG
    if not saved.is_file():
        return None
    before = json.loads(saved.read_text())
    current = fp
    if before.get("fingerprint_version") != FINGERPRINT_VERSION and legacy is not None:
        current = legacy() if callable(legacy) else legacy
    return differences(before, current)


def differences(before: dict[str, Any], now: dict[str, Any]) -> str:
    """The keys (dotted) whose values differ, as ``key: before -> now`` (at most five); ``""`` when none."""
    flat_before, flat_now = _flatten(before), _flatten(now)
    changed = sorted(k for k in set(flat_before) | set(flat_now) if flat_before.get(k) != flat_now.get(k))
    return ", ".join(f"{k}: {_show(flat_before.get(k))} -> {_show(flat_now.get(k))}" for k in changed[:5])


def record(out_dir: Path | str, fp: dict[str, Any]) -> None:
    """Writes ``<out_dir>/run_config.json`` (atomically; the folder is created)."""
    from eventvla.io import atomic_write_json

    Path(out_dir).mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(out_dir) / RUN_CONFIG, fp)


def answer(out_dir: Path | str, fp: dict[str, Any], *, overwrite: bool, error: type[EventvlaError] = EventvlaError,
           legacy: Legacy = None, finished: bool | None = None, atomic: bool = False) -> State:
    """The stage's answer to what ``out_dir`` holds (the table in the module docstring).

    Args:
        finished: Whether the output is complete; default: it carries ``_SUCCESS``.
        atomic: The stage replaces the whole folder when it commits, so ``overwrite`` keeps the old output
            until the new one is in place (a failed rerun loses nothing); else ``overwrite`` clears it first.

    Raises:
        error: exit 2, ``out_dir`` holds another run (without ``overwrite``), or ``overwrite`` would clear a
            folder that is not a stage's output.
    """
    from eventvla.io import is_done

    out = Path(out_dir)
    if overwrite:
        clear(out, error, dry_run=atomic)
        return "new"
    diff = changes(out, fp, legacy)
    done = is_done(out) if finished is None else finished
    if diff:
        raise error(f"{out}: holds {'a finished' if done else 'a'} run made with another config ({out / RUN_CONFIG}; "
                    f"{diff}); pass overwrite=true to start over there, or choose another output_dir",
                    exit_code=EXIT_USAGE)
    if diff is None:
        if _holds_files(out):
            raise error(f"{out}: holds {'a finished output' if done else 'files'} but no {RUN_CONFIG}, so not a run of "
                        "this stage that can be resumed or kept (an output of an eventvla before the record, or "
                        "something else); pass overwrite=true to replace it, or choose another output_dir",
                        exit_code=EXIT_USAGE)
        return "new"
    if done:
        logging.getLogger(__name__).info("%s: already complete with this config (%s); nothing to do", out, RUN_CONFIG)
        return "done"
    return "resume"


def clear(out: Path, error: type[EventvlaError] = EventvlaError, dry_run: bool = False) -> None:
    """Removes a stage's output folder (one that holds a run record or a completion marker, or is empty);
    ``dry_run`` only checks that it may.

    Raises:
        error: exit 2, ``out`` holds something else (overwrite=true never deletes a folder it did not write).
    """
    from eventvla.io import DONE_MARKER

    if not out.exists():
        return
    if _holds_files(out) and not any((out / n).exists() for n in (RUN_CONFIG, DONE_MARKER)):
        raise error(f"{out}: overwrite=true, but the folder holds no {RUN_CONFIG} or {DONE_MARKER}, so it is not a "
                    "stage's output; remove it yourself or choose another output_dir", exit_code=EXIT_USAGE)
    if dry_run:
        return
    if out.is_dir():
        shutil.rmtree(out)
    else:
        out.unlink()


def _holds_files(out: Path) -> bool:
    """``out`` is a folder with visible entries (hidden ones are temporaries and rank folders)."""
    return out.is_dir() and any(not p.name.startswith(".") for p in out.iterdir())


def _flatten(doc: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for k, v in doc.items():
        if isinstance(v, dict) and v:
            flat.update(_flatten(v, f"{prefix}{k}."))
        else:
            flat[f"{prefix}{k}"] = v
    return flat


def _show(value: Any) -> str:
    return "(default)" if value is None else repr(value)


def _get(cfg: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        cfg = cfg.get(part) if isinstance(cfg, dict) else getattr(cfg, part, None)
        if cfg is None:
            return None
    return cfg


def _set(doc: dict[str, Any], dotted: str, value: Any) -> None:
    *parents, last = dotted.split(".")
    for part in parents:
        doc = doc.setdefault(part, {})
    doc[last] = value


def _pop(doc: dict[str, Any], dotted: str) -> None:
    *parents, last = dotted.split(".")
    for part in parents:
        doc = doc.get(part, {})
        if not isinstance(doc, dict):
            return
    doc.pop(last, None)
