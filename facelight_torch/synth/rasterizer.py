"""Rasteriser of per-vertex colours for the synthetic renders (raw OpenGL in an EGL context, 4x MSAA)."""
from __future__ import annotations

import os

import numpy as np

from facelight_torch.errors import FacelightError
from facelight_torch.camera import Camera

__all__ = ["Rasterizer"]

_VERTEX_SHADER = """#version 330 core
layout(location = 0) in vec3 position;
layout(location = 1) in vec4 colour_in;
uniform mat4 P;
out vec4 colour;
void main() {
    gl_Position = P * vec4(position, 1.0);
    colour = colour_in;
}
"""


class Rasterizer:
    """Rasteriser of per-vertex colours: no lighting, no gamma, 4x MSAA; the picture of pyrender's
    ``OffscreenRenderer`` with ``RenderFlags.FLAT | RGBA`` and a default material (back faces culled, depth
    ``LESS``, clear to 0), which it used to be, drawn with raw OpenGL
    (:class:`~facelight_torch.render.prt_gl.EGLContext`, :class:`~facelight_torch.render.prt_gl.Framebuffer`):
    one persistent vertex buffer re-filled per image instead of a new pyrender mesh, scene traversal and
    pyrender's generic shader per image. ``tests/test_synth_modules.py`` checks the pictures equal pyrender's.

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
        from facelight_torch.render.prt_gl import COLOUR_FRAGMENT_SHADER, EGLContext, Framebuffer, link_program

        self.width, self.height = int(width), int(height)
        try:
            self._ctx = EGLContext()
        except Exception as e:  # pragma: no cover - depends on the system's OpenGL
            raise FacelightError(f"cannot create an offscreen EGL context ({e}); headless Mesa (libegl1-mesa) is "
                                 "needed") from None
        from OpenGL import GL

        self._prog = link_program(_VERTEX_SHADER, COLOUR_FRAGMENT_SHADER)
        self._loc_p = GL.glGetUniformLocation(self._prog, "P")
        self._fb = Framebuffer(self.width, self.height, samples=4)
        self._vao = int(GL.glGenVertexArrays(1))
        GL.glBindVertexArray(self._vao)
        self._vbo, self._ebo = (int(b) for b in GL.glGenBuffers(2))
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, self._vbo)
        GL.glEnableVertexAttribArray(0)
        GL.glVertexAttribPointer(0, 3, GL.GL_FLOAT, GL.GL_FALSE, 28, GL.ctypes.c_void_p(0))
        GL.glEnableVertexAttribArray(1)
        GL.glVertexAttribPointer(1, 4, GL.GL_FLOAT, GL.GL_FALSE, 28, GL.ctypes.c_void_p(12))
        GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, self._ebo)
        GL.glBindVertexArray(0)
        self._faces: np.ndarray | None = None  # the index buffer's content
        self._data = np.zeros((0, 7), np.float32)

    def close(self) -> None:
        """Release the GL objects and the context (not the process-wide EGL display)."""
        if self._ctx is not None:
            from OpenGL import GL

            self._ctx.make_current()
            GL.glDeleteVertexArrays(1, np.array([self._vao], np.uint32))
            GL.glDeleteBuffers(2, np.array([self._vbo, self._ebo], np.uint32))
            GL.glDeleteProgram(self._prog)
            self._fb.delete()
            self._ctx.release()
            self._ctx = None

    def __enter__(self) -> "Rasterizer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def render(self, cam: Camera, vertices: np.ndarray, faces: np.ndarray,
               colours: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rasterise camera-frame ``vertices`` (V, 3) with ``faces`` (F, 3) and colours (V, 3) in [0, 1].

        Returns:
            ``rgb`` (H, W, 3) float32 premultiplied by coverage, ``alpha`` (H, W) float32 coverage in [0, 1].
        """
        if self._ctx is None:
            raise RuntimeError("Rasterizer is closed")
        if (cam.width, cam.height) != (self.width, self.height):
            raise ValueError(f"camera is {cam.width}x{cam.height}, renderer {self.width}x{self.height}")
        from OpenGL import GL

        from facelight_torch.render.prt_gl import projection_matrix

        v = np.asarray(vertices, np.float32)
        zmin = float(-v[:, 2].max())
        zmax = float(-v[:, 2].min())
        if zmin <= 0:
            raise ValueError("the mesh must lie in front of the camera (z < 0)")
        P = projection_matrix(cam.focal, cam.focal, cam.cx, cam.cy, self.width, self.height,
                              max(zmin * 0.5, 1e-3), zmax * 2.0)
        if self._data.shape[0] != len(v):
            self._data = np.zeros((len(v), 7), np.float32)
        self._data[:, :3] = v
        self._data[:, 3:6] = np.clip(colours, 0.0, 1.0)
        self._data[:, 6] = 1.0
        f = np.asarray(faces)
        self._ctx.make_current()
        GL.glBindVertexArray(self._vao)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, self._vbo)
        GL.glBufferData(GL.GL_ARRAY_BUFFER, self._data.nbytes, self._data, GL.GL_STREAM_DRAW)
        if self._faces is None or self._faces.shape != f.shape or not np.array_equal(self._faces, f):
            self._faces = f.copy()
            idx = np.ascontiguousarray(f.astype(np.uint32).reshape(-1))
            GL.glBufferData(GL.GL_ELEMENT_ARRAY_BUFFER, idx.nbytes, idx, GL.GL_STATIC_DRAW)
        self._fb.begin(self.width, self.height)
        GL.glEnable(GL.GL_DEPTH_TEST)
        GL.glDepthMask(GL.GL_TRUE)
        GL.glDepthFunc(GL.GL_LESS)
        GL.glDisable(GL.GL_BLEND)
        GL.glEnable(GL.GL_MULTISAMPLE)
        GL.glEnable(GL.GL_CULL_FACE)
        GL.glCullFace(GL.GL_BACK)
        GL.glUseProgram(self._prog)
        GL.glUniformMatrix4fv(self._loc_p, 1, GL.GL_TRUE, P.astype(np.float32))
        GL.glDrawElements(GL.GL_TRIANGLES, int(f.size), GL.GL_UNSIGNED_INT, None)
        GL.glUseProgram(0)
        GL.glBindVertexArray(0)
        c = self._fb.read(self.width, self.height).astype(np.float32) / 255.0
        return c[..., :3], c[..., 3]
