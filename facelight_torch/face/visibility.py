"""Which sample positions can be seen well in this frame, from the head-frame template and the tracked pose.

At large yaw the positions on the far cheek are foreshortened (their surface turns away from the camera), can
be hidden behind the nose, and the landmarks there pile up on the silhouette, where the samples fall on hair and
background. Per frame, each position j gets a weight from

* **facing**: ``c_j = n_j . v_j``, the cosine between its surface normal ``n_j = R m_j`` (the normal of its
  landmark triangle in the head-frame template, turned into the camera frame) and the ray ``v_j`` from the
  point to the camera; and
* **inside the face hull**: its image point lies inside the convex hull of the face-oval landmarks (FaceMesh's
  silhouette).

``weight_j = clip((c_j - min_cos) / (full_cos - min_cos), 0, 1)`` inside the hull, 0 outside. The solvers take
the positions to use as a mask (the compiled path has fixed per-position prior weights), so positions with weight
0 are dropped (set missing) and the others are kept. The defaults drop surfaces seen more than ~73 deg off
their normal (``min_cos = 0.3``).

Example:
    >>> vis = PositionVisibility(model.positions)
    >>> keep = vis.mask(np.eye(3), np.array([0.0, 0.0, -540.0]), landmarks)   # (J,) bool, frontal head
    >>> keep.shape == (J,), bool(keep.mean() > 0.5)
    (True, True)
    >>> est = model.estimate_image(frame, landmarks, visible=keep)
"""
from __future__ import annotations

import numpy as np

from typing import TYPE_CHECKING

from facelight_torch.errors import InputError

if TYPE_CHECKING:
    from facelight_torch.face.positions import SamplePositions

__all__ = ["position_geometry", "facing_cosines", "inside_hull", "PositionVisibility"]


