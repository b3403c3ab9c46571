"""What every log reader shares: the decoded message and log types, one way to recover a damaged
log (:class:`Recovery`: skip a chunk that fails to decompress, parse or decode, count it as loss), and
the MCAP reader (a non-seeking linear scan, ``mcap.stream_reader.StreamReader``, CRCs checked, messages
decoded by mcap-ros2-support), which the rosbag2 reader reuses for a folder's mcap storage files.
:mod:`eventvla.ingest.readers` picks the reader for a log; the readers of ROS 1 bags (:mod:`.bag1`) and
rosbag2 folders (:mod:`.rosbag2`) build on this module, never on the dispatch.

Usage:
    log = read_mcap(Path("ep000001.mcap"), topics=None)
    recovery = Recovery(path); ...; log.loss = recovery.loss()
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from eventvla.ingest.errors import LogError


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


def describe(err: BaseException) -> str:
    """``Type: message`` of an exception, on one line."""
    text = " ".join(str(err).split())
    return f"{type(err).__name__}: {text}" if text else type(err).__name__


@dataclass
class Recovery:
    """What a chunk-by-chunk read of one file kept and lost: the loss report every reader shares.

    A chunk (an MCAP chunk, a ROS 1 bag chunk, a block of rows of a rosbag2 sqlite3 table) that fails
    to decompress, parse or decode is skipped and listed (``corrupt_chunks``); a file that ends inside
    a record, or was never finished, is ``truncated`` and keeps every complete chunk before that.
    """

    path: Path
    size: int  # bytes in the file
    chunks_ok: int = 0
    corrupt: list[str] = field(default_factory=list)
    truncated_at: int | None = None  # where the unusable tail starts (bytes); None: not truncated
    detail: str = ""

    def skip(self, what: str, why: str) -> None:
        """Counts the chunk ``what`` as corrupt (``why``: the error) and goes on with the next."""
        self.corrupt.append(f"{what} ({why})")

    def truncate(self, offset: int, detail: str) -> None:
        """Marks the file unusable from byte ``offset`` on (``detail``: why)."""
        self.truncated_at, self.detail = offset, detail

    def loss(self, messages: list[RawMessage]) -> dict[str, Any] | None:
        """The loss record (``import_summary.json`` ``losses``, without ``source``), None when nothing was lost.

        Raises:
            LogError: every chunk was corrupt (nothing could be recovered): the first chunk's error.
        """
        if self.corrupt and not self.chunks_ok and not messages:
            raise LogError(str(self.path), f"no readable chunk: {self.corrupt[0]}"
                           + (f" and {len(self.corrupt) - 1} more" if len(self.corrupt) > 1 else ""))
        if self.truncated_at is not None:
            return {"kind": "truncated", "bytes_in_file": self.size,
                    "bytes_unusable": max(0, self.size - self.truncated_at), "chunks_recovered": self.chunks_ok,
                    "corrupt_chunks": self.corrupt, "messages_recovered": len(messages),
                    "last_log_time_s": _last_time(messages), "detail": self.detail}
        if self.corrupt:
            return {"kind": "corrupt_chunks", "bytes_in_file": self.size, "chunks_recovered": self.chunks_ok,
                    "corrupt_chunks": self.corrupt, "messages_recovered": len(messages)}
        return None


def merge_losses(losses: dict[str, dict[str, Any]]) -> dict[str, Any] | None:
    """One loss record for a log of several files (a split rosbag2 folder): the sums, the corrupt
    chunks prefixed by their file, and each file's own record under ``files``."""
    if not losses:
        return None
    if len(losses) == 1:
        (name, loss), = losses.items()
        return {**loss, "file": name}
    kinds = {loss["kind"] for loss in losses.values()}
    return {"kind": "truncated" if "truncated" in kinds else "corrupt_chunks",
            "bytes_in_file": sum(x["bytes_in_file"] for x in losses.values()),
            "bytes_unusable": sum(x.get("bytes_unusable", 0) for x in losses.values()),
            "chunks_recovered": sum(x["chunks_recovered"] for x in losses.values()),
            "corrupt_chunks": [f"{name}: {c}" for name, x in losses.items() for c in x["corrupt_chunks"]],
            "messages_recovered": sum(x["messages_recovered"] for x in losses.values()), "files": losses}


class DecodeError(Exception):
    """A message whose bytes the typestore cannot deserialize (in a format without checksums: damage)."""


