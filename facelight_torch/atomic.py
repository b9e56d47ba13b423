"""Atomic output files: write to a temporary name beside the target, then rename.

A failed or interrupted write never leaves a half-written file and never destroys an earlier output.

Example:
    >>> with atomic_path(tmp / "result.json") as part:      # written to a temporary name, renamed at the end
    ...     _ = part.write_text("{}")
    >>> (tmp / "result.json").read_text()
    '{}'
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Iterator

from facelight_torch.errors import FacelightError

__all__ = ["atomic_path", "write_json", "write_text", "ensure_writable_dir", "OutputError"]


class OutputError(FacelightError, OSError):
    """An output path cannot be written; the message names it."""


def ensure_writable_dir(path: str | os.PathLike) -> Path:
    """Create ``path`` (and parents) if needed and check it is a writable folder."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{p}: cannot create output folder: {e.strerror or e}") from None
    if not p.is_dir():
        raise OutputError(f"{p}: not a folder")
    if not os.access(p, os.W_OK | os.X_OK):
        raise OutputError(f"{p}: output folder is not writable")
    return p


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success it is renamed onto ``path``.

    The temporary name keeps the target's extension (``suffix`` overrides it) so that writers which pick a
    format by extension (OpenCV, matplotlib, PyAV) work.
    """
    target = Path(path)
    if target.is_dir():
        raise OutputError(f"{target}: is a folder, give a file name")
    folder = target.parent if str(target.parent) else Path(".")
    ensure_writable_dir(folder)
    sfx = target.suffix if suffix is None else suffix
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=f".tmp{sfx}", dir=folder)
    except OSError as e:
        raise OutputError(f"{target}: cannot write: {e.strerror or e}") from None
    os.close(fd)
    tmp_path = Path(tmp)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)  # mkstemp creates 0600; give the final file ordinary permissions
    try:
        yield tmp_path
        try:
            os.replace(tmp_path, target)
        except OSError as e:  # e.g. the target became a folder meanwhile
            raise OutputError(f"{target}: cannot write: {e.strerror or e}") from None
    except BaseException:
        with contextlib.suppress(OSError):
            tmp_path.unlink()
        raise


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write text atomically; returns the path."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> Path:
    """Write JSON atomically (NaN and infinity are refused: they are not JSON)."""
    text = json.dumps(obj, indent=indent, allow_nan=False)
    return write_text(path, text + "\n")
