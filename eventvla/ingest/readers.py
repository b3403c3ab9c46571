"""Log readers: ROS 2 MCAP files, ROS 1 bags and rosbag2 folders as one stream of decoded messages.

MCAP files are read by a non-seeking linear scan (``mcap.stream_reader.StreamReader``), chunk by
chunk with CRCs checked, so that a truncated file still yields every complete chunk and a corrupt
chunk is skipped; both are reported as loss. Messages are decoded by mcap-ros2-support. ROS 1 bags
and rosbag2 folders (sqlite3 or mcap storage) are read by ``rosbags.highlevel.AnyReader``.

Usage:
    log = read_log(Path("ep000001.mcap"), topics={"/joint_states", "/camera/front/compressed"})
    for m in log.messages: ...
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eventvla.ingest.errors import LogError

LOG_SUFFIXES = (".mcap", ".bag")


@dataclass
class RawMessage:
    """One decoded message: ``msg`` has ROS field attributes (``msg.header.stamp.sec`` ...)."""

    topic: str
    msgtype: str
    log_time_ns: int
    msg: Any


@dataclass
class Log:
    """Every message of the requested topics, the log's metadata records and what was lost reading it."""

    path: str
    messages: list[RawMessage]
    topic_types: dict[str, str]
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    loss: dict[str, Any] | None = None  # set when a damaged file was recovered


def find_logs(paths: list[str | Path]) -> list[Path]:
    """Expands files and folders into a sorted list of logs (a rosbag2 folder counts as one log).

    Inside a folder, an episode recorded both as ``X.mcap`` and ``X.bag`` (``sim record format=both``)
    is imported once, from the ``.mcap``; files named explicitly are always imported.

    Raises:
        LogError: a path does not exist or holds no log.
    """
    found: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if not p.exists():
            raise LogError(str(p), "no such file or folder")
        if p.is_file():
            if p.suffix not in LOG_SUFFIXES:
                raise LogError(str(p), f"not a log: expected a {' or '.join(LOG_SUFFIXES)} file or a rosbag2 folder")
            found.append(p)
        elif (p / "metadata.yaml").is_file():
            found.append(p)
        else:
            inner = [q for q in p.rglob("*") if q.is_file() and q.suffix in LOG_SUFFIXES
                     and not (q.parent / "metadata.yaml").is_file()]
            inner += [q.parent for q in p.rglob("metadata.yaml")]
            inner = [q for q in inner if not (q.suffix == ".bag" and q.with_suffix(".mcap") in inner)]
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
    if path.is_file() and path.suffix == ".mcap":
        return _read_mcap(path, topics)
    return _read_rosbags(path, topics)


