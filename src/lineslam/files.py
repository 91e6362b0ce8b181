"""Atomic file writing: a file is either written whole or not at all."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from lineslam.errors import OutputError


def atomic_write(path: str | Path, data: str | bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as err:
        raise OutputError(f"{path}: cannot write: {err.strerror or err}") from err
    try:
        # mkstemp makes the file private (0600); results are ordinary files (0666 & ~umask).
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data.encode("utf-8") if isinstance(data, str) else data)
        os.replace(tmp, path)
    except OSError as err:
        Path(tmp).unlink(missing_ok=True)
        raise OutputError(f"{path}: cannot write: {err.strerror or err}") from err
    return path


def prepare_folder(path: str | Path) -> Path:
    """Create the results folder (and parents); a clear error if that is impossible."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise OutputError(
            f"{path}: cannot create the results folder: {err.strerror or err}"
        ) from err
    if not path.is_dir():
        raise OutputError(f"{path}: exists and is not a folder")
    return path
