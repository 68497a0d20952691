"""Atomic file writes and a build-once lock, safe when several processes write the same file.

A fixed temp name (`x.tmp`) is not enough: two robots writing the same cache file would interleave into one
temp file. Each writer gets its own temp file (pid + uuid) in the target's folder (same file system, so
os.replace is atomic); a reader sees either the old or the new complete file, never half of one.
"""
from __future__ import annotations

import contextlib
import fcntl
import os
import uuid
from pathlib import Path
from typing import Callable, Iterator


def unique_temp_path(path: str | Path) -> Path:
    """A temp name next to `path` that no other writer (process or thread) uses. It ends in .tmp, so a
    reader globbing `*.npz` never picks up a file being written."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex}.tmp")


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call write(temp_path), then move the temp file onto `path` atomically (removed if write fails)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = unique_temp_path(path)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    """Write `data` to `path` atomically (see module doc)."""
    return atomic_write(path, lambda tmp: tmp.write_bytes(data))


@contextlib.contextmanager
def exclusive_lock(path: str | Path) -> Iterator[None]:
    """Hold an exclusive fcntl lock on `<path>.lock` (blocking): one process at a time builds `path`."""
    lock = Path(f"{path}.lock")
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a+b") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)
