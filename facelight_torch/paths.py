"""Where facelight's own files live: the package, its bundled data and the repository's ``models/`` folder.

Written once here so that a module can move between subpackages without its data paths breaking.

Example:
    >>> (DATA_DIR / "facemesh_template.npz").is_file()
    True
"""
from __future__ import annotations

from pathlib import Path

__all__ = ["PACKAGE_DIR", "DATA_DIR", "DEMO_DIR", "REPO_DIR", "MODELS_DIR"]

PACKAGE_DIR = Path(__file__).resolve().parent
DATA_DIR = PACKAGE_DIR / "data"
DEMO_DIR = DATA_DIR / "demo"
REPO_DIR = PACKAGE_DIR.parent
MODELS_DIR = REPO_DIR / "models"
