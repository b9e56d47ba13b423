"""The project's errors: :class:`FacelightError` for expected failures that the command line prints as one line
without a traceback, and its three kinds (input, config, model file).

Example:
    >>> issubclass(ConfigError, FacelightError) and issubclass(ConfigError, ValueError)
    True
"""
from __future__ import annotations

from pathlib import Path

__all__ = ["FacelightError", "InputError", "ConfigError", "ModelFileError", "read_bytes"]


class FacelightError(Exception):
    """An expected failure (bad input, missing data); the message names the file or value."""


class InputError(FacelightError, ValueError):
    """An input file or value is unusable (corrupt, truncated, wrong size, NaN...)."""


class ConfigError(FacelightError, ValueError):
    """A config file, key or setting is wrong (unknown key, wrong type, value out of range); the message names the
    file and key or the setting."""


class ModelFileError(FacelightError, ValueError):
    """A model file is unreadable, corrupted or does not match (version, J, K)."""


def read_bytes(path: str | Path, what: str = "file", error: type[FacelightError] = InputError,
               allow_empty: bool = False) -> bytes:
    """The bytes of an input file; a missing, unreadable or empty file raises ``error`` naming it and ``what``.

    Example:
        >>> read_bytes("/no/such/file", "model file")
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: /no/such/file: model file not found
    """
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
