"""The disk tier: one raw file per spilled episode in a private directory.

A spill file holds exactly ``spec.nbytes`` bytes: the episode's host buffer in the canonical flat
layout (native byte order), so a read back is bit-exact. The files belong to one running store
(episode IDs never appear in file names) and are removed with it; they are a cache, not a
durable format (snapshots are that). Writes are not fsync'ed. A released file is kept (up to
``SPARE_FILES`` of them) and overwritten by the next spill, which is cheaper than creating a file
and unlinking another.

Failures are typed and say nothing of the server's file system: ``StorageError`` (operation
``spill write`` or ``spill read`` and the OS's reason) or, when the file system is full,
``ResourceExhausted`` on the disk tier. Each cause (operation and errno) is logged once, with the
path, on the ``t2mem.sessions`` logger; the caller keeps the episode where it was.
"""

from __future__ import annotations

import errno
import itertools
import logging
import os
import shutil
import tempfile
import threading
from pathlib import Path

from t2mem_sessions.errors import InvalidArgument, ResourceExhausted, StorageError
from t2mem_sessions.host import HostBuffer

SPARE_FILES = 2
WRITE = "spill write"
READ = "spill read"

log = logging.getLogger("t2mem.sessions")


class SpillDir:
    """A fresh ``t2mem-spill-*`` directory under ``root`` holding at most ``capacity`` files."""

    def __init__(self, root: str | os.PathLike[str], capacity: int, episode_bytes: int) -> None:
        try:
            Path(root).mkdir(parents=True, exist_ok=True)
            self.path = Path(tempfile.mkdtemp(prefix="t2mem-spill-", dir=root))
        except OSError as exc:  # at start-up: the operator's own path is named
            raise InvalidArgument(
                "spill_dir", "a directory this process can create files in", f"{root} ({_reason(exc)})"
            ) from None
        self.capacity = capacity
        self.episode_bytes = episode_bytes
        self._names = itertools.count()
        self._spare: list[Path] = []
        self._spare_lock = threading.Lock()
        self._logged: set[tuple[str, str]] = set()  # (operation, cause) already logged

    def write(self, buffer: HostBuffer) -> Path:
        """Write one state to a spare or a new file; on failure no file is left behind."""
        with self._spare_lock:
            spare = self._spare.pop() if self._spare else None
        path = spare or self.path / f"{next(self._names):08d}.state"
        try:
            # No O_TRUNC: a spare is overwritten in place (same size); a vanished one is recreated.
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o600)
            with os.fdopen(fd, "wb", buffering=0) as f:
                _write_all(f, buffer.bytes)
        except OSError as exc:
            _unlink_quietly(path)
            self._log_once(WRITE, exc)
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                raise ResourceExhausted(
                    "disk",
                    self.capacity,
                    self.capacity * self.episode_bytes,
                    0,
                    "no space left on the spill file system",
                ) from None
            raise StorageError(WRITE, _reason(exc)) from None
        return path

    def read_into(self, path: Path, buffer: HostBuffer) -> None:
        """Read a spill file back into ``buffer`` (its size must match exactly)."""
        try:
            with open(path, "rb", buffering=0) as f:
                got = _read_all(f, buffer.bytes)
                extra = f.read(1)
        except OSError as exc:
            self._log_once(READ, exc)
            raise StorageError(READ, _reason(exc)) from None
        if got != self.episode_bytes or extra:
            reason = f"expected a file of {self.episode_bytes} bytes, found a different size"
            self._log_once(READ, OSError(reason), cause="size")
            raise StorageError(READ, reason)

    def release(self, path: Path) -> None:
        """The file's state is no longer needed: keep it as a spare, or delete it."""
        with self._spare_lock:
            if len(self._spare) < SPARE_FILES:
                self._spare.append(path)
                return
        _unlink_quietly(path)

    def close(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)

    def _log_once(self, operation: str, exc: OSError, cause: str | None = None) -> None:
        """Log a failure with its path the first time its cause (operation, errno) is seen."""
        cause = cause or (errno.errorcode.get(exc.errno, str(exc.errno)) if exc.errno else type(exc).__name__)
        with self._spare_lock:
            if (operation, cause) in self._logged:
                return
            self._logged.add((operation, cause))
        log.error(
            "disk tier: %s failed under %s: %s (%s; logged once per cause)", operation, self.path, exc, cause
        )


def _reason(exc: OSError) -> str:
    """The OS's reason without the file name (``strerror``), e.g. 'No space left on device'."""
    return exc.strerror or type(exc).__name__


def _unlink_quietly(path: Path) -> None:
    try:
        path.unlink(missing_ok=True)
    except OSError:  # e.g. the spill directory itself is gone or unusable
        pass


def _write_all(f, data: memoryview) -> None:
    done = 0
    while done < len(data):
        done += f.write(data[done:])


def _read_all(f, out: memoryview) -> int:
    done = 0
    while done < len(out):
        n = f.readinto(out[done:])
        if not n:
            break
        done += n
    return done
