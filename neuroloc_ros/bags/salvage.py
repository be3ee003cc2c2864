"""Reading the intact part of an mcap file that was cut off (a recording killed mid-write).

rosbags opens an mcap only through its footer and summary, which a cut-off file lacks. This
reader scans the records from the start instead, with rosbags' own record parser (`McapReader`'s
scanning methods), and raises `ReaderError` where the intact part ends: the messages before the
damage are yielded first, so a consumer can still use them.
"""

from __future__ import annotations

import struct
from collections.abc import Collection, Iterator
from contextlib import suppress
from pathlib import Path

from rosbags.interfaces import Connection
from rosbags.rosbag2.errors import ReaderError
from rosbags.rosbag2.storage_mcap import McapReader, read_sized

MAGIC = b"\x89MCAP0\r\n"
# What scanning into the cut makes the record parser raise.
_SCAN_ERRORS = (ReaderError, TypeError, struct.error, ValueError, EOFError)


def mcap_file(path: Path) -> Path | None:
    """The one .mcap file of a bag (the file itself, or the only one in a bag folder), else None."""
    if path.is_file():
        return path if path.suffix == ".mcap" else None
    files = sorted(path.glob("*.mcap")) if path.is_dir() else []
    return files[0] if len(files) == 1 else None


class CutMcapReader:
    """A Reader-like view (`connections`, `messages`, `close`) of a cut-off mcap file."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._storage = McapReader(self.path)
        self._storage.bio = bio = self.path.open("rb")
        try:
            if bio.read(len(MAGIC)) != MAGIC or bio.read(1) != b"\x01":
                raise ReaderError("no mcap header")
            read_sized(bio)
            self._storage.data_start = bio.tell()
            self._storage.data_end = self.path.stat().st_size
            with suppress(*_SCAN_ERRORS):
                self._storage.meta_scan()  # collects schemas and channels up to the cut
            if not self._storage.connections:
                raise ReaderError("cut off before its first topic")
        except BaseException:
            bio.close()
            raise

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
        except _SCAN_ERRORS as exc:
            raise ReaderError(f"mcap file cut off inside a record ({exc})") from None
        raise ReaderError("mcap file ends without its summary and footer (cut off)")

    def close(self) -> None:
        """Close the file."""
        self._storage.close()
