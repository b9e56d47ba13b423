"""Sample positions on the face, registered across people by the 468 FaceMesh landmarks.

A position is a point in a landmark triangle: three landmark indices and barycentric weights, so it follows
the face's shape, expression and pose wherever the landmarks go. The paper's baseline registers positions by the
two eyes alone (a similarity frame through the eye centres); both are available (``frame="landmarks"`` or
``frame="eyes"``).

The dense initial set is a regular grid over likely skin (forehead, nose, cheeks, chin; not the eyes, brows,
lips or the face outline) in the canonical (mean) landmark layout; training then keeps the J most reliable
positions (see :func:`facelight_torch.light.rtf.select_positions`).

Example:
    >>> pos = SamplePositions.dense(canonicalise(landmarks[None])[0], spacing=0.04)   # from a (468, 2) layout
    >>> pts = pos.points(landmarks)       # (J, 2) pixel x, y for this face
    >>> pts.shape == (len(pos), 2)
    True
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from facelight_torch.errors import InputError
from facelight_torch.face.landmarks import FACE_OVAL

__all__ = [
    "SamplePositions",
    "PointsBuffer",
    "EXCLUDED_LANDMARKS",
    "RIGHT_EYE",
    "LEFT_EYE",
    "eye_centres",
    "canonicalise",
    "DEFAULT_NUM_POINTS",
]

#: the default number J of sample positions kept (every shipped config and model uses it)
DEFAULT_NUM_POINTS = 800

# FaceMesh landmark sets (from mediapipe.solutions.face_mesh connection sets), hard-coded to keep the import light.
RIGHT_EYE = (7, 33, 133, 144, 145, 153, 154, 155, 157, 158, 159, 160, 161, 163, 173, 246)  # subject's right
LEFT_EYE = (249, 263, 362, 373, 374, 380, 381, 382, 384, 385, 386, 387, 388, 390, 398, 466)
_RIGHT_EYE_IDX, _LEFT_EYE_IDX = np.array(RIGHT_EYE), np.array(LEFT_EYE)  # index arrays (no per-call conversion)
_BROWS = (46, 52, 53, 55, 63, 65, 66, 70, 105, 107, 276, 282, 283, 285, 293, 295, 296, 300, 334, 336)
_LIPS = (0, 13, 14, 17, 37, 39, 40, 61, 78, 80, 81, 82, 84, 87, 88, 91, 95, 146, 178, 181, 185, 191, 267, 269,
         270, 291, 308, 310, 311, 312, 314, 317, 318, 321, 324, 375, 402, 405, 409, 415)
_OVAL = FACE_OVAL
EXCLUDED_LANDMARKS = frozenset(RIGHT_EYE + LEFT_EYE + _BROWS + _LIPS + _OVAL)
FOREHEAD_V = -0.3  # face-outline landmarks above this (eye-frame v) bound the forehead and stay usable


def eye_centres(landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centres of the subject's right eye (image left) and left eye (image right) of landmarks (..., 468, >=2),
    each (2,) or (..., 2). Not checked (:meth:`SamplePositions.points` in the ``eyes`` frame calls it per frame).

    Example:
        >>> lm = np.zeros((468, 2)); lm[list(LEFT_EYE)] = [10.0, 2.0]
        >>> eye_centres(lm)
        (array([0., 0.]), array([10.,  2.]))
    """
    lm = np.asarray(landmarks)[..., :2]
    return lm[..., _RIGHT_EYE_IDX, :].mean(-2), lm[..., _LEFT_EYE_IDX, :].mean(-2)


_EYE_ROWS = np.array(RIGHT_EYE + LEFT_EYE)  # both eyes' rows in one gather (eye_axis): the right eye's, then the left's


def eye_axis(landmarks: np.ndarray) -> tuple[float, float]:
    """The eye frame's x axis ``ex = (a, b)`` (left-eye centre - right-eye centre, px) of one landmark set
    (468, >=2) as Python floats; its y axis is ``(-b, a)``. The per-frame form of :func:`_eye_frame` (the same
    means, from one gather).

    Example:
        >>> lm = np.zeros((468, 2)); lm[list(LEFT_EYE), 0] = 10.0
        >>> eye_axis(lm)
        (10.0, 0.0)
    """
    eyes = np.take(np.asarray(landmarks)[:, :2], _EYE_ROWS, axis=0)  # (32, 2): the right eye's, then the left's
    n = len(RIGHT_EYE)
    # each eye's ``mean(0)`` as one sum over a (2, n, 2) view and one division (numpy's mean is this, behind a few
    # Python calls; the same float32 numbers, tested)
    c = np.add.reduce(eyes.reshape(2, n, -1), 1)
    c /= n
    a, b = (c[1] - c[0]).tolist()
    return a, b


