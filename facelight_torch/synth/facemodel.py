"""The Surrey Face Model (SFM): a shape-only 3D morphable face model, loaded with eos-py.

The SFM is free for non-commercial use (Huber et al., VISAPP 2016). It is not part of this repository: get it
from the eos project (github.com/patrikhuber/eos, folder ``share/``: ``sfm_shape_3448.bin``,
``expression_blendshapes_3448.bin``, ``ibug_to_sfm.txt``) and point ``FACELIGHT_SHARED`` at the folder that
holds ``facemodels/sfm/`` (default ``../shared`` beside the repository).

Units: millimetres. Model frame: x = the face's left (image right for a frontal face), y = up, z = out of the face
(toward a frontal camera). 3448 vertices, 6736 triangles.

Example:
    >>> fm = FaceModel.load()
    >>> v = fm.sample(np.random.default_rng(0))       # (3448, 3) float32 vertices of a random identity
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from facelight_torch.config import shared_dir
from facelight_torch.errors import FacelightError, InputError

__all__ = ["FaceModel", "FaceModelError", "default_model_dir", "EXPRESSIONS"]

EXPRESSIONS = ("anger", "disgust", "fear", "happiness", "sadness", "surprise")
_HOW_TO_GET = (
    "get the Surrey Face Model from the eos project (github.com/patrikhuber/eos, folder share/: "
    "sfm_shape_3448.bin, expression_blendshapes_3448.bin, ibug_to_sfm.txt) and set FACELIGHT_SHARED to the "
    "folder containing facemodels/sfm/; the model is free for non-commercial use only (Huber et al., VISAPP 2016)"
)


class FaceModelError(FacelightError, FileNotFoundError):
    """The face model file is missing or unreadable; the message names the path and where to get it."""


def default_model_dir() -> Path:
    """``<shared>/facemodels/sfm`` (see :func:`facelight_torch.config.shared_dir`)."""
    return shared_dir() / "facemodels" / "sfm"


@dataclass
class FaceModel:
    """Mean shape, PCA basis, expression blendshapes and triangles of the SFM (numpy, float32).

    Example (``fm`` the loaded :meth:`load`, with the Surrey Face Model installed):
        >>> fm.mean.shape == (fm.num_vertices, 3), fm.basis.shape == (3 * fm.num_vertices, fm.num_shape_components)
        (True, True)
    """

    mean: np.ndarray  # (V, 3)
    basis: np.ndarray  # (V*3, S) rescaled PCA basis: coefficients ~ N(0, 1)
    blendshapes: np.ndarray  # (E, V, 3) expression offsets
    blendshape_names: tuple[str, ...]
    triangles: np.ndarray  # (F, 3) int32
    texcoords: np.ndarray  # (V, 2)
    path: Path

    @property
    def num_vertices(self) -> int:
        """V, the number of mesh vertices (3448)."""
        return int(self.mean.shape[0])

    @property
    def num_shape_components(self) -> int:
        """S, the number of PCA shape components (columns of ``basis``)."""
        return int(self.basis.shape[1])

    @staticmethod
    def load(folder: str | os.PathLike | None = None) -> "FaceModel":
        """Load ``sfm_shape_3448.bin`` and ``expression_blendshapes_3448.bin`` from ``folder``.

        Raises:
            FaceModelError: a file is missing or unreadable (names the path, where to get it, the licence).
        """
        d = Path(folder) if folder is not None else default_model_dir()
        return _load_cached(str(d.resolve()))

    def shape(self, coeffs: np.ndarray | None = None, expression: np.ndarray | None = None) -> np.ndarray:
        """Vertices (V, 3) for shape coefficients (S,) in units of standard deviations and blendshape weights (E,)
        (fewer are the leading ones; :class:`~facelight_torch.errors.InputError` for more, or not 1-D).

        Example (``fm`` the loaded model):
            >>> bool(np.array_equal(fm.shape(), fm.mean)), fm.shape(np.ones(3), np.ones(2)).shape == fm.mean.shape
            (True, True)
            >>> fm.shape(np.ones((2, 3)))
            Traceback (most recent call last):
            ...
            facelight_torch.errors.InputError: shape coefficients must be (S',) with S' <= 63, got (2, 3)
        """
        for name, a, n in (("shape coefficients", coeffs, self.num_shape_components),
                           ("expression weights", expression, len(self.blendshapes))):
            if a is not None and (np.ndim(a) != 1 or np.shape(a)[0] > n):
                raise InputError(f"{name} must be ({name[0].upper()}',) with {name[0].upper()}' <= {n}, "
                                 f"got {np.shape(a)}")
        v = self.mean.reshape(-1).copy()
        if coeffs is not None:
            c = np.asarray(coeffs, np.float32)
            v += self.basis[:, : c.shape[0]] @ c
        out = v.reshape(-1, 3)
        if expression is not None:
            w = np.asarray(expression, np.float32)
            out = out + np.tensordot(w, self.blendshapes[: w.shape[0]], axes=1)
        return out.astype(np.float32)

    def sample(self, rng: np.random.Generator, sigma: float = 1.0, expression_scale: float = 0.0) -> np.ndarray:
        """A random identity's vertices (V, 3) float32 mm: coefficients ~ N(0, sigma^2 * eigenvalues), optional
        random expression.

        Example (``fm`` the loaded model):
            >>> v = fm.sample(np.random.default_rng(0), expression_scale=0.5)
            >>> v.shape == (fm.num_vertices, 3), v.dtype
            (True, dtype('float32'))
        """
        c = rng.standard_normal(self.num_shape_components).astype(np.float32) * sigma
        e = None
        if expression_scale > 0:
            e = rng.uniform(0, expression_scale, len(self.blendshape_names)).astype(np.float32)
            e *= rng.random(len(e)) < 0.35
        return self.shape(c, e)


def _read(path: Path, loader):
    if not path.is_file():
        raise FaceModelError(f"{path}: face model file not found; {_HOW_TO_GET}")
    try:
        return loader(str(path))
    except Exception as e:  # eos raises RuntimeError with little detail
        raise FaceModelError(f"{path}: cannot read the face model ({e}); {_HOW_TO_GET}") from None


@lru_cache(maxsize=4)
def _load_cached(folder: str) -> FaceModel:
    import eos

    d = Path(folder)
    model = _read(d / "sfm_shape_3448.bin", eos.morphablemodel.load_model)
    shapes = _read(d / "expression_blendshapes_3448.bin", eos.morphablemodel.load_blendshapes)
    sm = model.get_shape_model()
    mean = np.asarray(sm.get_mean(), np.float32).reshape(-1, 3)
    basis = np.asarray(sm.get_rescaled_pca_basis(), np.float32)
    tris = np.asarray(sm.get_triangle_list(), np.int32)
    tex = np.asarray(model.get_texture_coordinates(), np.float32)
    bs = np.stack([np.asarray(b.deformation, np.float32).reshape(-1, 3) for b in shapes])
    names = tuple(b.name for b in shapes)
    if mean.shape[0] * 3 != basis.shape[0] or bs.shape[1] != mean.shape[0]:
        raise FaceModelError(f"{d}: shape model and blendshapes do not match ({mean.shape[0]} vs {bs.shape[1]} vertices)")
    return FaceModel(mean, basis, bs, names, tris, tex, d)
