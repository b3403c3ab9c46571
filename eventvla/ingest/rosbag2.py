"""rosbag2 folders: read by rosbags, checked against metadata.yaml, read directly where rosbags falls short.

1. rosbags' ``AnyReader`` reads the folder, and the messages of each topic are counted against
   metadata.yaml's ``topics_with_message_count``. rosbags 0.11.9 matches a storage file's topics to
   metadata.yaml's by their QoS profiles, which older rosbag2 (metadata versions 4 and 5,
   Foxy/Galactic) wrote differently in the two places: it then reads no message at all.
2. Where rosbags raises (a damaged storage file) or reads fewer messages than the metadata counts,
   the storage files are read directly: mcap files by eventvla's MCAP reader (CRCs, loss report),
   sqlite3 files through their ``topics`` and ``messages`` tables (the stdlib ``sqlite3``), in
   blocks of rows; a block that cannot be read or decoded is skipped and reported like a corrupt
   MCAP chunk (:class:`eventvla.ingest.logfile.Recovery`).
3. A topic still short of its count with nothing reported lost is a LogError naming the folder, the
   topic and both counts: a log never silently holds fewer messages than its metadata says.
4. A folder without metadata.yaml (a split recording that was killed) is read file by file in the
   order ``ros2 bag reindex`` rebuilds it (the number after the file name's last ``_``); one that
   cannot be read so is a LogError saying ``ros2 bag reindex <folder>``.

Usage:
    log = read_rosbag2(Path("rosbag2_2024_05_01-10_00_00"), topics=None)
    log.messages, log.loss
"""

from __future__ import annotations

import json
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

from eventvla.ingest.errors import LogError
from eventvla.ingest.logfile import Log, RawMessage, Recovery, decoded, describe, merge_losses, read_mcap

STORAGE_SUFFIXES = {".mcap": "mcap", ".db3": "sqlite3"}
#: Rows of the ``messages`` table read (and lost, when damaged) together: a sqlite3 file's "chunk".
BLOCK_ROWS = 64


def is_rosbag2_folder(path: Path) -> bool:
    """A folder with metadata.yaml, or one without whose storage files rosbag2 named: ``.db3`` files,
    or ``<folder>_<N>.mcap``."""
    if (path / "metadata.yaml").is_file():
        return True
    names = [q.name for q in path.iterdir() if q.is_file()]
    split = re.compile(rf"{re.escape(path.name)}_\d+\.mcap(\.zstd)?")
    return any(n.endswith((".db3", ".db3.zstd")) or split.fullmatch(n) for n in names)


def read_rosbag2(path: Path, topics: set[str] | None) -> Log:
    """Reads the messages of ``topics`` (None: every topic) from a rosbag2 folder (see the module doc).

    Raises:
        LogError: metadata.yaml unreadable, fewer messages than it counts with nothing reported lost,
            no metadata.yaml and storage files that cannot be read in order, or unreadable storage.
    """
    if not (path / "metadata.yaml").is_file():
        return _read_storage(path, _split_files(path), topics, {})
    info, counts, files = _metadata(path)
    expected = {t: n for t, n in counts.items() if topics is None or t in topics}
    custom = _custom_data(info)
    try:
        log = _read_with_rosbags(path, topics, custom)
    except Exception as err:  # noqa: BLE001 (rosbags raises its own, apsw, zstd, struct... errors on damage)
        log, why = None, f"rosbags: {describe(err)}"
    else:
        short = _short(expected, log)
        if not short:
            return log
        why = "rosbags read " + ", ".join(f"{t} {got} of {want}" for t, (want, got) in short.items())
    compression = (info.get("compression_mode") or "").lower()
    if compression not in ("", "none"):
        raise LogError(str(path), f"cannot read the log as metadata.yaml states it ({why}); its storage files are "
                       f"{info.get('compression_format')}-compressed (compression_mode {compression}), which "
                       "eventvla does not read directly")
    direct = _read_storage(path, files, topics, custom, info.get("storage_identifier", ""))
    short = _short(expected, direct)
    if short and direct.loss is None:
        (topic, (want, got)), *_ = short.items()
        raise LogError(str(path), f"topic {topic}: metadata.yaml counts {want} message(s), read {got} from its storage "
                       f"files ({why}; {len(short)} topic(s) short: {sorted(short)})")
    if short:
        direct.loss["messages_expected"] = {t: want for t, (want, _) in short.items()}
    return direct


def _metadata(path: Path) -> tuple[dict[str, Any], dict[str, int], list[Path]]:
    """metadata.yaml's ``rosbag2_bagfile_information``, its count per topic and its storage files."""
    import yaml

    meta = path / "metadata.yaml"
    try:
        info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
        counts = {str(t["topic_metadata"]["name"]): int(t["message_count"]) for t in info["topics_with_message_count"]}
        files = [path / Path(f).name for f in info["relative_file_paths"]]
    except Exception as err:  # noqa: BLE001 (yaml errors, a missing key, a wrong type)
        raise LogError(str(meta), f"not a readable rosbag2 metadata.yaml ({describe(err)}); rebuild it from the "
                       f"storage files with `ros2 bag reindex {path}`") from err
    return info, counts, files


