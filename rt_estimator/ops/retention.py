"""A retention budget for a recordings directory: oldest closed files go first.

A rig records for months; without a budget the disk fills and then nothing is
recorded at all. :class:`Retention` keeps a directory under ``max_bytes`` and
``max_age_s`` by deleting whole files, oldest first (by modification time):

- counted: ``*.mcap``, ``*.mcap.crashed`` (the damaged originals ``rt-estimator
  recover`` keeps) and ``*.mcap.tmp`` (a recover's output in progress);
- a ``.crashed`` copy whose recovered ``.mcap`` is there goes before any data:
  the recovered file holds every record that could be read from it;
- never deleted: a file *in use*, i.e. open in a writer or in ``recover``. Both
  hold a shared ``flock`` on their files for as long as they have them open
  (:func:`hold`), so this holds for every process on the machine, our own
  recorder included. *Being recovered* is exactly that: ``recover`` holds the
  source and its ``X.mcap.tmp`` output; once it is done the source is
  ``X.mcap.crashed`` and no longer held. A ``.tmp`` nobody holds (and untouched
  for ``grace_s``) is a recover that died: garbage, deleted first. The check is
  made just before each delete.

The directory is scanned when told something changed (a file closed) and every
``rescan_s``; in between a pass is a sum, so it can run every second.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from .logs import RateLimitedLog

__all__ = ["SUFFIXES", "Retention", "hold", "in_use"]

log = logging.getLogger(__name__)

SUFFIXES = (".mcap", ".mcap.crashed", ".mcap.tmp")
GRACE_S = 10.0
"""A ``.tmp`` this fresh may be a recover that has opened it and not yet locked it."""


def hold(file: BinaryIO) -> None:
    """Mark an open file *in use* for as long as it stays open (a shared flock)."""
    with contextlib.suppress(OSError):  # a filesystem without locks: the open-file rule remains
        fcntl.flock(file.fileno(), fcntl.LOCK_SH | fcntl.LOCK_NB)


def in_use(path: Path) -> bool:
    """Whether some process holds ``path`` (see :func:`hold`)."""
    try:
        with open(path, "rb") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    except OSError:
        return False  # gone, or no locks here
    return False


@dataclass
class _File:
    path: Path
    size: int
    mtime: float
    redundant: bool
    """Goes before any data: a ``.crashed`` copy whose recovered file exists; a stale ``.tmp``."""


class Retention:
    """Keeps ``directory`` within ``max_bytes`` and ``max_age_s`` (None: no such limit)."""

    def __init__(
        self,
        directory: str | os.PathLike[str],
        *,
        max_bytes: int | None = None,
        max_age_s: float | None = None,
        grace_s: float = GRACE_S,
        check_s: float = 1.0,
        rescan_s: float = 300.0,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if max_bytes is not None and max_bytes <= 0:
            raise ValueError(f"retention budget must be > 0 bytes, got {max_bytes}")
        if max_age_s is not None and max_age_s <= 0:
            raise ValueError(f"retention age must be > 0 s, got {max_age_s}")
        self.directory = Path(directory)
        self.max_bytes = max_bytes
        self.max_age_s = max_age_s
        self.grace_s = grace_s
        self.check_s = check_s
        """How often a recorder should call :meth:`enforce` (0: at every write)."""
        self.rescan_s = rescan_s
        self.clock = clock
        self.deleted_files = 0
        self.deleted_bytes = 0
        self.kept_bytes = 0
        """Bytes of counted files after the last pass, the open file included."""
        self._files: list[_File] = []
        """Every counted file as of the last scan, in deletion order."""
        self._sizes: dict[Path, int] = {}
        self._total = 0
        self._scanned_at = -float("inf")
        self._dirty = True
        self._rate_log = RateLimitedLog(log, 60.0)

    def changed(self) -> None:
        """Something in the directory changed (a file was closed): rescan at the next pass."""
        self._dirty = True

    def enforce(self, open_path: Path | None = None) -> list[Path]:
        """Delete what is over the budget; the files deleted in this pass."""
        if self._dirty or time.monotonic() - self._scanned_at >= self.rescan_s:
            self._scan()
        now = self.clock()
        open_size = _size(open_path) if open_path is not None else 0
        indexed = self._sizes.get(open_path, 0) if open_path is not None else 0
        total = self._total - indexed + open_size
        deleted: list[Path] = []
        gone: set[Path] = set()
        for f in self._files:  # in deletion order (see _scan)
            if f.path == open_path:
                continue
            too_old = self.max_age_s is not None and now - f.mtime > self.max_age_s
            too_big = self.max_bytes is not None and total > self.max_bytes
            if not (too_old or too_big):
                if f.redundant:
                    continue
                break  # the rest is newer still, and everything fits
            if not self._deletable(f, now):
                continue
            try:
                f.path.unlink()
            except FileNotFoundError:
                pass  # someone else removed it: it no longer counts either
            except OSError as exc:
                self._rate_log.error("delete", f"retention: cannot delete {f.path}: {exc}")
                continue
            else:
                self.deleted_files += 1
                self.deleted_bytes += f.size
                deleted.append(f.path)
            total -= f.size
            gone.add(f.path)
        if gone:
            self._files = [f for f in self._files if f.path not in gone]
            self._sizes = {f.path: f.size for f in self._files}
            self._total = sum(self._sizes.values())
        self.kept_bytes = total
        if deleted:
            log.info(
                "retention: deleted %d file(s), oldest %s; %.1f MiB kept",
                len(deleted),
                deleted[0].name,
                total / 2**20,
                extra={"deleted": len(deleted), "kept_bytes": total},
            )
        if self.max_bytes is not None and open_size > self.max_bytes:
            self._rate_log.warning(
                "open", f"retention: the open file alone ({open_size} B) is over the budget "
                f"({self.max_bytes} B): rotate files sooner (--max-mb)",
            )  # fmt: skip
        return deleted

    def _scan(self) -> None:
        files = []
        try:
            entries = list(os.scandir(self.directory))
        except OSError:
            entries = []  # not created yet, or gone: nothing to count
        names = {e.name for e in entries}
        for e in entries:
            if not e.name.endswith(SUFFIXES):
                continue
            try:
                st = e.stat(follow_symlinks=False)
            except OSError:
                continue
            if not e.is_file(follow_symlinks=False):
                continue
            redundant = e.name.endswith(".tmp") or (
                e.name.endswith(".crashed") and e.name.removesuffix(".crashed") in names
            )
            files.append(_File(Path(e.path), st.st_size, st.st_mtime, redundant))
        files.sort(key=lambda f: (not f.redundant, f.mtime))
        self._files = files
        self._sizes = {f.path: f.size for f in files}
        self._total = sum(self._sizes.values())
        self._scanned_at = time.monotonic()
        self._dirty = False

    def _deletable(self, f: _File, now: float) -> bool:
        """Checked afresh, just before the delete: nobody holds it, no fresh ``.tmp``."""
        if f.path.name.endswith(".tmp"):
            try:
                if now - f.path.stat().st_mtime < self.grace_s:
                    return False
            except OSError:
                return True  # gone already: dropping it is harmless
        return not in_use(f.path)


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0
