"""Log readers: ROS 2 MCAP files, ROS 1 bags and rosbag2 folders as one stream of decoded messages.

Every reader recovers a damaged log the same way (:class:`Recovery`): it reads chunk by chunk, skips
a chunk that fails to decompress, parse or decode, keeps every complete chunk of a truncated file,
and reports what was lost in ``Log.loss`` (``import_summary.json`` ``losses``, exit code 3); a file
it cannot read at all is a :class:`LogError` naming it (exit code 1).

- MCAP files: a non-seeking linear scan (``mcap.stream_reader.StreamReader``) with CRCs checked,
  messages decoded by mcap-ros2-support (:mod:`.logfile`, with the types and :class:`Recovery` every reader
  shares).
- ROS 1 bags: chunk by chunk, by the index or, without one, record by record (:mod:`.bag1`).
- rosbag2 folders: rosbags' AnyReader, checked against metadata.yaml's counts, and the storage
  files read directly where it falls short or there is no metadata.yaml (:mod:`.rosbag2`).

Usage:
    log = read_log(Path("ep000001.mcap"), topics={"/joint_states", "/camera/front/compressed"})
    for m in log.messages: ...
    log.loss  # None, or what was lost recovering a damaged log
"""
from __future__ import annotations

from pathlib import Path

from eventvla.ingest.errors import LogError
from eventvla.ingest.logfile import (  # noqa: F401 (the readers' shared names, re-exported)
    DecodeError,
    Log,
    RawMessage,
    Recovery,
    decoded,
    describe,
    merge_losses,
    read_mcap,
)

LOG_SUFFIXES = (".mcap", ".bag")


def find_logs(paths: list[str | Path]) -> list[Path]:
    """Expands files and folders into a sorted list of logs (a rosbag2 folder counts as one log).

    Inside a folder, an episode recorded both as ``X.mcap`` and ``X.bag`` (``sim record format=both``)
    is imported once, from the ``.mcap``; files named explicitly are always imported. A folder
    without metadata.yaml whose storage files rosbag2 named (``<folder>_<N>.mcap``, or ``.db3``
    files) is one rosbag2 log too, read as ``ros2 bag reindex`` would (:mod:`.rosbag2`).

    Raises:
        LogError: a path does not exist or holds no log.
    """
    from eventvla.ingest.rosbag2 import is_rosbag2_folder

    found: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if not p.exists():
            raise LogError(str(p), "no such file or folder")
        if p.is_file():
            if p.suffix not in LOG_SUFFIXES:
                raise LogError(str(p), f"not a log: expected a {' or '.join(LOG_SUFFIXES)} file or a rosbag2 folder")
            found.append(p)
        elif is_rosbag2_folder(p):
            found.append(p)
        else:
            folders = [q for q in [p, *p.rglob("*")] if q.is_dir() and is_rosbag2_folder(q)]
            inner = [q for q in p.rglob("*") if q.is_file() and q.suffix in LOG_SUFFIXES and q.parent not in folders]
            inner = [q for q in inner if not (q.suffix == ".bag" and q.with_suffix(".mcap") in inner)] + folders
            if not inner:
                raise LogError(str(p), "folder holds no .mcap, .bag or rosbag2 log")
            found.extend(inner)
    return sorted(set(found))


def read_log(path: Path, topics: set[str] | None) -> Log:
    """Reads the messages of ``topics`` (None: every topic) from one log (any supported format).

    Raises:
        LogError: the log cannot be read at all, or a message cannot be decoded.
    """
    path = Path(path)
    if path.is_dir():
        from eventvla.ingest.rosbag2 import read_rosbag2

        return read_rosbag2(path, topics)
    if not path.is_file():
        raise LogError(str(path), "no such file or folder")
    if path.suffix == ".bag":
        from eventvla.ingest.bag1 import read_bag1

        return read_bag1(path, topics)
    return read_mcap(path, topics)
