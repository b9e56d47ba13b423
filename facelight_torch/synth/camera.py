"""Camera geometry of the synthetic renders: the pinhole camera (OpenGL frame, pixel y down) and the head rotation.

Pixel coordinates: x to the right, y down, (0, 0) is the top-left corner of the top-left pixel (as FaceMesh).
Camera frame: x = image right, y = up, z = toward the camera.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["rotation_matrix", "PinholeCamera"]


def rotation_matrix(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Head -> camera rotation ``Rz(roll) @ Ry(yaw) @ Rx(pitch)`` (3, 3); yaw about the camera's y (up) axis."""
    y, p, r = np.deg2rad([yaw_deg, pitch_deg, roll_deg])
    Ry = np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])
    Rx = np.array([[1, 0, 0], [0, math.cos(p), -math.sin(p)], [0, math.sin(p), math.cos(p)]])
    Rz = np.array([[math.cos(r), -math.sin(r), 0], [math.sin(r), math.cos(r), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


@dataclass
class PinholeCamera:
    """A pinhole camera at the origin looking down -z (OpenGL), pixel coordinates with y down.

    ``u = cx + fx * X / -Z``, ``v = cy - fy * Y / -Z``; (0, 0) is the top-left image corner.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @staticmethod
    def centred(width: int, height: int, focal: float) -> "PinholeCamera":
        """Principal point at the image centre."""
        return PinholeCamera(width, height, focal, focal, width / 2.0, height / 2.0)

    def project(self, points: np.ndarray) -> np.ndarray:
        """(..., 3) camera-frame points -> (..., 2) pixel coordinates."""
        p = np.asarray(points, np.float64)
        z = -p[..., 2]
        return np.stack([self.cx + self.fx * p[..., 0] / z, self.cy - self.fy * p[..., 1] / z], axis=-1)

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """Unit ray directions (..., 3) through pixel coordinates (..., 2)."""
        uv = np.asarray(uv, np.float64)
        d = np.stack([(uv[..., 0] - self.cx) / self.fx, -(uv[..., 1] - self.cy) / self.fy, -np.ones(uv.shape[:-1])], -1)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