def _read_mcap(path: Path, topics: set[str] | None) -> Log:
    from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
    from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
    from mcap_ros2.decoder import DecoderFactory

    size = path.stat().st_size
    if size == 0:
        raise LogError(str(path), "empty file (0 bytes)")
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    decoders: dict[int, Any] = {}
    factory = DecoderFactory()
    out: list[RawMessage] = []
    metadata: dict[str, dict[str, str]] = {}
    bad_chunks: list[str] = []
    chunks_ok = 0
    complete = False
    last_good_offset = 0

    def on_record(record) -> None:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels.get(record.channel_id)
            if channel is None:
                raise LogError(str(path), f"message on unknown channel id {record.channel_id}")
            if topics is not None and channel.topic not in topics:
                return
            schema = schemas.get(channel.schema_id)
            decoder = decoders.get(channel.id)
            if decoder is None:
                decoder = factory.decoder_for(channel.message_encoding, schema)
                if decoder is None or schema is None:
                    raise LogError(str(path), f"topic {channel.topic}: cannot decode message encoding "
                                   f"{channel.message_encoding!r} (schema {getattr(schema, 'name', None)!r})")
                decoders[channel.id] = decoder
            try:
                msg = decoder(record.data)
            except Exception as err:  # the decoder raises plain struct/index errors on bad CDR
                raise LogError(str(path), f"topic {channel.topic}: cannot decode a {schema.name} "
                               f"message at log time {record.log_time} ns: {err}") from err
            out.append(RawMessage(channel.topic, schema.name, record.log_time, msg))
        elif isinstance(record, Metadata):
            metadata[record.name] = dict(record.metadata)

    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True, record_size_limit=size)
        try:
            for record in reader.records:
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except (CRCValidationError, Exception) as err:  # noqa: B014 (zstd/lz4 raise their own)
                        kind = "CRC mismatch" if isinstance(err, CRCValidationError) else type(err).__name__
                        bad_chunks.append(f"corrupt chunk ({kind}: {err}) holding messages at log time "
                                          f"{record.message_start_time}..{record.message_end_time} ns")
                        continue
                    chunks_ok += 1
                    for r in inner:
                        on_record(r)
                else:
                    on_record(record)
                last_good_offset = f.tell()
                if isinstance(record, DataEnd | Footer):
                    complete = True
        except LogError:
            raise
        except Exception as err:  # noqa: BLE001 (a damaged stream raises EndOfFile, struct.error, zstd errors...)
            if not chunks_ok and not out:
                raise LogError(str(path), f"not a readable MCAP file ({type(err).__name__}: {err})") from err
            # A truncated file ends mid-record: keep every complete chunk read so far.
            loss = {"kind": "truncated", "bytes_in_file": size, "bytes_unusable": max(0, size - last_good_offset),
                    "chunks_recovered": chunks_ok, "corrupt_chunks": bad_chunks,
                    "messages_recovered": len(out), "last_log_time_s": _last_time(out),
                    "detail": f"file ends inside a record ({type(err).__name__} {err})".strip()}
            return Log(str(path), out, _types(out, channels, schemas), metadata, loss)
    loss = None
    if bad_chunks:
        loss = {"kind": "corrupt_chunks", "bytes_in_file": size, "chunks_recovered": chunks_ok,
                "corrupt_chunks": bad_chunks, "messages_recovered": len(out)}
    elif not complete:
        loss = {"kind": "truncated", "bytes_in_file": size, "bytes_unusable": 0, "chunks_recovered": chunks_ok,
                "corrupt_chunks": [], "messages_recovered": len(out), "last_log_time_s": _last_time(out),
                "detail": "no data end record"}
    return Log(str(path), out, _types(out, channels, schemas), metadata, loss)


def _last_time(out: list[RawMessage]) -> float:
    return max((m.log_time_ns for m in out), default=0) * 1e-9


def _types(out: list[RawMessage], channels: dict, schemas: dict) -> dict[str, str]:
    types = {c.topic: getattr(schemas.get(c.schema_id), "name", "") for c in channels.values()}
    types.update({m.topic: m.msgtype for m in out})
    return types


def _read_rosbags(path: Path, topics: set[str] | None) -> Log:
    from rosbags.highlevel import AnyReader, AnyReaderError
    from rosbags.typesys import Stores, get_typestore

    if path.is_file() and path.stat().st_size == 0:
        raise LogError(str(path), "empty file (0 bytes)")
    out: list[RawMessage] = []
    try:
        with AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE)) as reader:
            types = {c.topic: c.msgtype for c in reader.connections}
            conns = [c for c in reader.connections if topics is None or c.topic in topics]
            for conn, log_time, raw in reader.messages(connections=conns):
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception as err:  # rosbags raises several types for bad payloads/unknown types
                    raise LogError(str(path), f"topic {conn.topic}: cannot decode a {conn.msgtype} message "
                                   f"at log time {log_time} ns: {type(err).__name__}: {err}") from err
                out.append(RawMessage(conn.topic, conn.msgtype, log_time, msg))
            metadata = _rosbag2_metadata(path)
    except AnyReaderError as err:
        raise LogError(str(path), f"cannot read the log: {str(err).splitlines()[0]}") from err
    return Log(str(path), out, types, metadata)


def _rosbag2_metadata(path: Path) -> dict[str, dict[str, str]]:
    """rosbag2 ``custom_data`` (metadata.yaml), whose values may hold JSON, as metadata records."""
    meta = path / "metadata.yaml" if path.is_dir() else None
    if meta is None or not meta.is_file():
        return {}
    import yaml

    info = (yaml.safe_load(meta.read_text()) or {}).get("rosbag2_bagfile_information", {})
    out = {}
    for key, value in (info.get("custom_data") or {}).items():
        try:
            parsed = json.loads(value)
            out[key] = {str(k): str(v) for k, v in parsed.items()} if isinstance(parsed, dict) else {key: value}
        except (TypeError, ValueError):
            out[key] = {key: str(value)}
    return out
