"""Reading the intact part of an mcap file that was cut off (a recording killed mid-write).

rosbags opens an mcap only through its footer and summary, which a cut-off file lacks. This
reader scans the records from the start instead, with rosbags' own record parser (`McapReader`'s
scanning methods), and raises `ReaderError` where the intact part ends: the messages before the
damage are yielded first, so a consumer can still use them. A chunk cut off part-way (the only
chunk of a short recording, or the last one of a long one) is inflated as far as the file goes
(uncompressed, zstd or lz4) and its whole records are read: the topics it declares and the
messages before the cut.
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Collection, Iterator
from contextlib import suppress
from io import BytesIO
from pathlib import Path
from typing import BinaryIO

import lz4.frame
from rosbags.interfaces import Connection
from rosbags.rosbag2.errors import ReaderError
from rosbags.rosbag2.storage_mcap import McapReader, read_sized

try:  # the same zstd as rosbags' own (Python 3.14's stdlib, else the backport it depends on)
    from compression import zstd  # type: ignore[import-not-found]
except ImportError:
    from backports import zstd

MAGIC = b"\x89MCAP0\r\n"
CHUNK = 0x06
# What scanning into the cut makes the record parser raise.
_SCAN_ERRORS = (ReaderError, TypeError, struct.error, ValueError, EOFError)
# What inflating the part of a chunk before the cut may raise (corrupt compressed data).
_INFLATE_ERRORS = (zstd.ZstdError, RuntimeError, ValueError, EOFError)
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, length
# opcode, length, start time, end time, uncompressed size, crc, length of the compression name
_CHUNK_HEAD = struct.Struct("<BQQQQII")
_MAX_INFLATED = 256 << 20  # the most of a cut chunk inflated, whatever its header declares
_READ_BLOCK = 1 << 20


def mcap_file(path: Path) -> Path | None:
    """The one .mcap file of a bag (the file itself, or the only one in a bag folder), else None."""
    if path.is_file():
        return path if path.suffix == ".mcap" else None
    files = sorted(path.glob("*.mcap")) if path.is_dir() else []
    return files[0] if len(files) == 1 else None


def whole_records(bio: BinaryIO, start: int, end: int) -> int:
    """The offset of the first record from `start` that does not end by `end` (the cut), else `end`."""
    pos = start
    while pos < end:
        bio.seek(pos)
        head = bio.read(_RECORD_HEAD.size)
        if len(head) < _RECORD_HEAD.size:
            return pos
        _, length = _RECORD_HEAD.unpack(head)
        if length > end - pos - _RECORD_HEAD.size:
            return pos
        pos += _RECORD_HEAD.size + length
    return end


def _inflater(compression: str) -> Callable[[bytes, int], bytes] | None:
    """A streaming decompressor of the chunk compression: (more input, most output) -> output."""
    if compression == "":
        return lambda data, _: data
    if compression == "zstd":
        return zstd.ZstdDecompressor().decompress
    if compression == "lz4":
        return lz4.frame.LZ4FrameDecompressor().decompress
    return None


def cut_chunk(bio: BinaryIO, offset: int, end: int) -> bytes:
    """The whole records at the start of the chunk record at `offset` that the file's `end` cuts.

    Inflates what the file holds of its compressed records (at most its declared uncompressed size
    and `_MAX_INFLATED`) and keeps the records that end before the cut; b"" when the record at
    `offset` is no chunk or its header is cut; ReaderError when its compression is unknown.
    """
    bio.seek(offset)
    head = bio.read(_CHUNK_HEAD.size)
    if len(head) < _CHUNK_HEAD.size or head[0] != CHUNK:
        return b""
    _, _, _, _, uncompressed_size, _, name_size = _CHUNK_HEAD.unpack(head)
    name = bio.read(min(name_size, 16))
    size_field = bio.read(8)
    if len(name) < name_size or len(size_field) < 8:
        return b""
    inflate = _inflater(name.decode("latin-1"))
    if inflate is None:
        raise ReaderError(f"compressed with {name.decode('latin-1')!r}, unknown")
    left = min(struct.unpack("<Q", size_field)[0], end - bio.tell())
    limit = min(uncompressed_size, _MAX_INFLATED)
    inflated = bytearray()
    with suppress(*_INFLATE_ERRORS):
        while left > 0 and len(inflated) < limit:
            block = bio.read(min(left, _READ_BLOCK))
            if not block:
                break
            left -= len(block)
            inflated += inflate(block, limit - len(inflated))
    del inflated[limit:]
    records = BytesIO(inflated)
    return bytes(inflated[: whole_records(records, 0, len(inflated))])


class CutBeforeTopicsError(ReaderError):
    """An mcap file cut off before it declares a topic: nothing in it can be read."""


class CutMcapReader:
    """A Reader-like view (`connections`, `messages`, `close`) of a cut-off mcap file."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._storage = storage = McapReader(self.path)
        storage.bio = bio = self.path.open("rb")
        # The whole records of a chunk that the cut runs through, scanned with the same parser
        # (and the same schemas, channels and connections) as the records before it.
        self._tail = tail = McapReader(self.path)
        tail.schemas, tail.channels, tail.connections = storage.schemas, storage.channels, storage.connections
        try:
            if bio.read(len(MAGIC)) != MAGIC or bio.read(1) != b"\x01":
                raise ReaderError("no mcap header")
            read_sized(bio)
            storage.data_start = bio.tell()
            size = self.path.stat().st_size
            self._cut = storage.data_end = whole_records(bio, storage.data_start, size)
            with suppress(*_SCAN_ERRORS):
                storage.meta_scan()  # collects schemas and channels up to the cut
            records, unread = b"", ""
            try:
                records = cut_chunk(bio, self._cut, size) if self._cut < size else b""
            except ReaderError as exc:
                unread = f"the chunk at byte {self._cut}, {exc}"
            tail.bio = BytesIO(records)
            tail.data_end = len(records)
            if records:
                with suppress(*_SCAN_ERRORS):
                    tail.meta_scan()
            if not storage.connections:
                where = unread or f"at byte {self._cut}"
                raise CutBeforeTopicsError(f"mcap file cut off before its first topic ({where})")
        except BaseException:
            bio.close()
            raise
        if self._cut == size:
            self._damage = "mcap file ends without its summary and footer (cut off)"
        elif records:
            self._damage = (
                f"mcap file cut off inside a record (the chunk at byte {self._cut}; "
                "its messages before the cut were read)"
            )
        else:
            where = unread or f"at byte {self._cut}"
            self._damage = f"mcap file cut off inside a record ({where})"

    @property
    def connections(self) -> list[Connection]:
        """The topics declared before the cut."""
        return self._storage.connections

    def messages(
        self, connections: Collection[Connection], start: int | None = None, stop: int | None = None
    ) -> Iterator[tuple[Connection, int, bytes]]:
        """(connection, bag time, raw CDR) in file order up to the cut, then ReaderError."""
        try:
            yield from self._storage.messages_scan(connections, start, stop)
            if self._tail.data_end:
                yield from self._tail.messages_scan(connections, start, stop)
        except _SCAN_ERRORS as exc:
            raise ReaderError(f"mcap file cut off inside a record ({exc})") from None
        raise ReaderError(self._damage)

    def close(self) -> None:
        """Close the file."""
        self._storage.close()
        if self._tail.bio is not None:
            self._tail.bio.close()