def position_geometry(triangles: np.ndarray, barycentric: np.ndarray, template: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Head-frame points (J, 3) and outward unit normals (J, 3) of positions given as landmark triangles (J, 3)
    with barycentric weights (J, 3) on a (468, 3) template. Normals point away from a centre 80 mm behind the
    template's centroid (the face is a mask whose z axis points out).

    Example:
        >>> tpl = np.zeros((468, 3)); tpl[1], tpl[2] = [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]   # a triangle in z = 0
        >>> p, n = position_geometry(np.array([[0, 1, 2]]), np.array([[0.5, 0.5, 0.0]]), tpl)
        >>> p, n                                                # its normal points out of the face (+z)
        (array([[5., 0., 0.]]), array([[0., 0., 1.]]))
    """
    tri = np.asarray(triangles, np.int64)
    bary = np.asarray(barycentric, np.float64)
    tpl = np.asarray(template, np.float64)
    if tri.ndim != 2 or tri.shape[1] != 3 or bary.shape != tri.shape or tpl.shape != (468, 3):
        raise InputError(f"positions must be (J, 3) triangles and barycentric on a (468, 3) template, got "
                         f"{tri.shape}, {bary.shape}, {tpl.shape}")
    a, b, c = tpl[tri[:, 0]], tpl[tri[:, 1]], tpl[tri[:, 2]]
    p = a * bary[:, :1] + b * bary[:, 1:2] + c * bary[:, 2:3]
    n = np.cross(b - a, c - a)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(norm > 1e-9, n / np.maximum(norm, 1e-12), np.array([0.0, 0.0, 1.0]))
    centre = tpl.mean(0) - np.array([0.0, 0.0, 80.0])
    n *= np.where(((p - centre) * n).sum(1, keepdims=True) < 0, -1.0, 1.0)
    return p, n


def facing_cosines(points: np.ndarray, normals: np.ndarray, rotation: np.ndarray, translation: np.ndarray
                   ) -> np.ndarray:
    """(J,) cosine between each head-frame normal (J, 3) at its point (J, 3), both turned by the pose (rotation
    (3, 3), translation (3,), mm), and the ray from the point to the camera (at the origin of the camera frame).
    Not checked (the video loop's per-frame visibility calls it; :class:`PositionVisibility` built the arrays).

    Example:
        >>> pts, nrm = np.zeros((2, 3)), np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
        >>> facing_cosines(pts, nrm, np.eye(3), np.array([0.0, 0.0, -500.0]))   # facing the camera; edge-on
        array([1., 0.])
    """
    R = np.asarray(rotation, np.float64)
    t = np.asarray(translation, np.float64).reshape(3)
    pc = points @ R.T + t
    to_cam = -pc / np.linalg.norm(pc, axis=1, keepdims=True)
    return ((normals @ R.T) * to_cam).sum(1)


def inside_hull(points_2d: np.ndarray, outline: np.ndarray) -> np.ndarray:
    """(J,) bool: image points (J, 2) inside the convex hull of ``outline`` (M, 2) pixel points (not checked: the
    per-frame visibility).

    Example:
        >>> square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
        >>> inside_hull(np.array([[5.0, 5.0], [12.0, 5.0]]), square)
        array([ True, False])
    """
    import cv2

    hull = cv2.convexHull(np.ascontiguousarray(outline, np.float32)).reshape(-1, 2).astype(np.float64)
    if len(hull) < 3:
        return np.zeros(len(points_2d), bool)
    e = np.roll(hull, -1, axis=0) - hull  # (M, 2) edges
    d = points_2d[:, None, :] - hull[None]  # (J, M, 2)
    cross = e[None, :, 0] * d[..., 1] - e[None, :, 1] * d[..., 0]
    return np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)


class PositionVisibility:
    """Per-frame visibility of a model's sample positions (see the module doc).

    Args:
        positions: the model's :class:`~facelight_torch.face.positions.SamplePositions` (landmark frame).
        template: (468, 3) head-frame template (default: the tracker's).
        min_cos, full_cos: facing cosines where the weight is 0 and 1.

    Example (``model`` a FaceLightModel; per frame: the module docstring):
        >>> vis = PositionVisibility(model.positions)
        >>> vis.points.shape == vis.normals.shape == (J, 3)           # head-frame points and normals (mm)
        True
        >>> PositionVisibility(model.positions, min_cos=0.6)
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: need 0 <= min_cos < full_cos <= 1, got 0.6, 0.5
    """

    def __init__(self, positions: "SamplePositions", template: np.ndarray | None = None, min_cos: float = 0.3,
                 full_cos: float = 0.5) -> None:
        from facelight_torch.face.head_frame import head_points
        from facelight_torch.face.tracking import FACE_OVAL, load_template

        if not 0.0 <= min_cos < full_cos <= 1.0:
            raise InputError(f"need 0 <= min_cos < full_cos <= 1, got {min_cos}, {full_cos}")
        tpl = head_points(load_template()) if template is None else np.asarray(template, np.float64)
        self.triangles = np.asarray(positions.triangles, np.int64)
        self.barycentric = np.asarray(positions.barycentric, np.float64)
        self.points, self.normals = position_geometry(self.triangles, self.barycentric, tpl)
        self.min_cos, self.full_cos = float(min_cos), float(full_cos)
        self.oval = np.asarray(FACE_OVAL, np.int64)

    def weights(self, rotation: np.ndarray, translation: np.ndarray, landmarks: np.ndarray | None = None
                ) -> np.ndarray:
        """(J,) float in [0, 1] for a head pose (rotation (3, 3), translation (3,) mm); with ``landmarks``
        (468, >= 2) positions outside the face-oval hull get 0.

        Example (``model`` a FaceLightModel, ``landmarks`` a frontal face's (468, 2) landmarks):
            >>> w = PositionVisibility(model.positions).weights(np.eye(3), np.array([0.0, 0.0, -540.0]), landmarks)
            >>> w.shape == (J,), bool(w.min() >= 0.0 and w.max() <= 1.0)
            (True, True)
        """
        c = facing_cosines(self.points, self.normals, rotation, translation)
        w = np.clip((c - self.min_cos) / (self.full_cos - self.min_cos), 0.0, 1.0)
        if landmarks is not None:
            lm = np.asarray(landmarks, np.float64)[:, :2]
            if lm.shape != (468, 2):
                raise InputError(f"landmarks must be (468, >= 2), got {np.shape(landmarks)}")
            p2 = (lm[self.triangles] * self.barycentric[:, :, None]).sum(1)
            w = np.where(inside_hull(p2, lm[self.oval]), w, 0.0)
        return w

    def mask(self, rotation: np.ndarray, translation: np.ndarray, landmarks: np.ndarray | None = None
             ) -> np.ndarray:
        """(J,) bool: the positions to use (weight > 0) (example: the module docstring)."""
        return self.weights(rotation, translation, landmarks) > 0.0
