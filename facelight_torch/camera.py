"""The one camera model and the one rotation convention (CONVENTIONS.md, "Camera and head pose").

* Camera frame: x = image right, y = up, z = toward the viewer (OpenGL / pyrender); points in front have z < 0.
* Pixel coordinates (x right, y down) have their origin at the **top-left corner** of the image: pixel (i, j)
  (column i, row j) covers ``[i, i + 1) x [j, j + 1)`` and its centre is ``(i + 0.5, j + 0.5)``. This is what
  MediaPipe (``x * W``), OpenGL / pyrender (window coordinates) and a principal point at ``(W / 2, H / 2)``
  use; the samplers read pixel (i, j) at its centre.
* Pinhole (:class:`Camera`): ``u = cx + f x / (-z)``, ``v = cy - f y / (-z)``; default ``f = max(W, H)``,
  ``(cx, cy) = (W / 2, H / 2)``.
* Head pose: ``X_cam = R X_head + t`` with ``R = Rz(roll) @ Ry(yaw) @ Rx(pitch)`` (:func:`rotation_from_euler`,
  :func:`euler_angles`): pitch about x first, then yaw about y (up), then roll about z (the viewing axis), all
  in the camera frame, degrees. Yaw > 0 turns the face toward image right, pitch > 0 turns it down.

Example:
    >>> cam = Camera.for_frame(640, 480)                  # f = 640, principal point (320, 240)
    >>> cam.project(np.array([[0.0, 0.0, -500.0]]))       # on the optical axis: the image centre
    array([[320., 240.]])
    >>> np.round(euler_angles(rotation_from_euler(20, -5, 3)), 6)
    array([20., -5.,  3.])
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from facelight_torch.errors import InputError

if TYPE_CHECKING:
    import pyrender

__all__ = ["Camera", "rotation_from_euler", "euler_angles", "rotation_angle_deg", "view_angle_deg", "PIXEL_CENTRE",
           "directional_light_pose"]

#: pixel (i, j)'s centre is at pixel coordinates (i + PIXEL_CENTRE, j + PIXEL_CENTRE) (origin: the image's corner)
PIXEL_CENTRE = 0.5


@dataclass(frozen=True)
class Camera:
    """Pinhole camera in facelight's camera frame, square pixels (see the module docstring).

    Attributes:
        width, height: image size in pixels; focal: focal length in pixels; cx, cy: principal point (pixel
        coordinates, origin at the image's top-left corner).

    Example:
        >>> cam = Camera.for_frame(640, 480)
        >>> cam.focal, (cam.cx, cam.cy), cam.K[0].tolist()
        (640.0, (320.0, 240.0), [640.0, 0.0, 320.0])
        >>> cam.project(np.array([[50.0, 25.0, -640.0]]))          # right of and above the axis: x up, y down
        array([[370., 215.]])
        >>> cam.ray(np.array([320.0, 240.0]))                       # through the principal point: straight ahead
        array([ 0., -0., -1.])
    """

    width: int
    height: int
    focal: float
    cx: float
    cy: float

    @staticmethod
    def for_frame(width: int, height: int, focal: float | None = None) -> "Camera":
        """Camera of a W x H frame, ``focal`` in pixels (default ``max(W, H)``), principal point at the centre.

        Example:
            >>> Camera.for_frame(640, 480, focal=800.0).focal
            800.0
            >>> Camera.for_frame(0, 480)
            Traceback (most recent call last):
            ...
            facelight_torch.errors.InputError: frame size must be positive, got 0x480
        """
        if width < 1 or height < 1:
            raise InputError(f"frame size must be positive, got {width}x{height}")
        f = float(max(width, height)) if focal is None else float(focal)
        if not math.isfinite(f) or f <= 0:
            raise InputError(f"focal length must be a positive number of pixels, got {focal!r}")
        return Camera(int(width), int(height), f, width / 2.0, height / 2.0)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) OpenCV intrinsic matrix (for OpenCV's y-down, z-forward camera, see ``tracking.CV_FLIP``).

        Example:
            >>> Camera.for_frame(4, 2).K
            array([[4., 0., 2.],
                   [0., 4., 1.],
                   [0., 0., 1.]])
        """
        return np.array([[self.focal, 0, self.cx], [0, self.focal, self.cy], [0, 0, 1.0]])

    def project(self, points: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) (z < 0 in front) -> pixel coordinates (..., 2) (example: the class
        docstring); :class:`~facelight_torch.errors.InputError` unless the last axis is 3."""
        p = np.asarray(points, np.float64)
        if p.ndim < 1 or p.shape[-1] != 3:
            raise InputError(f"points must be camera-frame (..., 3), got shape {p.shape}")
        zf = -p[..., 2]
        return np.stack([self.cx + self.focal * p[..., 0] / zf, self.cy - self.focal * p[..., 1] / zf], axis=-1)

    def ray(self, pixels: np.ndarray) -> np.ndarray:
        """Unit ray directions (..., 3) in the camera frame through pixel coordinates (..., 2) (example: the class
        docstring); :class:`~facelight_torch.errors.InputError` unless the last axis is 2."""
        px = np.asarray(pixels, np.float64)
        if px.ndim < 1 or px.shape[-1] != 2:
            raise InputError(f"pixels must be (..., 2), got shape {px.shape}")
        d = np.stack([(px[..., 0] - self.cx) / self.focal, -(px[..., 1] - self.cy) / self.focal,
                      -np.ones(px.shape[:-1])], axis=-1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def pyrender_camera(self, znear: float, zfar: float) -> "pyrender.IntrinsicsCamera":
        """The same camera as a ``pyrender.IntrinsicsCamera`` (OpenGL window coordinates share the pixel origin;
        no example: it imports pyrender, tested in ``tests/test_conventions.py``)."""
        import pyrender

        return pyrender.IntrinsicsCamera(self.focal, self.focal, self.cx, self.cy, znear=znear, zfar=zfar)


def rotation_from_euler(yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """Head -> camera rotation (3, 3) ``Rz(roll) @ Ry(yaw) @ Rx(pitch)`` from angles in degrees.

    Example:
        >>> np.round(rotation_from_euler(90, 0) @ [0.0, 0.0, 1.0], 6)     # the face's +z turns to image right
        array([1., 0., 0.])
    """
    y, p, r = (math.radians(float(a)) for a in (yaw, pitch, roll))
    Ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    Rz = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def euler_angles(rotation: np.ndarray) -> np.ndarray:
    """(yaw, pitch, roll) in degrees, shape (3,), of a head -> camera rotation (3, 3); inverse of
    :func:`rotation_from_euler` for |yaw| < 90.

    Example:
        >>> euler_angles(rotation_from_euler(20.0, -10.0, 5.0)).round(6)
        array([ 20., -10.,   5.])
    """
    R = np.asarray(rotation, np.float64)
    if R.shape != (3, 3):
        raise InputError(f"rotation must be (3, 3), got shape {R.shape}")
    # R = Rz Ry Rx: R[2] = (-sin y, cos y sin p, cos y cos p); R[1, 0] / R[0, 0] = tan r
    yaw = math.asin(float(np.clip(-R[2, 0], -1.0, 1.0)))
    pitch = math.atan2(R[2, 1], R[2, 2])
    roll = math.atan2(R[1, 0], R[0, 0])
    return np.degrees([yaw, pitch, roll])


def rotation_angle_deg(rotation: np.ndarray) -> float:
    """The angle in degrees of a rotation (3, 3) about its axis, in [0, 180]; for the angle between two poses
    pass ``R @ R0.T``.

    Example:
        >>> round(rotation_angle_deg(rotation_from_euler(30.0, 0.0)), 6)
        30.0
    """
    return math.degrees(math.acos(float(np.clip((np.trace(rotation) - 1) / 2, -1, 1))))


def view_angle_deg(rotation: np.ndarray) -> np.ndarray:
    """The viewing angle in degrees, in [0, 180], of head poses (..., 3, 3) -> (...,): the angle between the
    head frame's z axis (out of the face) and the camera's z axis (toward the camera), ``arccos(R[2, 2])``.
    0 for a frontal face (R = I), whatever its roll; a yaw or pitch alone reads as itself.

    Example:
        >>> float(np.round(view_angle_deg(rotation_from_euler(20.0, 0.0, 30.0)), 6))
        20.0
    """
    R = np.asarray(rotation, np.float64)
    if R.shape[-2:] != (3, 3):
        raise InputError(f"rotation must be (..., 3, 3), got shape {R.shape}")
    return np.degrees(np.arccos(np.clip(R[..., 2, 2], -1.0, 1.0)))


def directional_light_pose(direction: "np.ndarray | list[float]") -> np.ndarray:
    """(4, 4) pose of a pyrender/OpenGL directional light node that lights from ``direction`` (3,): such a light
    shines along its node's -z axis, so the node's z axis is the unit direction toward the light.

    Example:
        >>> P = directional_light_pose([0.0, 0.0, 2.0])             # from the camera
        >>> P[:3, 2].tolist(), bool(np.allclose(P[:3, :3] @ P[:3, :3].T, np.eye(3)))
        ([0.0, 0.0, 1.0], True)
    """
    z = np.asarray(direction, np.float64)
    if z.shape != (3,) or not np.all(np.isfinite(z)) or not np.linalg.norm(z) > 0:
        raise InputError(f"light direction must be a finite non-zero (3,) vector, got {z.tolist()}")
    z = z / np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-6 else np.array([1.0, 0.0, 0.0])
    P = np.eye(4)
    P[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    return P
