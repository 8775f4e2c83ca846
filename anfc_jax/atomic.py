"""Atomic file writes: a file the tools write is either the old one or the new one, never torn.

`atomic_file` writes to a temporary file in the same directory, flushes and fsyncs it, then
renames it over its final name and fsyncs the directory, so a crash or kill -9 at any point
leaves a complete file or none. Every file of a sweep, tuning, falsification or comparison
directory goes through it, JSON included (`anfc_jax.jsonio.dump_json`).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

__all__ = ["atomic_file"]


@contextlib.contextmanager
def atomic_file(path: Path, tag: str = "") -> Iterator[IO[bytes]]:
    """Open a temporary file beside `path`; on success fsync it and rename it to `path`.

    Args:
      path: the final name (its directory is created).
      tag: put in the temporary file's name (the writing process, say), so that a leftover
        tells whose write it was.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".tmp{tag}-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fchmod(f.fileno(), 0o666 & ~_umask())  # mkstemp makes 0600; use the usual mode
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_dir(d: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(d, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
