"""Raw messages of a few topics, fast: chunk by chunk, without a Python object per record.

``rosbags.highlevel.AnyReader`` opens every bag and is the reference (:func:`messages` falls
back to it for anything not handled here). Its per-message path builds a few objects and seeks
per record, which costs more per message than decoding it; a survey has 50-100 messages per
second of driving, so for MCAP files and ROS 1 bags the records of each chunk are walked here
directly, with the chunk index ``rosbags`` has already read (``rosbags`` is pinned below 0.12,
whose reader attributes these are):

* MCAP (ROS 2): each indexed chunk that holds a wanted channel is read, decompressed and
  checked by ``rosbags``' own ``decompress`` (lz4, zstd, CRC), then its Message records
  (opcode 0x05: ``channel_id u16, sequence u32, log_time u64, publish_time u64, data``) are
  yielded in log-time order.
* ROS 1: the index entries of the wanted connections (time, chunk, offset) are merged by time;
  each chunk is decompressed once and the message data record at each offset is read.
* sqlite3 (ROS 2): ``rosbags``' reader is a single query, already fast.

The tests check that these yield exactly what ``AnyReader.messages`` yields.
"""

from __future__ import annotations

import heapq
import struct
from collections.abc import Iterator
from typing import Any

_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MCAP_MESSAGE = struct.Struct("<HIQ")  # channel id, sequence, log time (publish time follows)
_OP_MESSAGE, _ROS1_MSGDATA = 0x05, 0x02


def messages(reader: Any, connections: list[Any]) -> Iterator[tuple[Any, int, bytes | memoryview]]:
    """(connection, log time ns, raw bytes) of every message on ``connections``, in time order
    within each chunk (and overall for a bag written in time order)."""
    if not connections:
        return iter(())
    if len(reader.readers) == 1:
        inner = reader.readers[0]
        if not reader.is2 and hasattr(inner, "indexes") and hasattr(inner, "chunks"):
            return _ros1(inner, connections)
        # a folder's DirectoryReader (its storages), or the reader of one storage file
        storage = getattr(inner, "storage", None)
        storages = getattr(storage, "storages", [storage])
        meta = getattr(storage, "metadata", None)
        per_message = getattr(meta, "compression_mode", None) == "message"  # rosbags unpacks those
        mcap = len(storages) == 1 and type(storages[0]).__name__ == "McapReader"
        if mcap and not per_message and storages[0].chunks:
            return _mcap(storages[0], connections)
    return reader.messages(connections=connections)


def _mcap(storage: Any, connections: list[Any]) -> Iterator[tuple[Any, int, bytes | memoryview]]:
    from rosbags.rosbag2.storage_mcap import decompress

    by_key = {(c.topic, c.msgtype): c for c in connections}
    wanted = {
        x.id: by_key[(x.topic, x.msgtype)]
        for x in storage.connections
        if (x.topic, x.msgtype) in by_key
    }
    bio = storage.bio
    for chunk in storage.chunks:
        if not any(chunk.channel_count.get(cid, 0) for cid in wanted):
            continue
        bio.seek(chunk.chunk_start_offset + 9 + 24)
        crc = _U32.unpack(bio.read(4))[0]
        bio.seek(chunk.chunk_start_offset + 9 + 40 + len(chunk.compression))
        raw = decompress(
            bio.read(chunk.compressed_size), chunk.compression, chunk.uncompressed_size, crc
        )
        view = memoryview(raw)
        found: list[tuple[int, int, Any, memoryview]] = []
        pos, end = 0, len(raw)
        while pos < end:
            op = raw[pos]
            length = _U64.unpack_from(raw, pos + 1)[0]
            if op == _OP_MESSAGE:
                channel, _, log_time = _MCAP_MESSAGE.unpack_from(raw, pos + 9)
                conn = wanted.get(channel)
                if conn is not None:
                    found.append((log_time, len(found), conn, view[pos + 31 : pos + 9 + length]))
            pos += 9 + length
        found.sort()
        for log_time, _, conn, data in found:
            yield conn, log_time, data


def _ros1(inner: Any, connections: list[Any]) -> Iterator[tuple[Any, int, bytes | memoryview]]:
    by_id = {c.id: c for c in connections}
    streams = [[(e.time, e.chunk_pos, e.offset, cid) for e in inner.indexes[cid]] for cid in by_id]
    bio = inner.bio
    current, raw = None, b""
    for t, chunk_pos, offset, cid in heapq.merge(*streams):
        if chunk_pos != current:
            chunk = inner.chunks[chunk_pos]
            bio.seek(chunk.datapos)
            raw = chunk.decompressor(bio.read(chunk.datasize))
            current = chunk_pos
        pos = offset
        while True:  # connection records may sit before the message data record
            header_len = _U32.unpack_from(raw, pos)[0]
            header = raw[pos + 4 : pos + 4 + header_len]
            pos += 4 + header_len
            data_len = _U32.unpack_from(raw, pos)[0]
            pos += 4
            if _op(header) == _ROS1_MSGDATA:
                break
            pos += data_len
        yield by_id[cid], t, raw[pos : pos + data_len]


def _op(header: bytes) -> int:
    """The ``op`` field of a ROS 1 record header."""
    pos = 0
    while pos < len(header):
        n = _U32.unpack_from(header, pos)[0]
        field = header[pos + 4 : pos + 4 + n]
        if field.startswith(b"op="):
            return field[3]
        pos += 4 + n
    raise ValueError("ROS 1 record without an op field")
