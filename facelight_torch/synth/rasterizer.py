"""pyrender (EGL) rasteriser of per-vertex colours for the synthetic renders."""
from __future__ import annotations

import os

import numpy as np

from facelight_torch.errors import FacelightError
from facelight_torch.camera import Camera

__all__ = ["Rasterizer"]


class Rasterizer:
    """pyrender (EGL) rasteriser of per-vertex colours: no lighting, no gamma, 4x MSAA.

    Args:
        width, height: image size.

    Example:
        >>> from facelight_torch.camera import Camera
        >>> cam = Camera.for_frame(168, 192, 400.0)
        >>> verts = np.array([[-20.0, -20.0, -500.0], [20.0, -20.0, -500.0], [0.0, 20.0, -500.0]])
        >>> r = Rasterizer(168, 192)
        >>> rgb, alpha = r.render(cam, verts, np.array([[0, 1, 2]]), np.ones((3, 3)))   # premultiplied, coverage
        >>> rgb.shape, alpha.shape, float(alpha.max())
        ((192, 168, 3), (192, 168), 1.0)
        >>> r.close()
    """

    def __init__(self, width: int, height: int) -> None:
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        try:
            import pyrender
        except Exception as e:  # pragma: no cover - depends on the system's OpenGL
            raise FacelightError(f"cannot import pyrender with PYOPENGL_PLATFORM={os.environ['PYOPENGL_PLATFORM']}: {e}") from None
        self._pr = pyrender
        self.width, self.height = int(width), int(height)
        try:
            self._r = pyrender.OffscreenRenderer(self.width, self.height)
        except Exception as e:  # pragma: no cover
            raise FacelightError(f"cannot create an offscreen EGL renderer ({e}); headless Mesa (libegl1-mesa) is needed") from None
        self._scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
        self._cam_node = None
        self._cam_key: tuple | None = None

    def close(self) -> None:
        """Release the GL context."""
        if self._r is not None:
            # not pyrender's delete(): it terminates the process-wide EGL display under every other renderer
            from facelight_torch.render.compositor import release_offscreen

            release_offscreen(self._r)
            self._r = None

    def __enter__(self) -> "Rasterizer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _set_camera(self, cam: Camera, znear: float, zfar: float) -> None:
        key = (cam.focal, cam.cx, cam.cy, znear, zfar)
        if key == self._cam_key:
            return
        if self._cam_node is not None:
            self._scene.remove_node(self._cam_node)
        c = cam.pyrender_camera(znear, zfar)
        self._cam_node = self._scene.add(c, pose=np.eye(4))
        self._cam_key = key

    def render(self, cam: Camera, vertices: np.ndarray, faces: np.ndarray,
               colours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rasterise camera-frame ``vertices`` (V, 3) with ``faces`` (F, 3) and colours (V, 3) in [0, 1].

        Returns:
            ``rgb`` (H, W, 3) float32 premultiplied by coverage, ``alpha`` (H, W) float32 coverage in [0, 1].
        """
        if self._r is None:
            raise RuntimeError("Rasterizer is closed")
        if (cam.width, cam.height) != (self.width, self.height):
            raise ValueError(f"camera is {cam.width}x{cam.height}, renderer {self.width}x{self.height}")
        v = np.asarray(vertices, np.float32)
        zmin = float(-v[:, 2].max())
        zmax = float(-v[:, 2].min())
        if zmin <= 0:
            raise ValueError("the mesh must lie in front of the camera (z < 0)")
        self._set_camera(cam, max(zmin * 0.5, 1e-3), zmax * 2.0)
        col = np.empty((len(v), 4), np.float32)
        col[:, :3] = np.clip(colours, 0.0, 1.0)
        col[:, 3] = 1.0
        prim = self._pr.Primitive(positions=v, indices=np.asarray(faces, np.int32), color_0=col, mode=4)
        node = self._scene.add(self._pr.Mesh([prim]))
        try:
            flags = self._pr.RenderFlags.FLAT | self._pr.RenderFlags.RGBA
            c, _ = self._r.render(self._scene, flags=flags)
        finally:
            self._scene.remove_node(node)
        c = c.astype(np.float32) / 255.0
        return c[..., :3], c[..., 3]

