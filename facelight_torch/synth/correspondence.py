"""SFM <-> MediaPipe FaceMesh correspondence: for each of the 468 FaceMesh landmarks, a point on the SFM surface
(triangle id + barycentric coordinates), so that landmarks can be projected from any rendered SFM face.

It is derived from renders by :mod:`facelight_torch.synth.correspondence_build` (``python -m
facelight_torch.synth.correspondence_build``); this module only holds and reads it, so the renderer can use it
without an import circle. The result is stored in ``facelight_torch/data/sfm_facemesh.npz``:
``triangles`` int32 (468,), ``barycentric`` float32 (468, 3), ``hits`` int32 (468,) renders whose ray hit the
mesh, ``spread_mm`` float32 (468,) median distance of the per-render points to their average.

Example:
    >>> c = load_correspondence()
    >>> pts = c.points(fm.mean, fm.triangles)     # (468, 3) surface points on any SFM-topology mesh
    >>> pts.shape
    (468, 3)
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facelight_torch.errors import FacelightError
from facelight_torch.paths import DATA_DIR

__all__ = ["NUM_LANDMARKS", "Correspondence", "default_path", "load_correspondence", "save_correspondence"]

#: Number of MediaPipe FaceMesh landmarks (without the iris points).
NUM_LANDMARKS = 468


def default_path() -> Path:
    """``facelight_torch/data/sfm_facemesh.npz`` inside the package."""
    return DATA_DIR / "sfm_facemesh.npz"


@dataclass
class Correspondence:
    """Triangle ids (468,) int32 and barycentric coordinates (468, 3) float32 on the SFM's triangle list."""

    triangles: np.ndarray
    barycentric: np.ndarray
    hits: np.ndarray | None = None
    spread_mm: np.ndarray | None = None

    def points(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """Surface points (468, 3) of a mesh with the SFM topology: vertices (V, 3), faces (F, 3)."""
        tri = np.asarray(vertices, np.float64)[np.asarray(faces)[self.triangles]]  # (468, 3, 3)
        return np.einsum("nk,nkd->nd", self.barycentric.astype(np.float64), tri)


def save_correspondence(c: Correspondence, path: str | Path | None = None) -> Path:
    """Write ``c`` atomically (compressed npz, a few kB)."""
    from facelight_torch.atomic import atomic_path

    p = Path(path) if path is not None else default_path()
    p.parent.mkdir(parents=True, exist_ok=True)
    extra = {}
    if c.hits is not None:
        extra["hits"] = np.asarray(c.hits, np.int32)
    if c.spread_mm is not None:
        extra["spread_mm"] = np.asarray(c.spread_mm, np.float32)
    with atomic_path(p) as tmp:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, triangles=np.asarray(c.triangles, np.int32),
                                barycentric=np.asarray(c.barycentric, np.float32), **extra)
        tmp.chmod(0o644)
    return p


def load_correspondence(path: str | Path | None = None) -> Correspondence:
    """Read the correspondence; a missing or malformed file is a FacelightError naming it and how to rebuild it."""
    p = Path(path) if path is not None else default_path()
    how = "rebuild it with: python -m facelight_torch.synth.correspondence_build"
    if not p.is_file():
        raise FacelightError(f"{p}: SFM<->FaceMesh correspondence not found; {how}")
    try:
        with np.load(p) as z:
            tri = np.asarray(z["triangles"], np.int32)
            bary = np.asarray(z["barycentric"], np.float32)
            hits = np.asarray(z["hits"], np.int32) if "hits" in z else None
            spread = np.asarray(z["spread_mm"], np.float32) if "spread_mm" in z else None
    except Exception as e:
        raise FacelightError(f"{p}: unreadable correspondence ({e}); {how}") from None
    if tri.shape != (NUM_LANDMARKS,) or bary.shape != (NUM_LANDMARKS, 3):
        raise FacelightError(f"{p}: expected triangles (468,) and barycentric (468, 3), got {tri.shape}, {bary.shape}; {how}")
    return Correspondence(tri, bary, hits, spread)