def _eye_frame(landmarks: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    r, l = eye_centres(landmarks)
    ex = l - r
    ey = np.stack([-ex[..., 1], ex[..., 0]], axis=-1)  # perpendicular, pointing down the face in image coords
    mid = (r + l) / 2
    return mid, ex, ey


def canonicalise(landmarks: np.ndarray) -> np.ndarray:
    """Landmarks (..., 468, >=2) in the eye frame: origin between the eyes, unit = eye distance, y down the face;
    (..., 468, 2) float64. :class:`~facelight_torch.errors.InputError` for another shape.

    Example:
        >>> lm = np.zeros((468, 2)); lm[list(LEFT_EYE), 0] = 10.0; lm[0] = [5.0, 10.0]   # eyes 10 px apart
        >>> canonicalise(lm)[0]                   # landmark 0, one eye distance below the eyes' midpoint
        array([0., 1.])
    """
    lm = np.asarray(landmarks, np.float64)
    if lm.ndim < 2 or lm.shape[-2] != 468 or lm.shape[-1] < 2:
        raise InputError(f"landmarks must be (..., 468, >=2), got {lm.shape}")
    lm = lm[..., :2]
    mid, ex, ey = _eye_frame(lm)
    d = lm - mid[..., None, :]
    n2 = (ex ** 2).sum(-1)[..., None]
    u = (d * ex[..., None, :]).sum(-1) / n2
    v = (d * ey[..., None, :]).sum(-1) / n2
    return np.stack([u, v], axis=-1)


@dataclass
class SamplePositions:
    """J face positions as (landmark triangle, barycentric weights) and, equivalently, eye-frame coordinates.

    Attributes:
        triangles: (J, 3) int landmark indices.
        barycentric: (J, 3) float weights (sum 1).
        eye_uv: (J, 2) the same positions in the canonical eye frame (for ``frame="eyes"``).
        frame: which registration :meth:`points` uses.

    Example:
        >>> pos = SamplePositions(np.array([[0, 1, 2], [3, 4, 5]]), np.full((2, 3), 1 / 3), np.zeros((2, 2)))
        >>> len(pos), len(pos.subset(np.array([True, False]))), pos.with_frame("eyes").frame
        (2, 1, 'eyes')
        >>> SamplePositions(np.zeros((2, 3)), np.zeros((2, 2)), np.zeros((2, 2)))
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: positions: triangles (2, 3), barycentric (2, 2) and eye_uv (2, 2) must be (J, 3), (J, 3), (J, 2)
    """

    triangles: np.ndarray
    barycentric: np.ndarray
    eye_uv: np.ndarray
    frame: Literal["landmarks", "eyes"] = "landmarks"

    def __post_init__(self) -> None:
        self.triangles = np.ascontiguousarray(self.triangles, np.int64)
        self.barycentric = np.ascontiguousarray(self.barycentric, np.float64)
        self.eye_uv = np.ascontiguousarray(self.eye_uv, np.float64)
        J = self.triangles.shape[0]
        if self.triangles.shape != (J, 3) or self.barycentric.shape != (J, 3) or self.eye_uv.shape != (J, 2):
            raise InputError(
                f"positions: triangles {self.triangles.shape}, barycentric {self.barycentric.shape} and eye_uv "
                f"{self.eye_uv.shape} must be (J, 3), (J, 3), (J, 2)"
            )
        if J and (self.triangles.min() < 0 or self.triangles.max() >= 468):
            raise InputError("positions: landmark indices must be in 0..467")
        if self.frame not in ("landmarks", "eyes"):
            raise InputError(f"positions: frame must be 'landmarks' or 'eyes', got {self.frame!r}")

    def __len__(self) -> int:
        return int(self.triangles.shape[0])

    def subset(self, index: np.ndarray) -> "SamplePositions":
        """The positions at ``index``: (J',) int indices or a (J,) boolean mask (example: the class docstring)."""
        return SamplePositions(self.triangles[index], self.barycentric[index], self.eye_uv[index], self.frame)

    def with_frame(self, frame: Literal["landmarks", "eyes"]) -> "SamplePositions":
        """The same positions registered by another frame (example: the class docstring)."""
        return SamplePositions(self.triangles, self.barycentric, self.eye_uv, frame)

    def points(self, landmarks: np.ndarray) -> np.ndarray:
        """Pixel positions for one face (468, >=2) -> (J, 2), or a batch (N, 468, >=2) -> (N, J, 2).

        Example:
            >>> pos = SamplePositions(np.array([[0, 1, 2]]), np.array([[0.5, 0.5, 0.0]]), np.zeros((1, 2)))
            >>> lm = np.zeros((468, 2)); lm[1] = [4.0, 8.0]
            >>> pos.points(lm), pos.points(np.stack([lm, 2 * lm])).shape
            (array([[2., 4.]]), (2, 1, 2))
        """
        lm = np.asarray(landmarks, np.float64)[..., :2]
        if lm.shape[-2] != 468:
            raise InputError(f"landmarks must be (..., 468, 2), got {np.shape(landmarks)}")
        if self.frame == "eyes":
            mid, ex, ey = _eye_frame(lm)
            u, v = self.eye_uv[:, 0], self.eye_uv[:, 1]
            return mid[..., None, :] + u[:, None] * ex[..., None, :] + v[:, None] * ey[..., None, :]
        t, b = self.triangles, self.barycentric
        if lm.ndim == 2:  # one face: 1-D gathers are several times faster than (J, 2) broadcasting
            x, y = lm[:, 0], lm[:, 1]
            out = np.empty((len(t), 2))
            out[:, 0] = x.take(t[:, 0]) * b[:, 0] + x.take(t[:, 1]) * b[:, 1] + x.take(t[:, 2]) * b[:, 2]
            out[:, 1] = y.take(t[:, 0]) * b[:, 0] + y.take(t[:, 1]) * b[:, 1] + y.take(t[:, 2]) * b[:, 2]
            return out
        return (lm[..., t[:, 0], :] * b[:, 0:1] + lm[..., t[:, 1], :] * b[:, 1:2]
                + lm[..., t[:, 2], :] * b[:, 2:3])

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Arrays for a checkpoint (see :meth:`from_arrays`): ``pos_triangles`` (J, 3) int32, ``pos_barycentric``
        (J, 3) float32, ``pos_eye_uv`` (J, 2) float32, ``pos_frame`` a 0-d string array.

        Example:
            >>> pos = SamplePositions(np.array([[0, 1, 2]]), np.array([[0.5, 0.5, 0.0]]), np.zeros((1, 2)))
            >>> d = pos.to_arrays(); sorted(d), d["pos_triangles"].dtype
            (['pos_barycentric', 'pos_eye_uv', 'pos_frame', 'pos_triangles'], dtype('int32'))
            >>> SamplePositions.from_arrays(d).triangles.tolist()
            [[0, 1, 2]]
        """
        return {
            "pos_triangles": self.triangles.astype(np.int32),
            "pos_barycentric": self.barycentric.astype(np.float32),
            "pos_eye_uv": self.eye_uv.astype(np.float32),
            "pos_frame": np.array(self.frame),
        }

    @staticmethod
    def from_arrays(d: dict) -> "SamplePositions":
        """The positions of :meth:`to_arrays`'s arrays (e.g. a model file's): (J, 3), (J, 3), (J, 2) and the frame."""
        return SamplePositions(d["pos_triangles"], d["pos_barycentric"], d["pos_eye_uv"], str(d["pos_frame"]))

    @staticmethod
    def dense(canonical: np.ndarray, spacing: float = 0.05, frame: Literal["landmarks", "eyes"] = "landmarks",
              exclude: frozenset[int] | None = None) -> "SamplePositions":
        """A regular grid of positions over likely skin.

        Args:
            canonical: (468, 2) mean landmarks in the eye frame (:func:`canonicalise` averaged over faces).
            spacing: grid step in eye distances (0.05 gives about 1000 positions).
            exclude: landmarks whose triangles are not skin; default: eyes, brows, lips and the face outline
                below the forehead (the outline's top, the hairline, bounds the forehead, which is kept:
                including it improved Yale B cross-validation from 8.7 to 8.4 deg mean).

        Example (``landmarks`` a face's (468, 2) landmarks):
            >>> pos = SamplePositions.dense(canonicalise(landmarks), spacing=0.1)
            >>> pos.triangles.shape[1], bool(np.allclose(pos.barycentric.sum(1), 1.0)), pos.frame
            (3, True, 'landmarks')
        """
        from scipy.spatial import Delaunay

        c = np.asarray(canonical, np.float64)
        if c.shape != (468, 2):
            raise InputError(f"canonical landmarks must be (468, 2), got {c.shape}")
        if exclude is None:
            exclude = frozenset(i for i in EXCLUDED_LANDMARKS if not (i in _OVAL and c[i, 1] < FOREHEAD_V))
        tri = Delaunay(c)
        simplices = tri.simplices
        ex = np.array(sorted(exclude))
        keep_tri = ~np.isin(simplices, ex).any(axis=1)
        # also drop thin slivers of the triangulation (outside the convex face, e.g. across the mouth)
        p = c[simplices]
        area = 0.5 * np.abs(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]))
        longest = np.max(np.linalg.norm(p - np.roll(p, 1, axis=1), axis=-1), axis=1)
        keep_tri &= area > 0.02 * longest ** 2
        lo, hi = c.min(0), c.max(0)
        gx = np.arange(lo[0], hi[0], spacing) + spacing / 2
        gy = np.arange(lo[1], hi[1], spacing) + spacing / 2
        g = np.stack(np.meshgrid(gx, gy), -1).reshape(-1, 2)
        s = tri.find_simplex(g)
        ok = s >= 0
        ok[ok] = keep_tri[s[ok]]
        g, s = g[ok], s[ok]
        T = tri.transform[s]  # (n, 3, 2)
        b01 = np.einsum("nij,nj->ni", T[:, :2], g - T[:, 2])
        bary = np.concatenate([b01, 1 - b01.sum(1, keepdims=True)], axis=1)
        return SamplePositions(simplices[s], bary, g, frame)


class PointsBuffer:
    """:meth:`SamplePositions.points` of one face cast to float32, written into a preallocated (J, 2) array: the
    per-frame form (about 8 numpy calls on preallocated buffers instead of about 35 that allocate), the same
    numbers bit for bit (each coordinate ``l0 b0 + l1 b1 + l2 b2`` in float64, summed left to right, then
    rounded to float32). One per caller: the buffers are its own (``out`` is overwritten by every call).

    Args:
        positions: the :class:`SamplePositions` (``frame="eyes"`` falls back to :meth:`SamplePositions.points`).
        out: the (J, 2) float32 array to write (e.g. a buffer bound to onnxruntime), or None (one of its own).

    Example:
        >>> pos = SamplePositions(np.array([[0, 1, 2]]), np.array([[0.5, 0.25, 0.25]]), np.zeros((1, 2)))
        >>> pb = PointsBuffer(pos)
        >>> lm = np.zeros((468, 2), np.float32); lm[1] = [4.0, 8.0]
        >>> pb(lm), pb.out                                            # (finite?, the (J, 2) points)
        (True, array([[1., 2.]], dtype=float32))
    """

    def __init__(self, positions: SamplePositions, out: np.ndarray | None = None) -> None:
        J = len(positions)
        if out is None:
            out = np.zeros((J, 2), np.float32)
        if out.shape != (J, 2) or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise InputError(f"out must be a C-contiguous ({J}, 2) float32 array, got {out.shape} {out.dtype}")
        self.positions, self.out = positions, out
        self._lm = np.empty((2, 468))  # the landmarks' x and y rows, float64
        self._finite = np.empty((2, 468), np.bool_)
        self._tri = np.ascontiguousarray(positions.triangles.T)  # (3, J)
        self._bary = np.ascontiguousarray(positions.barycentric.T)  # (3, J)
        self._g = np.empty((2, 3, J))  # [coordinate, corner, position]: landmark coordinate x weight
        self._s = np.empty((2, J))
        self._out_t = out.T  # (2, J) view of out

    def __call__(self, landmarks: np.ndarray) -> bool:
        """Write the points of ``landmarks`` (468, >=2) px into :attr:`out`; False (``out`` not written) when a
        landmark's x or y is not finite."""
        lm = np.asarray(landmarks)
        if lm.ndim != 2 or lm.shape[0] != 468 or lm.shape[1] < 2:
            raise InputError(f"landmarks must be (468, >=2), got {lm.shape}")
        np.copyto(self._lm, lm[:, :2].T)  # float32 -> float64 is exact
        if np.count_nonzero(np.isfinite(self._lm, out=self._finite)) != self._lm.size:
            return False
        if self.positions.frame != "landmarks":
            np.copyto(self.out, self.positions.points(self._lm.T), casting="same_kind")
            return True
        g, s = self._g, self._s
        np.take(self._lm, self._tri, axis=1, out=g)  # (2, 3, J)
        np.multiply(g, self._bary, out=g)
        np.add(g[:, 0], g[:, 1], out=s)
        np.add(s, g[:, 2], out=s)
        np.copyto(self._out_t, s, casting="same_kind")  # float64 -> float32: astype's rounding
        return True
