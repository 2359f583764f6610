"""Files written whole or not at all: the ONE atomic writer every writer of the package uses.

The content goes to a temporary file in the destination's own folder (so the final rename never crosses a file
system), is flushed to disk, gets the mode :data:`FILE_MODE` and replaces the destination with ``os.replace``
(atomic on POSIX and Windows).  A reader therefore sees the old file or the new one, never a half-written one,
and a failing writer leaves no temporary file behind.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import BinaryIO, Callable

#: Mode of every file the package writes (results, tables, figures, reports): owner read/write, world-readable.
FILE_MODE = 0o644


def atomic_write(path: str | Path, write: Callable[[BinaryIO], object], mode: int = FILE_MODE) -> Path:
    """Create or replace ``path`` with what ``write(fh)`` writes to the binary file object ``fh``.

    The parent folder is created if needed.  Returns ``path`` as a :class:`~pathlib.Path`.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)                       # mkstemp creates 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(path: str | Path, data: bytes, mode: int = FILE_MODE) -> Path:
    """Create or replace ``path`` with ``data`` (see :func:`atomic_write`)."""
    return atomic_write(path, lambda fh: fh.write(data), mode)


def atomic_write_text(path: str | Path, text: str, mode: int = FILE_MODE) -> Path:
    """Create or replace ``path`` with ``text`` encoded as UTF-8 (see :func:`atomic_write`)."""
    return atomic_write_bytes(path, text.encode("utf-8"), mode)
