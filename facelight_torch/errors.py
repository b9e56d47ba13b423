"""The project's errors: :class:`FacelightError` for expected failures that the command line prints as one line
without a traceback, and its three kinds (input, config, model file).

Example:
    >>> issubclass(ConfigError, FacelightError) and issubclass(ConfigError, ValueError)
    True
"""
from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from typing import Iterator

__all__ = ["FacelightError", "InputError", "ConfigError", "ModelFileError", "read_bytes", "read_jsonl",
           "one_line_errors"]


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


def read_jsonl(path: str | Path, what: str = "JSON-lines file", error: type[FacelightError] = InputError,
               allow_empty: bool = False) -> list[dict]:
    r"""The rows of a JSON-lines file (one JSON object a line, blank lines skipped); a missing or unreadable file
    or a line that is not JSON raises ``error`` naming the file and the line (1-based).

    Example:
        >>> p = tmp / "rows.jsonl"; _ = p.write_text('{"frame": 0}\n\n{"frame": 1}\n')
        >>> [r["frame"] for r in read_jsonl(p)]
        [0, 1]
        >>> _ = p.write_text('{"frame": 0}\nnot json\n'); read_jsonl(p)
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: ...rows.jsonl: line 2 is not JSON (...)
    """
    import json

    p = Path(path)
    text = read_bytes(p, what, error, allow_empty=True).decode("utf-8", errors="replace")
    rows = []
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            raise error(f"{p}: line {i} is not JSON ({e.msg})") from None
    if not rows and not allow_empty:
        raise error(f"{p}: empty {what} (expected one JSON object per line)")
    return rows


@contextlib.contextmanager
def one_line_errors(prog: str) -> Iterator[None]:
    """For a module's ``python -m`` entry: a :class:`FacelightError` inside is printed as ``PROG: error: MESSAGE``
    on stderr and the process exits with status 2, no traceback (what the ``facelight`` command does).

    Example:
        >>> try:
        ...     with one_line_errors("python -m x"):  # stderr: "python -m x: error: /no/such/file: not found"
        ...         raise InputError("/no/such/file: not found")
        ... except SystemExit as e:
        ...     print("exit status", e.code)
        exit status 2
    """
    try:
        yield
    except FacelightError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