def _custom_data(info: dict[str, Any]) -> dict[str, dict[str, str]]:
    """rosbag2 ``custom_data`` (metadata.yaml), whose values may hold JSON, as metadata records."""
    out = {}
    for key, value in (info.get("custom_data") or {}).items():
        try:
            parsed = json.loads(value)
            out[key] = {str(k): str(v) for k, v in parsed.items()} if isinstance(parsed, dict) else {key: value}
        except (TypeError, ValueError):
            out[key] = {key: str(value)}
    return out


def _short(expected: dict[str, int], log: Log) -> dict[str, tuple[int, int]]:
    """topic -> (count in metadata.yaml, messages read), for the topics read short of their count."""
    read: dict[str, int] = {}
    for m in log.messages:
        read[m.topic] = read.get(m.topic, 0) + 1
    return {t: (n, read.get(t, 0)) for t, n in expected.items() if read.get(t, 0) < n}


def _read_with_rosbags(path: Path, topics: set[str] | None, custom: dict[str, dict[str, str]]) -> Log:
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    out: list[RawMessage] = []
    with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        for conn, log_time, raw in reader.messages(connections=conns) if conns else ():
            out.append(decoded(reader.deserialize, conn.topic, conn.msgtype, log_time, raw))
    return Log(str(path), out, types, custom)


def _split_files(path: Path) -> list[Path]:
    """The storage files of a folder without metadata.yaml, in the order ``ros2 bag reindex`` takes them."""
    files = [q for q in path.iterdir() if q.is_file() and q.suffix in STORAGE_SUFFIXES]
    how = f"rebuild its metadata.yaml with `ros2 bag reindex {path}` (ROS 2 Humble or later), then import it"
    if any(q.name.endswith((".mcap.zstd", ".db3.zstd")) for q in path.iterdir()):
        raise LogError(str(path), f"rosbag2 folder without metadata.yaml holds compressed storage files; {how}")
    if not files:
        raise LogError(str(path), f"rosbag2 folder without metadata.yaml and without .mcap or .db3 files; {how}")
    if len({q.suffix for q in files}) > 1:
        raise LogError(str(path), f"rosbag2 folder without metadata.yaml holds both .mcap and .db3 files; {how}")
    numbers = {q: re.search(r"_(\d+)$", q.stem) for q in files}
    if len(files) > 1 and not all(numbers.values()):
        unnumbered = sorted(q.name for q, m in numbers.items() if not m)
        raise LogError(str(path), f"rosbag2 folder without metadata.yaml: cannot order its storage files "
                       f"{unnumbered} (expected <name>_<N>{files[0].suffix}); {how}")
    return sorted(files, key=lambda q: (int(numbers[q].group(1)) if numbers[q] else 0, q.name))


def _read_storage(path: Path, files: list[Path], topics: set[str] | None, custom: dict[str, dict[str, str]],
                  storage: str = "") -> Log:
    """Reads the storage files one after the other (mcap by eventvla's MCAP reader, sqlite3 directly); an mcap
    file's own metadata records are kept, under metadata.yaml's ``custom_data``."""
    messages: list[RawMessage] = []
    types: dict[str, str] = {}
    metadata: dict[str, dict[str, str]] = {}
    losses: dict[str, dict[str, Any]] = {}
    for f in files:
        if not f.is_file():
            raise LogError(str(path), f"storage file {f.name} named in metadata.yaml does not exist")
        kind = storage or STORAGE_SUFFIXES.get(f.suffix, "")
        if kind == "mcap":
            log = read_mcap(f, topics)
        elif kind == "sqlite3":
            log = read_db3(f, topics)
        else:
            raise LogError(str(path), f"storage {kind!r} of {f.name}: expected mcap or sqlite3")
        messages.extend(log.messages)
        types.update(log.topic_types)
        metadata.update({k: v for k, v in log.metadata.items() if k != "rosbag2"})  # (rosbag2's own copy of metadata.yaml)
        if log.loss:
            losses[f.name] = log.loss
    return Log(str(path), messages, types, {**metadata, **custom}, merge_losses(losses))


def read_db3(path: Path, topics: set[str] | None) -> Log:
    """Reads one rosbag2 sqlite3 file through its ``topics`` and ``messages`` tables, ``BLOCK_ROWS`` rows at a
    time: a block that cannot be read or deserialized, or that lacks rows, is reported (``Log.loss``).

    Raises:
        LogError: not a readable sqlite3 database, no rosbag2 tables, or nothing readable.
    """
    import sqlite3

    size = path.stat().st_size
    if size == 0:
        raise LogError(str(path), "empty file (0 bytes)")
    rec = Recovery(path, size)
    with tempfile.TemporaryDirectory() as tmp:
        readable = _padded(path, Path(tmp), rec)
        try:
            con = sqlite3.connect(f"{readable.resolve().as_uri()}?mode=ro&immutable=1", uri=True)
        except sqlite3.Error as err:
            raise LogError(str(path), f"cannot open the sqlite3 database ({describe(err)})") from err
        try:
            store, conns = _db3_topics(path, con)
            out = _db3_messages(con, store, conns, topics, rec)
        except sqlite3.Error as err:
            raise LogError(str(path), f"not a readable rosbag2 sqlite3 database ({describe(err)})") from err
        finally:
            con.close()
    return Log(str(path), out, {name: msgtype for name, msgtype in conns.values()}, {}, rec.loss(out))


