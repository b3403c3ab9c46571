"""ROS 1 bags (format 2.0) read chunk by chunk, so that a damaged bag is recovered like a damaged MCAP.

rosbags' own ``Reader`` needs the bag's index and stops at the first chunk it cannot decompress.
Here the index, when it can be read, only says where the chunks are, and each chunk is read by
itself: one that fails to decompress, parse or deserialize (a bag has no checksums: bytes that do
not deserialize are the sign of damage) is skipped and listed in the loss report. A bag without a
readable index (a recording that was killed, a damaged index) is scanned record by record from its
start, as ``rosbag reindex`` does, and keeps every complete chunk. A bag whose header cannot be read
is a :class:`LogError` naming the file.

Records are parsed with rosbags' own parsers (``rosbags.rosbag1.reader``: ``Header``, the reader's
``read_connection`` / ``read_chunk_info``); messages are deserialized with the definitions the bag
carries, as rosbags' ``AnyReader`` does, under their ROS 2 type names (``sensor_msgs/msg/JointState``).

Usage:
    log = read_bag1(Path("run1.bag"), topics={"/joint_states"})
    log.loss  # None, or what was lost (import_summary.json 'losses')
"""

from __future__ import annotations

import os
import re
from io import BytesIO
from pathlib import Path
from typing import Any, BinaryIO

from eventvla.ingest.errors import LogError
from eventvla.ingest.logfile import DecodeError, Log, RawMessage, Recovery, decoded, describe

_MAGIC = re.compile(rb"#ROSBAG V2\.0\n")
_OP_MSGDATA, _OP_CHUNK, _OP_CONNECTION = 2, 5, 7


def read_bag1(path: Path, topics: set[str] | None) -> Log:
    """Reads the messages of ``topics`` (None: every topic) from one ROS 1 bag.

    Raises:
        LogError: empty file, unreadable bag header, or no chunk readable.
    """
    size = path.stat().st_size
    if size == 0:
        raise LogError(str(path), "empty file (0 bytes)")
    with open(path, "rb") as f:
        bag = _Bag(path, f, size, topics)
        index_pos, conn_count, chunk_count = bag.header()
        chunks = bag.index(index_pos, conn_count, chunk_count)
        if chunks is not None:
            for pos, start, end in chunks:
                bag.chunk_at(pos, f"chunk at byte {pos} holding messages at log time {start}..{end} ns")
        else:
            bag.scan(index_pos)
    return Log(str(path), bag.out, bag.types(), {}, bag.rec.loss(bag.out))


