"""The one exception type for expected failures that the command line prints without a traceback."""
from __future__ import annotations

from pathlib import Path

__all__ = ["FacelightError", "InputError", "ModelFileError", "read_bytes"]


class FacelightError(Exception):
    """An expected failure (bad input, missing data); the message names the file or value."""


class InputError(FacelightError, ValueError):
    """An input file or value is unusable (corrupt, truncated, wrong size, NaN...)."""


class ModelFileError(FacelightError, ValueError):
    """A model file is unreadable, corrupted or does not match (version, J, K)."""


def read_bytes(path: str | Path, what: str = "file", error: type[FacelightError] = InputError,
               allow_empty: bool = False) -> bytes:
    """The bytes of an input file; a missing, unreadable or empty file raises ``error`` naming it and ``what``."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise error(f"{p}: {what} not found") from None
    except IsADirectoryError:
        raise error(f"{p}: is a folder, expected a {what}") from None
    except OSError as e:
        raise error(f"{p}: cannot read {what}: {e.strerror or e}") from None
    if not data and not allow_empty:
        raise error(f"{p}: empty {what} (truncated?)")
    return data
