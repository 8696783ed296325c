"""The grid table's files, its checkpoint concern: a snapshot and the journal after it, in one folder.

`common.replay.grid_table.GridTable` keeps them when it persists (the buffer service; the
in-process trainer keeps none). In the folder:

* ``buffer.npz``: the store (`common.replay.grid_snapshot`), with the object set it holds
  (``object_set``, ``object_fingerprint``) and the first journal generation it does not cover
  (``journal_generation``); ``buffer.json`` beside it is informational (object set,
  fingerprint, classes, size, time), read only for a snapshot that names no object set itself.
* ``buffer.journal.<generation>``: every batch accepted since the snapshot, as the bytes that came
  off the wire (`common.replay.journal`), so that a ``kill -9`` loses none of them.

On start the snapshot is loaded and the journal after it replayed; a save takes a snapshot under
the table's lock (tens of ms for 1e6 grids), starts the next journal file, writes the snapshot
without the lock and deletes the journal files it covers. A file that cannot be used (truncated,
corrupt, of another object set) is renamed ``<name>.<why>-<time>`` with an error naming it, never
overwritten, and the table starts without it.

The object set is anything with ``spec``, ``num_classes`` and ``fingerprint()``
(`common.sim.objects.ObjectSet`): the files are checked against it, so that grids of one set
never reach a learner of another.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from common.files import keep_aside, write_atomically
from common.replay.grid_snapshot import load_snapshot, take_snapshot, write_snapshot
from common.replay.grid_store import GridStore
from common.replay.journal import Journal, JournalError, journal_files, read_records
from common.transport.messages import GridBatch

# The buffer's log: these files are the buffer's, wherever the table runs.
log = logging.getLogger("tandem.buffer")

STORE_FILE = "buffer.npz"
STORE_META_FILE = "buffer.json"
JOURNAL_NAME = "buffer.journal"  # buffer.journal.<generation>: every accepted batch since the snapshot
JOURNAL_MAX_BYTES = 256 * 1024 * 1024  # a journal this large makes the next snapshot come early


class GridFiles:
    """The snapshot and journal of one grid table in `directory`, checked against `object_set`."""

    def __init__(self, directory: str | Path, object_set: Any) -> None:
        self.directory = Path(directory)
        self.snapshot_path = self.directory / STORE_FILE
        self.meta_path = self.directory / STORE_META_FILE
        self.object_set = object_set
        self.files_kept_aside: list[str] = []
        self.journal: Journal | None = None  # opened by `replay_journal`
        self.journal_replayed = 0  # batches replayed from the journal at start
        self.journal_write_errors = 0
        self.saves = 0
        self.save_errors = 0
        self.last_save_s: float | None = None

    def _keep_aside(self, path: Path, why: str, problem: str) -> None:
        """A file that cannot be used is renamed, never overwritten, and the reason logged."""
        kept = keep_aside(path, why)
        self.files_kept_aside.append(str(kept))
        log.error("%s: %s; kept as %s", path, problem, kept.name)

    # -- start -----------------------------------------------------------------------------------
    def load_snapshot(self, *, seed: int | None, capacity: int,
                      holdout_fraction: float) -> tuple[GridStore | None, int]:
        """(store, first journal generation it does not cover) from the snapshot, or (None, 0).

        An unreadable or truncated snapshot, or one of another object set, is kept aside with a
        clear error, and the table starts from the journal alone. The snapshot carries its own
        object set; buffer.json is read only for one that does not."""
        path, meta_path = self.snapshot_path, self.meta_path
        if not path.is_file():
            return None, 0
        meta: dict | None = None
        if meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text(encoding="utf-8"))
                if not isinstance(meta, dict):
                    raise ValueError("not a JSON object")
            except (OSError, ValueError) as error:
                self._keep_aside(meta_path, "unreadable",
                                 f"unreadable metadata ({error}); {path.name} is used as it is")
                meta = None
        expected = self.object_set
        try:
            with np.load(path, allow_pickle=False) as data:
                inside = {key: bytes(data[key]).decode("utf-8") for key in ("object_set", "object_fingerprint")
                          if key in data.files}
                generation = int(data["journal_generation"]) if "journal_generation" in data.files else 0
            spec = inside.get("object_set", (meta or {}).get("object_set"))
            fingerprint = inside.get("object_fingerprint", (meta or {}).get("fingerprint"))
            if spec is None:
                self._keep_aside(path, "unverified", "no record of its object set (its buffer.json is unreadable)")
                return None, 0
            if spec != expected.spec or fingerprint != expected.fingerprint():
                self._keep_aside(path, "other-object-set", f"holds grids of object set {spec!r}, not "
                                 f"{expected.spec!r} (or of another version of it)")
                return None, 0
            store = load_snapshot(path, seed=seed)
        except Exception as error:  # noqa: BLE001 - a truncated zip, a bad array: keep it, start anew
            self._keep_aside(path, "unreadable", f"unreadable snapshot ({type(error).__name__}: {error})")
            return None, 0
        if store.num_classes != expected.num_classes:
            self._keep_aside(path, "other-object-set",
                             f"has {store.num_classes} classes, this object set {expected.num_classes}")
            return None, 0
        store.capacity = int(capacity)  # a smaller capacity evicts at the next insert
        store.split_holdout(holdout_fraction)
        log.info("reloaded %d grids from %s", len(store), path)
        return store, generation

    def replay_journal(self, store: GridStore, snapshot_generation: int,
                       decode: Callable[[bytes, bytes], GridBatch]) -> None:
        """Insert into `store` the batches journalled after the snapshot, each decoded by `decode`
        and checked as when it first came; then open the next journal file."""
        files = journal_files(self.directory, JOURNAL_NAME)
        replayed = grids = 0
        for generation, path in files:
            if generation < snapshot_generation:
                path.unlink(missing_ok=True)  # covered by the snapshot
                continue
            try:
                for attachment, payload in read_records(path):
                    try:
                        batch = decode(payload, attachment)
                        store.add_batch(batch)
                    except ValueError as error:  # a WireError or a refusal: as when it first came
                        log.warning("%s: a journalled batch is refused again: %s", path, error)
                        continue
                    replayed += 1
                    grids += len(batch)
            except (JournalError, OSError) as error:
                self._keep_aside(path, "unreadable", f"journal replay stopped ({error})")
        self.journal_replayed = replayed
        last = max([snapshot_generation, *(g + 1 for g, _ in files)])
        if replayed:
            log.info("replayed %d journalled batches (%d grids) after the snapshot: %d grids stored", replayed,
                     grids, len(store))
        self.journal = Journal(self.directory, JOURNAL_NAME, last)

    # -- running ---------------------------------------------------------------------------------
    def append(self, batch: GridBatch) -> None:
        """Journal a batch the store accepted (call under the table's lock, right after the insert).

        A batch decoded from the wire carries its bytes in ``wire`` (attachment, payload); one made
        in process is encoded here."""
        if self.journal is None:
            return
        wire = getattr(batch, "wire", None)
        if wire is None:
            payload, attachment = batch.encode()
            wire = (attachment, payload)
        try:
            self.journal.append(*wire)
        except OSError as error:  # e.g. a full disk: the grids are stored, not durable
            self.journal_write_errors += 1
            log.error("journal write failed (%s): grids since the last snapshot may be lost in a crash", error)

    @property
    def journal_full(self) -> bool:
        """The journal has grown enough that the next snapshot should come early."""
        return self.journal is not None and self.journal.bytes > JOURNAL_MAX_BYTES

    def save(self, store: GridStore, lock) -> None:
        """Write the store: a snapshot taken under `lock`, written without it (atomically), then
        the journal files it covers deleted."""
        started = time.monotonic()
        with lock:
            size = len(store)
            snapshot = take_snapshot(store)
            generation = self.journal.rotate() if self.journal is not None else 0  # what comes after
        copied = time.monotonic() - started
        object_set = self.object_set
        snapshot["object_set"] = np.frombuffer(object_set.spec.encode("utf-8"), np.uint8)
        snapshot["object_fingerprint"] = np.frombuffer(object_set.fingerprint().encode("utf-8"), np.uint8)
        snapshot["journal_generation"] = np.array(generation, np.int64)
        write_snapshot(snapshot, self.snapshot_path)
        meta = {"object_set": object_set.spec, "fingerprint": object_set.fingerprint(),
                "num_classes": object_set.num_classes, "size": size, "saved_at": time.time()}
        write_atomically(self.meta_path, json.dumps(meta, indent=2) + "\n")
        if self.journal is not None:
            self.journal.remove_before(generation)  # the snapshot holds what they held
        self.saves += 1
        self.last_save_s = time.monotonic() - started
        log.info("saved %d grids to %s in %.2f s (%.3f s holding the lock)", size, self.snapshot_path,
                 self.last_save_s, copied)

    def close(self) -> None:
        if self.journal is not None:
            self.journal.close()

    def stats(self) -> dict[str, Any]:
        """The buffer's ``saves``, ``journal`` and ``files_kept_aside`` metrics."""
        return {
            "saves": {"count": self.saves, "errors": self.save_errors, "last_s": self.last_save_s},
            "journal": {**(self.journal.stats() if self.journal is not None else {}),
                        "replayed": self.journal_replayed, "write_errors": self.journal_write_errors},
            "files_kept_aside": list(self.files_kept_aside),
        }