class _Bag:
    """One open bag: its connections, a typestore of their definitions, the messages read so far."""

    def __init__(self, path: Path, f: BinaryIO, size: int, topics: set[str] | None):
        from rosbags.rosbag1 import Reader
        from rosbags.typesys import Stores, get_typestore

        self.path, self.f, self.size, self.topics = path, f, size, topics
        self.parser = Reader(path)  # only its record parsers, pointed at a file or a chunk's bytes
        self.connections: dict[int, Any] = {}
        self.store = get_typestore(Stores.EMPTY)
        self.out: list[RawMessage] = []
        self.rec = Recovery(path, size)

    def header(self) -> tuple[int, int, int]:
        """(index_pos, conn_count, chunk_count) of the bag header; the file is left after the header record."""
        from rosbags.rosbag1.reader import Header, RecordType, read_uint32

        try:
            magic = self.f.readline()
            if not _MAGIC.fullmatch(magic):
                raise ValueError(f"file magic {magic[:16]!r}, expected b'#ROSBAG V2.0\\n'")
            header = Header.read(self.f, RecordType.BAGHEADER)
            fields = header.get_uint64("index_pos"), header.get_uint32("conn_count"), header.get_uint32("chunk_count")
            encryptor = header.get("encryptor", b"")
            self.f.seek(read_uint32(self.f), os.SEEK_CUR)  # the header record's padding
        except Exception as err:  # noqa: BLE001 (rosbags' ReaderError, struct, unicode and value errors)
            raise LogError(str(self.path), f"cannot read the log: not a readable ROS 1 bag header ({describe(err)})"
                           ) from err
        if encryptor:
            raise LogError(str(self.path), f"cannot read the log: an encrypted bag (encryptor {encryptor!r}); decrypt "
                           "it with `rosbag decrypt` first")
        return fields

    def index(self, index_pos: int, conn_count: int, chunk_count: int) -> list[tuple[int, int, int]] | None:
        """The chunks (position, first and last log time) the index lists, or None without a readable index."""
        if not 0 < index_pos < self.size:
            return None
        data_start = self.f.tell()
        self.parser.bio = self.f
        try:
            self.f.seek(index_pos)
            connections = [self.parser.read_connection() for _ in range(conn_count)]
            infos = [self.parser.read_chunk_info() for _ in range(chunk_count)]
            for conn in connections:
                self._add_connection(conn)
        except Exception:  # noqa: BLE001 (a damaged index: scan the records instead)
            self.connections.clear()
            self.f.seek(data_start)
            return None
        return [(i.pos, i.start_time, i.end_time - 1) for i in infos]

    def scan(self, index_pos: int) -> None:
        """Reads record after record from the current position up to the index (or the end of the file)."""
        from rosbags.rosbag1.reader import Header, read_uint32

        end = index_pos if 0 < index_pos < self.size else self.size
        while (pos := self.f.tell()) < end:
            try:
                header = Header.read(self.f)
                op = header.get_uint8("op")
                if op == _OP_CONNECTION:
                    self.f.seek(pos)
                    self.parser.bio = self.f
                    self._add_connection(self.parser.read_connection())
                    continue
                length = read_uint32(self.f)
                if length > self.size - self.f.tell():
                    raise ValueError(f"a record of {length} bytes at byte {pos} runs past the end of the file")
                data = self.f.read(length)
            except Exception as err:  # noqa: BLE001 (the rest cannot be parsed: keep what was read)
                self.rec.truncate(pos, f"unreadable record at byte {pos} ({describe(err)})")
                return
            if op == _OP_CHUNK:
                self._chunk(header, data, f"chunk at byte {pos}")
        if end == self.size and index_pos == 0:
            self.rec.truncate(self.size, "bag not indexed (a recording not closed): its chunks were read in "
                              "order, as `rosbag reindex` does")

    def chunk_at(self, pos: int, what: str) -> None:
        """Reads the chunk record at byte ``pos`` (listed by the index)."""
        from rosbags.rosbag1.reader import Header, RecordType, read_bytes, read_uint32

        try:
            self.f.seek(pos)
            header = Header.read(self.f, RecordType.CHUNK)
            length = read_uint32(self.f)
            if length > self.size - self.f.tell():
                raise ValueError(f"chunk of {length} bytes runs past the end of the file")
            data = read_bytes(self.f, length)
        except Exception as err:  # noqa: BLE001
            self.rec.skip(what, describe(err))
            return
        self._chunk(header, data, what)

    def _chunk(self, header, data: bytes, what: str) -> None:
        """Decompresses and parses one chunk and decodes its messages; a failure skips the whole chunk."""
        from rosbags.rosbag1.reader import decompressors

        try:
            raw = decompressors[header.get_string("compression")](data)
            msgs = self._messages(BytesIO(raw), len(raw))
        except Exception as err:  # noqa: BLE001 (lz4/bz2, rosbags, struct errors on damaged bytes)
            self.rec.skip(what, str(err) if isinstance(err, DecodeError) else describe(err))
            return
        self.rec.chunks_ok += 1
        self.out.extend(msgs)

    def _messages(self, chunk: BytesIO, length: int) -> list[RawMessage]:
        from rosbags.rosbag1.reader import Header, read_bytes, read_uint32

        msgs = []
        self.parser.bio = chunk
        while (pos := chunk.tell()) < length:
            header = Header.read(chunk)
            op = header.get_uint8("op")
            if op == _OP_CONNECTION:
                chunk.seek(pos)
                self._add_connection(self.parser.read_connection())
                continue
            data = read_bytes(chunk, read_uint32(chunk))
            if op != _OP_MSGDATA:
                continue
            conn = self.connections.get(header.get_uint32("conn"))
            if conn is None:
                raise ValueError(f"message on unknown connection {header.get_uint32('conn')}")
            if self.topics is None or conn.topic in self.topics:
                msgs.append(decoded(self.store.deserialize_ros1, conn.topic, conn.msgtype,
                                    header.get_time("time"), data))
        return msgs

    def _add_connection(self, conn) -> None:
        from rosbags.typesys import get_types_from_msg

        if conn.id in self.connections:
            return
        self.connections[conn.id] = conn
        if conn.msgtype not in self.store.fielddefs:
            self.store.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))

    def types(self) -> dict[str, str]:
        return {c.topic: c.msgtype for c in self.connections.values()}
