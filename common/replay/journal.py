"""An append-only journal of the messages a service accepted, replayed after a crash.

The buffer's snapshots (`common.replay.grid_snapshot`, every ``buffer.save_interval`` seconds)
used to be all it kept: a ``kill -9`` lost every grid since the last one (issue 10, finding 5:
49,998 grids when none had been written yet). Now every batch the store accepts is also
appended, as the bytes that came off the wire, to a journal file before the next message is
read; a snapshot starts a new journal file and, once written, deletes the files it covers. On
start the buffer loads the snapshot and replays the journal files after it.

Files: ``<name>.<generation>`` beside the snapshot, generation counting up. A snapshot records the
first generation it does not cover, so a crash anywhere in between replays each batch once.

Records: ``MAGIC, len(attachment), len(payload), crc32`` (little-endian, 16 bytes), then the
attachment and the payload. Each is flushed to the operating system at once, so it survives the
process being killed (not a power cut: that needs fsync, which `sync()` does, and the buffer calls
at each snapshot). A record cut short at the end of a file is what a kill mid-write leaves: it is
dropped with a warning. A record whose checksum fails is corruption: replay of that file stops
there, and the file is kept under a new name rather than deleted.

Whole files, the buffer's snapshot among them, are written by `common.files.write_atomically`.
"""

from __future__ import annotations

import logging
import os
import re
import struct
import zlib
from collections.abc import Iterator
from pathlib import Path

log = logging.getLogger("tandem.journal")

MAGIC = b"TJR1"
_HEADER = struct.Struct("<4sIII")
MAX_RECORD_BYTES = 1 << 30


class JournalError(ValueError):
    """A journal file holds a record that is not one we wrote (bad magic, sizes or checksum)."""


def journal_files(directory: Path, name: str) -> list[tuple[int, Path]]:
    """(generation, path) of every journal file of `name` in `directory`, oldest first."""
    pattern = re.compile(rf"^{re.escape(name)}\.(\d+)$")
    found = []
    if directory.is_dir():
        for path in directory.iterdir():
            match = pattern.match(path.name)
            if match and path.is_file():
                found.append((int(match.group(1)), path))
    return sorted(found)


def read_records(path: Path) -> Iterator[tuple[bytes, bytes]]:
    """(attachment, payload) of each whole record; a truncated last record ends the iteration
    (logged); anything else that is not a record raises JournalError."""
    with open(path, "rb") as handle:
        offset = 0
        while True:
            head = handle.read(_HEADER.size)
            if not head:
                return
            if len(head) < _HEADER.size:
                log.warning("%s: a record cut short at byte %d (a write interrupted by a crash): dropped", path, offset)
                return
            magic, alen, plen, crc = _HEADER.unpack(head)
            if magic != MAGIC or alen + plen > MAX_RECORD_BYTES:
                raise JournalError(f"{path}: no journal record at byte {offset}")
            body = handle.read(alen + plen)
            if len(body) < alen + plen:
                log.warning("%s: a record cut short at byte %d (a write interrupted by a crash): dropped", path, offset)
                return
            if zlib.crc32(body) != crc:
                raise JournalError(f"{path}: the record at byte {offset} fails its checksum")
            offset += _HEADER.size + alen + plen
            yield body[:alen], body[alen:]


class Journal:
    """Appends records to ``<directory>/<name>.<generation>``; `rotate` starts the next file."""

    def __init__(self, directory: str | Path, name: str, generation: int) -> None:
        self.directory = Path(directory)
        self.name = name
        self.generation = int(generation)
        self.records = 0  # written since the last rotation
        self.bytes = 0
        self.records_total = 0
        self.bytes_total = 0
        self.directory.mkdir(parents=True, exist_ok=True)
        self._handle = open(self.path(self.generation), "ab")

    def path(self, generation: int) -> Path:
        return self.directory / f"{self.name}.{generation}"

    def append(self, attachment: bytes, payload: bytes) -> None:
        body = attachment + payload
        self._handle.write(_HEADER.pack(MAGIC, len(attachment), len(payload), zlib.crc32(body)))
        self._handle.write(body)
        self._handle.flush()  # in the OS now: survives kill -9
        size = _HEADER.size + len(body)
        self.records += 1
        self.bytes += size
        self.records_total += 1
        self.bytes_total += size

    def rotate(self) -> int:
        """Close the current file and start the next generation; returns the new generation."""
        self.sync()
        self._handle.close()
        self.generation += 1
        self.records = self.bytes = 0
        self._handle = open(self.path(self.generation), "ab")
        return self.generation

    def sync(self) -> None:
        self._handle.flush()
        os.fsync(self._handle.fileno())

    def remove_before(self, generation: int) -> int:
        """Delete the journal files older than `generation` (a snapshot covers them)."""
        removed = 0
        for gen, path in journal_files(self.directory, self.name):
            if gen < generation:
                path.unlink(missing_ok=True)
                removed += 1
        return removed

    def close(self) -> None:
        try:
            self.sync()
        finally:
            self._handle.close()

    def stats(self) -> dict:
        return {"generation": self.generation, "records": self.records, "bytes": self.bytes,
                "records_total": self.records_total, "bytes_total": self.bytes_total}
