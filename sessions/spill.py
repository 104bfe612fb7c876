"""The disk tier: one raw file per spilled episode in a private directory.

A spill file holds exactly ``spec.nbytes`` bytes: the episode's host buffer in the canonical flat
layout (native byte order), so a read back is bit-exact. The files belong to one running store
(episode IDs never appear in file names) and are removed with it; they are a cache, not a
durable format (snapshots are that). Writes are not fsync'ed. A released file is kept (up to
``SPARE_FILES`` of them) and overwritten by the next spill, which is cheaper than creating a file
and unlinking another.
"""

from __future__ import annotations

import errno
import itertools
import os
import shutil
import tempfile
import threading
from pathlib import Path

from sessions.errors import ResourceExhausted, StorageError
from sessions.host import HostBuffer

SPARE_FILES = 2


class SpillDir:
    """A fresh ``t2mem-spill-*`` directory under ``root`` holding at most ``capacity`` files."""

    def __init__(self, root: str | os.PathLike[str], capacity: int, episode_bytes: int) -> None:
        Path(root).mkdir(parents=True, exist_ok=True)
        self.path = Path(tempfile.mkdtemp(prefix="t2mem-spill-", dir=root))
        self.capacity = capacity
        self.episode_bytes = episode_bytes
        self._names = itertools.count()
        self._spare: list[Path] = []
        self._spare_lock = threading.Lock()

    def write(self, buffer: HostBuffer) -> Path:
        """Write one state to a spare or a new file; on failure no file is left behind."""
        with self._spare_lock:
            spare = self._spare.pop() if self._spare else None
        path = spare or self.path / f"{next(self._names):08d}.state"
        try:
            with open(path, "r+b" if spare else "wb", buffering=0) as f:
                _write_all(f, buffer.bytes)
        except OSError as exc:
            path.unlink(missing_ok=True)
            if exc.errno in (errno.ENOSPC, errno.EDQUOT):
                raise ResourceExhausted(
                    "disk",
                    self.capacity,
                    self.capacity * self.episode_bytes,
                    0,
                    f"no space left in {self.path}",
                ) from exc
            raise StorageError(str(path), f"write failed: {exc}") from exc
        return path

    def read_into(self, path: Path, buffer: HostBuffer) -> None:
        """Read a spill file back into ``buffer`` (its size must match exactly)."""
        try:
            with open(path, "rb", buffering=0) as f:
                got = _read_all(f, buffer.bytes)
                extra = f.read(1)
        except OSError as exc:
            raise StorageError(str(path), f"read failed: {exc}") from exc
        if got != self.episode_bytes or extra:
            raise StorageError(str(path), f"expected {self.episode_bytes} bytes, found a different size")

    def release(self, path: Path) -> None:
        """The file's state is no longer needed: keep it as a spare, or delete it."""
        with self._spare_lock:
            if len(self._spare) < SPARE_FILES:
                self._spare.append(path)
                return
        path.unlink(missing_ok=True)

    def close(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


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