def decoded(deserialize, topic: str, msgtype: str, log_time_ns: int, raw: bytes) -> RawMessage:
    """``RawMessage`` of ``deserialize(raw, msgtype)``; raises DecodeError naming the topic and time."""
    try:
        return RawMessage(topic, msgtype, log_time_ns, deserialize(raw, msgtype))
    except Exception as err:  # rosbags raises struct, index, unicode and its own errors on bad bytes
        raise DecodeError(f"topic {topic}: cannot decode a {msgtype} message at log time {log_time_ns} ns: "
                          f"{describe(err)}") from err


def read_mcap(path: Path, topics: set[str] | None) -> Log:
    """Reads one MCAP file chunk by chunk (CRCs checked): a corrupt chunk is skipped, a truncated file
    keeps its complete chunks; both are reported in ``Log.loss``.

    Raises:
        LogError: not an MCAP file, nothing readable, or a message that cannot be decoded.
    """
    from mcap.records import Chunk, DataEnd, Footer
    from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk

    size = path.stat().st_size
    if size == 0:
        raise LogError(str(path), "empty file (0 bytes)")
    scan = _McapRecords(path, topics)
    rec = Recovery(path, size)
    complete = False
    last_good_offset = 0
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True, record_size_limit=size)
        try:
            for record in reader.records:
                if isinstance(record, Chunk):
                    try:
                        inner = breakup_chunk(record, validate_crc=True)
                    except Exception as err:  # noqa: BLE001 (CRCValidationError; zstd/lz4 raise their own)
                        kind = "CRC mismatch" if isinstance(err, CRCValidationError) else type(err).__name__
                        rec.skip(f"corrupt chunk holding messages at log time {record.message_start_time}.."
                                 f"{record.message_end_time} ns", f"{kind}: {err}")
                        continue
                    rec.chunks_ok += 1
                    for r in inner:
                        scan.on_record(r)
                else:
                    scan.on_record(record)
                last_good_offset = f.tell()
                if isinstance(record, DataEnd | Footer):
                    complete = True
        except LogError:
            raise
        except Exception as err:  # noqa: BLE001 (a damaged stream raises EndOfFile, struct.error, zstd errors...)
            if not rec.chunks_ok and not scan.out:
                raise LogError(str(path), f"not a readable MCAP file ({describe(err)})") from err
            # A truncated file ends mid-record: keep every complete chunk read so far.
            rec.truncate(last_good_offset, f"file ends inside a record ({type(err).__name__} {err})".strip())
            complete = True
    if not complete:
        rec.truncate(size, "no data end record")
    return Log(str(path), scan.out, scan.types(), scan.metadata, rec.loss(scan.out))


class _McapRecords:
    """The schemas, channels and metadata of an MCAP stream, and its messages decoded by mcap-ros2-support."""

    def __init__(self, path: Path, topics: set[str] | None):
        from mcap_ros2.decoder import DecoderFactory

        self.path, self.topics = path, topics
        self.schemas: dict[int, Any] = {}
        self.channels: dict[int, Any] = {}
        self.decoders: dict[int, Any] = {}
        self.factory = DecoderFactory()
        self.out: list[RawMessage] = []
        self.metadata: dict[str, dict[str, str]] = {}

    def on_record(self, record) -> None:
        from mcap.records import Channel, Message, Metadata, Schema

        if isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Message):
            self._message(record)
        elif isinstance(record, Metadata):
            self.metadata[record.name] = dict(record.metadata)

    def _message(self, record) -> None:
        path = str(self.path)
        channel = self.channels.get(record.channel_id)
        if channel is None:
            raise LogError(path, f"message on unknown channel id {record.channel_id}")
        if self.topics is not None and channel.topic not in self.topics:
            return
        schema = self.schemas.get(channel.schema_id)
        decoder = self.decoders.get(channel.id)
        if decoder is None:
            decoder = self.factory.decoder_for(channel.message_encoding, schema)
            if decoder is None or schema is None:
                raise LogError(path, f"topic {channel.topic}: cannot decode message encoding "
                               f"{channel.message_encoding!r} (schema {getattr(schema, 'name', None)!r})")
            self.decoders[channel.id] = decoder
        try:
            msg = decoder(record.data)
        except Exception as err:  # the decoder raises plain struct/index errors on bad CDR
            raise LogError(path, f"topic {channel.topic}: cannot decode a {schema.name} "
                           f"message at log time {record.log_time} ns: {err}") from err
        self.out.append(RawMessage(channel.topic, schema.name, record.log_time, msg))

    def types(self) -> dict[str, str]:
        types = {c.topic: getattr(self.schemas.get(c.schema_id), "name", "") for c in self.channels.values()}
        types.update({m.topic: m.msgtype for m in self.out})
        return types


def _last_time(out: list[RawMessage]) -> float:
    return max((m.log_time_ns for m in out), default=0) * 1e-9
