"""Reading an MCAP file that was never closed (a recording killed before it wrote its summary and footer).

:class:`SalvageReader` walks the records sequentially, as ``mcap``'s stream reader does, and serves the messages of
the complete ones through the rosbags Reader interface that :class:`lie_estimation.io.bag_read.Bag` uses.
"""

from __future__ import annotations

import io
import mmap
import struct
from pathlib import Path
from typing import Any, Iterable, Iterator, NamedTuple

__all__ = ["SalvageReader"]

_MAGIC = b"\x89MCAP0\r\n"
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_FOOTER, _OP_DATA_END = 0x03, 0x04, 0x05, 0x06, 0x02, 0x0F
_RECORD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<QQQII")


class _SalvageConnection(NamedTuple):
    """What :class:`Bag` reads of a rosbags Connection."""

    id: int
    topic: str
    msgtype: str
    msgdef: Any
    msgcount: int


def _records(buf: bytes | memoryview, start: int = 0) -> Iterator[tuple[int, memoryview, int]]:
    """(opcode, body, end offset) of each *complete* record of ``buf`` from ``start``: a record cut short ends
    the walk (the caller compares the last end with the length)."""
    view = memoryview(buf)
    n, pos = len(view), start
    while pos + 9 <= n:
        op, length = _RECORD.unpack_from(view, pos)
        end = pos + 9 + length
        if end > n:
            return
        yield op, view[pos + 9:end], end
        pos = end


def _partial_chunk(body: memoryview) -> bytes:
    """The decompressed bytes that can be recovered from a chunk record cut short (its messages before the cut)."""
    if len(body) < _CHUNK_HEAD.size:
        return b""
    *_, clen = _CHUNK_HEAD.unpack_from(body, 0)
    pos = _CHUNK_HEAD.size + clen + 8
    if pos > len(body):
        return b""
    compression, data = bytes(body[_CHUNK_HEAD.size:pos - 8]).decode("utf-8", "replace"), bytes(body[pos:])
    try:
        if compression == "":
            return data
        if compression == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
        if compression == "lz4":
            import lz4.frame

            return lz4.frame.LZ4FrameDecompressor().decompress(data)
    except Exception:  # a damaged frame: recover nothing from this chunk rather than fail
        return b""
    return b""


def _chunk_data(body: memoryview) -> bytes:
    from mcap.records import Chunk
    from mcap.stream_reader import get_chunk_data_stream
    from mcap.data_stream import ReadDataStream

    chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
    stream, _ = get_chunk_data_stream(chunk)
    return stream.read(chunk.uncompressed_size) if chunk.uncompressed_size else b""


class SalvageReader:
    """The messages of an MCAP file without its summary and footer (a recording killed before it closed), read
    sequentially as ``mcap``'s stream reader does, keeping only complete records: the rosbags Reader interface
    that :class:`Bag` uses. A chunk cut short gives the messages decompressed before the cut.
    """

    def __init__(self, path: Path) -> None:
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Schema

        self.path = path
        self.size = path.stat().st_size
        with open(path, "rb") as f:
            if f.read(len(_MAGIC)) != _MAGIC:
                raise ValueError("not an MCAP file (invalid magic)")
            # mapped, not read: a recording can be larger than memory
            self._map: Any = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        self._schemas: dict[int, Any] = {}
        self._channels: dict[int, Any] = {}
        counts: dict[int, int] = {}
        self.message_count = 0
        self.start_time = self.end_time = 0
        self._ordered = True
        last = -1
        self.read_bytes = len(_MAGIC)
        self.partial_messages = 0
        self.partial_chunk_bytes = 0
        for op, body, where in self._walk():
            if op == _OP_SCHEMA:
                sch = Schema.read(ReadDataStream(io.BytesIO(body)))
                self._schemas[sch.id] = sch
            elif op == _OP_CHANNEL:
                ch = Channel.read(ReadDataStream(io.BytesIO(body)))
                self._channels[ch.id] = ch
            elif op == _OP_MESSAGE:
                cid, _, t, _ = _MESSAGE.unpack_from(body, 0)
                counts[cid] = counts.get(cid, 0) + 1
                if self.message_count == 0:
                    self.start_time = t
                self.start_time = min(self.start_time, t)
                self.end_time = max(self.end_time, t + 1)
                self._ordered = self._ordered and t >= last
                last = t
                self.message_count += 1
                if where == "partial":
                    self.partial_messages += 1
        from rosbags.rosbag2.storage_mcap import get_msgdef

        self.connections = [
            _SalvageConnection(cid, ch.topic, self._schemas[ch.schema_id].name if ch.schema_id in self._schemas
                               else "", get_msgdef(self._schemas.get(ch.schema_id)), counts.get(cid, 0))
            for cid, ch in sorted(self._channels.items())
        ]

    def _walk(self) -> Iterator[tuple[int, memoryview, str]]:
        """(opcode, body, "file" | "chunk" | "partial") of every complete record, chunks opened."""
        data = self._map
        for op, body, end in _records(data, len(_MAGIC)):
            self.read_bytes = end
            if op == _OP_CHUNK:
                for inner_op, inner, _ in _records(_chunk_data(body)):
                    yield inner_op, inner, "chunk"
            elif op in (_OP_FOOTER, _OP_DATA_END):
                return
            else:
                yield op, body, "file"
        rest = memoryview(data)[self.read_bytes:]
        if len(rest) > 9 and rest[0] == _OP_CHUNK:
            recovered = _partial_chunk(rest[9:])
            self.partial_chunk_bytes = len(rest)
            for inner_op, inner, _ in _records(recovered):
                yield inner_op, inner, "partial"

    @property
    def unread_bytes(self) -> int:
        """Bytes after the last complete record (including an incomplete chunk whose messages were recovered)."""
        return self.size - self.read_bytes

    def messages(self, connections: Iterable[Any], start: int | None = None,
                 stop: int | None = None) -> Iterator[tuple[Any, int, bytes]]:
        by_id = {c.id: c for c in connections}
        out = []
        for op, body, _ in self._walk():
            if op != _OP_MESSAGE:
                continue
            cid, _, t, _ = _MESSAGE.unpack_from(body, 0)
            c = by_id.get(cid)
            if c is None or (start is not None and t < start) or (stop is not None and t >= stop):
                continue
            if self._ordered:
                yield c, t, bytes(body[_MESSAGE.size:])
            else:
                out.append((t, len(out), c, bytes(body[_MESSAGE.size:])))
        if out:  # written out of log-time order: sort what was read (rosbags' order for a closed file)
            out.sort(key=lambda r: (r[0], r[1]))
            for t, _, c, data in out:
                yield c, t, data

    def close(self) -> None:
        try:
            self._map.close()
        except BufferError:  # a record view still referenced: the map goes with it
            pass


