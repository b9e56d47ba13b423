"""The one exception type for expected failures that the command line prints without a traceback."""
from __future__ import annotations

__all__ = ["FacelightError", "InputError", "ModelFileError"]


class FacelightError(Exception):
    """An expected failure (bad input, missing data); the message names the file or value."""


class InputError(FacelightError, ValueError):
    """An input file or value is unusable (corrupt, truncated, wrong size, NaN...)."""


class ModelFileError(FacelightError, ValueError):
    """A model file is unreadable, corrupted or does not match (version, J, K)."""