def _padded(path: Path, tmp: Path, rec: Recovery) -> Path:
    """``path``, or where it was cut short of the pages its header declares (sqlite3 then refuses the whole
    file), a copy in ``tmp`` padded with empty pages: the pages that remain can be read."""
    with open(path, "rb") as f:
        header = f.read(100)
    if len(header) < 100 or not header.startswith(b"SQLite format 3\0"):
        return path  # sqlite3 names the problem
    page = int.from_bytes(header[16:18], "big")
    page = 65536 if page == 1 else page
    declared = int.from_bytes(header[28:32], "big") * page
    if not rec.size < declared <= 64 * rec.size + (1 << 20):
        return path
    copy = tmp / path.name
    shutil.copyfile(path, copy)
    with open(copy, "ab") as f:
        f.truncate(declared)
    rec.truncate(rec.size, f"file ends at byte {rec.size} of the {declared} its header declares; the missing pages "
                 "read as empty")
    return copy


def _db3_messages(con, store, conns: dict[int, tuple[str, str]], topics: set[str] | None,
                  rec: Recovery) -> list[RawMessage]:
    """The messages of ``topics``, block by block of row ids (rosbag2 numbers its rows 1, 2, ...: a
    block with fewer rows, or rows on no topic, lost some to a damaged page)."""
    import sqlite3

    try:
        first, last = con.execute("SELECT min(id), max(id) FROM messages").fetchone()
        first, last, known_end = first or 1, last or 0, True
    except sqlite3.DatabaseError as err:  # the table's last page is unreadable: read up to the damage
        first, last, known_end = 1, 2**62, False
        rec.truncate(rec.size, f"the end of table messages is unreadable ({describe(err)}): rows read up to the "
                     "first damaged block")
    out: list[RawMessage] = []
    for lo in range(first, last + 1, BLOCK_ROWS):
        hi = min(lo + BLOCK_ROWS, last + 1)
        what = f"rows {lo}..{hi - 1} of table messages"
        try:
            rows = con.execute("SELECT topic_id, timestamp, data FROM messages WHERE id >= ? AND id < ?",
                               (lo, hi)).fetchall()
            out.extend(decoded(store.deserialize_cdr, *conns[tid], int(ts), bytes(data))
                       for tid, ts, data in rows if tid in conns and (topics is None or conns[tid][0] in topics))
        except Exception as err:  # noqa: BLE001 (sqlite3.DatabaseError on damaged pages, decode errors)
            if not known_end:
                break
            rec.skip(what, describe(err))
            continue
        if not known_end and len(rows) < hi - lo:
            break
        lost = (hi - lo) - sum(tid in conns for tid, _, _ in rows)
        if lost:
            rec.skip(what, f"{lost} of {hi - lo} rows missing or on no topic; the others are kept")
        else:
            rec.chunks_ok += 1
    return out


def _db3_topics(path: Path, con) -> tuple[Any, dict[int, tuple[str, str]]]:
    """A typestore of the file's message definitions (rosbag2 Iron and later store them; else ROS 2
    Humble's types, as rosbags uses) and topic id -> (name, type)."""
    import sqlite3

    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    tables = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    if not {"topics", "messages"} <= tables:
        raise LogError(str(path), f"not a rosbag2 sqlite3 file: tables {sorted(tables)}, expected topics and messages")
    rows = con.execute("SELECT id, name, type, serialization_format FROM topics").fetchall()
    if formats := {fmt for *_, fmt in rows if fmt != "cdr"}:
        raise LogError(str(path), f"serialization format {sorted(formats)}, expected cdr")
    store = get_typestore(Stores.ROS2_HUMBLE)
    types: dict[str, Any] = {}
    if "message_definitions" in tables:
        try:
            for name, encoding, text in con.execute(
                    "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions"):
                if encoding == "ros2msg" and text:
                    types.update(get_types_from_msg(text, name))
                elif encoding == "ros2idl" and text and not text.startswith("=" * 80):
                    types.update(get_types_from_idl(text))
        except sqlite3.Error:
            raise
        except Exception:  # noqa: BLE001 (a definition rosbags cannot parse: use Humble's types)
            types = {}
    if types and {msgtype for _, _, msgtype, _ in rows} <= set(types):
        store = get_typestore(Stores.EMPTY)
        store.register(types)
    return store, {tid: (name, msgtype) for tid, name, msgtype, _ in rows}
