"""Atomic file writes: a reader sees the old file or the whole new one, never a part."""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

from .errors import S2MError

PARTIAL_SUFFIX = ".partial"  # a file being written, not yet complete


@contextlib.contextmanager
def atomic_file(path: str | Path, mode: str = "wb", what: str = "file") -> Iterator[Any]:
    """A temporary file beside `path`, fsynced and renamed over it when the block succeeds,
    removed if it fails (so a crash never leaves a file that looks complete)."""
    path = Path(path)
    folder = path.parent if str(path.parent) else Path(".")
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=folder)
    except OSError as e:
        raise S2MError(f"{path}: cannot write the {what} ({e.strerror}); check that the folder exists "
                       "and is writable") from None
    try:
        text = "b" not in mode
        with os.fdopen(fd, mode, **({"encoding": "utf-8", "newline": "\n"} if text else {})) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it private; the result is an ordinary file
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
