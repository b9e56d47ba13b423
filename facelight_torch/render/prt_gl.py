"""Raw OpenGL pieces of the compositor: PRT as static vertex attributes, the light as a shader uniform.

The compositor used to refresh every vertex colour per frame (``albedo * T . E`` in numpy, ``glBufferSubData``)
and to draw through pyrender's scene traversal, whose generic vertex shader inverts a 4 x 4 matrix per vertex.
Measured (``python -m facelight_torch.render.compositor --bench``, 640 x 480 cap, llvmpipe, 2 shared cores,
under load): 9.5 ms per frame, of which two draws 2.8 ms each. Here the transfer ``T`` (V, K) is uploaded once
as vertex attributes (``ceil(K / 3)`` ``vec3`` per vertex), next to the position and albedo, and per frame only
two uniforms change: the model-view-projection matrix and the head-frame light, packed as ``ceil(K / 3)``
``mat3`` (row c of block i = ``E[c, 3 i : 3 i + 3]``). The vertex shader evaluates exactly what
:func:`facelight_torch.render.compositor.shade_vertices` does (``clamp(albedo * T . E, 0, 1) ** (1 / gamma)``)
per vertex, and the colour is interpolated (Gouraud), as pyrender's flat shader did with the vertex colours.

The EGL context is :class:`EGLContext`: the one pyrender's ``OffscreenRenderer`` creates (same display,
config, OpenGL 4.1 core), made without importing pyrender; drawing, the multisampled framebuffer and the
region-of-interest read-back are here.

Example:
    >>> ctx = EGLContext()                                                       # a GL context (EGL)
    >>> prog = link_program(PRT_VERTEX_SHADER.replace("NT", "3"), COLOUR_FRAGMENT_SHADER)
    >>> fb = Framebuffer(64, 64, samples=4)
    >>> prog > 0
    True
    >>> ctx.release()
"""
from __future__ import annotations

import ctypes
import math
from dataclasses import dataclass

import numpy as np

from facelight_torch.errors import FacelightError, InputError

__all__ = ["GLError", "PRT_VERTEX_SHADER", "COLOUR_FRAGMENT_SHADER", "DEPTH_VERTEX_SHADER", "DEPTH_FRAGMENT_SHADER", "link_program", "Framebuffer", "MeshBuffers",
           "ClusteredMesh", "SphereSet", "SeparatingPlanes", "spatial_clusters", "pack_light", "projection_matrix", "blocks_of",
           "EGLContext", "pixel_box", "box_projection", "begin_draw", "vertex_cache_order",
           "uniform_matrix"]


class GLError(FacelightError, RuntimeError):
    """A shader that does not compile or link, or an incomplete framebuffer."""


PRT_VERTEX_SHADER = """#version 330 core
layout(location = 0) in vec3 position;
layout(location = 1) in vec3 albedo;
layout(location = 2) in vec3 transfer[NT];
uniform mat4 mvp;
uniform mat3 light[NT];
uniform float inv_gamma;
out vec4 colour;
void main() {
    gl_Position = mvp * vec4(position, 1.0);
    vec3 e = vec3(0.0);
    for (int i = 0; i < NT; ++i) e += light[i] * transfer[i];
    vec3 c = clamp(albedo * e, 0.0, 1.0);
    if (inv_gamma != 1.0) c = pow(c, vec3(inv_gamma));
    colour = vec4(c, 1.0);
}
"""

DEPTH_VERTEX_SHADER = """#version 330 core
layout(location = 0) in vec3 position;
uniform mat4 mvp;
void main() { gl_Position = mvp * vec4(position, 1.0); }
"""

DEPTH_FRAGMENT_SHADER = """#version 330 core
void main() { }
"""

COLOUR_FRAGMENT_SHADER = """#version 330 core
in vec4 colour;
out vec4 frag_colour;
void main() { frag_colour = colour; }
"""


def blocks_of(K: int) -> int:
    """Number of ``vec3`` blocks that hold K SH coefficients: ``ceil(K / 3)``."""
    return max(1, int(math.ceil(int(K) / 3)))


def pack_light(sh_head: np.ndarray, K: int, out: np.ndarray | None = None) -> np.ndarray:
    """(3, K') head-frame light -> (NT, 3, 3) float32 row-major ``mat3`` blocks for the ``light`` uniform.

    Block i, row c = ``sh_head[c, 3 i : 3 i + 3]`` (zero-padded beyond K), so ``light[i] * transfer[i]`` summed
    over i is ``T . E_c`` per channel c.

    Example:
        >>> pack_light(np.arange(27.).reshape(3, 9), 9)[1, 2]       # channel B, coefficients 3..5
        array([21., 22., 23.], dtype=float32)
    """
    e = np.asarray(sh_head)
    if e.ndim != 2 or e.shape[0] != 3 or e.shape[1] < K:
        raise InputError(f"head-frame light must be (3, >= {K}), got {e.shape}")
    nt = blocks_of(K)
    if out is None:
        out = np.zeros((nt, 3, 3), np.float32)
    flat = out.reshape(nt, 3, 3)
    pad = np.zeros((3, 3 * nt), np.float32)
    pad[:, :K] = e[:, :K]
    flat[:] = pad.reshape(3, nt, 3).transpose(1, 0, 2)
    return out


def projection_matrix(fx: float, fy: float, cx: float, cy: float, width: int, height: int, znear: float,
                      zfar: float) -> np.ndarray:
    """OpenGL projection (4, 4) of a pinhole camera with pixel intrinsics, for a viewport of width x height.

    The matrix of ``pyrender.IntrinsicsCamera.get_projection_matrix`` (pyrender's principal point convention;
    ``tests/test_compositor.py`` checks them equal), so an image rendered here matches one rendered by pyrender
    with the same intrinsics.

    Example:
        >>> projection_matrix(100, 100, 32, 32, 64, 64, 1.0, 10.0)[[0, 1, 3], [0, 1, 2]].tolist()
        [3.125, 3.125, -1.0]
    """
    w, h, n, f = float(width), float(height), float(znear), float(zfar)
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * fx / w
    P[1, 1] = 2.0 * fy / h
    P[0, 2] = 1.0 - 2.0 * cx / w
    P[1, 2] = 2.0 * cy / h - 1.0
    P[3, 2] = -1.0
    P[2, 2] = (f + n) / (n - f)
    P[2, 3] = (2 * f * n) / (n - f)
    return P


class EGLContext:
    """A headless OpenGL 4.1 core context (EGL, first EGL device: llvmpipe here), made current on creation.

    The context pyrender's ``OffscreenRenderer`` creates (same display, config and attributes), without
    importing pyrender (and trimesh, scipy, PIL, networkx with it: ~0.8 s and ~25 MB of the video loop's
    start-up). Drawing goes to :class:`Framebuffer` objects, so there is no surface. :meth:`release` destroys the
    context but never calls ``eglTerminate``: the display is shared by every renderer of the process (see
    :func:`facelight_torch.render.compositor.release_offscreen`).

    Example:
        >>> ctx = EGLContext(); ctx.make_current(); ctx.release()
    """

    def __init__(self) -> None:
        import os

        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        import OpenGL.platform

        plugin = OpenGL.platform.PlatformPlugin.by_name("egl")  # as pyrender does: EGL's GL entry points
        if plugin is None:
            raise GLError("PyOpenGL has no EGL platform plugin")
        if not plugin.loaded:
            cls = plugin.load()
            plugin.loaded = True
            cls().install(vars(OpenGL.platform))
        from OpenGL import EGL, arrays

        display = None
        query = _egl_proc("eglQueryDevicesEXT", EGL.EGLBoolean)
        platform_display = _egl_proc("eglGetPlatformDisplayEXT", EGL.EGLDisplay)
        if query is not None and platform_display is not None:
            from OpenGL._opaque import opaque_pointer_cls

            device_t = opaque_pointer_cls("EGLDeviceEXT")
            n = EGL.EGLint()
            if query(0, None, ctypes.pointer(n)) and n.value > 0:
                devices = (device_t * n.value)()
                if query(n.value, devices, ctypes.pointer(n)) and n.value > 0:
                    display = platform_display(0x313F, devices[0], None)  # EGL_PLATFORM_DEVICE_EXT
        if display is None:
            display = EGL.eglGetDisplay(EGL.EGL_DEFAULT_DISPLAY)
        major, minor = ctypes.c_long(), ctypes.c_long()
        if not EGL.eglInitialize(display, major, minor):
            raise GLError("eglInitialize failed (no EGL device: set PYOPENGL_PLATFORM=egl, install Mesa's EGL)")
        config_attributes = arrays.GLintArray.asArray([
            EGL.EGL_SURFACE_TYPE, EGL.EGL_PBUFFER_BIT, EGL.EGL_BLUE_SIZE, 8, EGL.EGL_RED_SIZE, 8,
            EGL.EGL_GREEN_SIZE, 8, EGL.EGL_DEPTH_SIZE, 24, EGL.EGL_COLOR_BUFFER_TYPE, EGL.EGL_RGB_BUFFER,
            EGL.EGL_RENDERABLE_TYPE, EGL.EGL_OPENGL_BIT, EGL.EGL_CONFORMANT, EGL.EGL_OPENGL_BIT, EGL.EGL_NONE])
        context_attributes = arrays.GLintArray.asArray([
            EGL.EGL_CONTEXT_MAJOR_VERSION, 4, EGL.EGL_CONTEXT_MINOR_VERSION, 1,
            EGL.EGL_CONTEXT_OPENGL_PROFILE_MASK, EGL.EGL_CONTEXT_OPENGL_CORE_PROFILE_BIT, EGL.EGL_NONE])
        configs = (EGL.EGLConfig * 1)()
        num = ctypes.c_long()
        if not (EGL.eglChooseConfig(display, config_attributes, configs, 1, num) and num.value > 0):
            raise GLError("eglChooseConfig found no RGB8 / depth-24 OpenGL config")
        if not EGL.eglBindAPI(EGL.EGL_OPENGL_API):
            raise GLError("eglBindAPI(EGL_OPENGL_API) failed")
        ctx = EGL.eglCreateContext(display, configs[0], EGL.EGL_NO_CONTEXT, context_attributes)
        if not ctx:
            raise GLError("eglCreateContext failed (OpenGL 4.1 core)")
        self._display, self._context = display, ctx
        self.make_current()

    def make_current(self) -> None:
        """Make this context current on the calling thread."""
        from OpenGL import EGL

        if self._context is None:
            raise GLError("the EGL context was released")
        if not EGL.eglMakeCurrent(self._display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, self._context):
            raise GLError("eglMakeCurrent failed")

    def release(self) -> None:
        """Destroy the context (not the display). Idempotent."""
        if self._context is None:
            return
        from OpenGL import EGL

        EGL.eglMakeCurrent(self._display, EGL.EGL_NO_SURFACE, EGL.EGL_NO_SURFACE, EGL.EGL_NO_CONTEXT)
        EGL.eglDestroyContext(self._display, self._context)
        self._context = None


def _egl_proc(name: str, restype):
    """An EGL extension function by name (ctypes), or None."""
    from OpenGL import EGL

    address = EGL.eglGetProcAddress(name)
    if not address:
        return None
    return ctypes.CFUNCTYPE(restype)(address)


def pixel_box(corners: np.ndarray, focal: float, width: int, height: int, margin: int
              ) -> tuple[int, int, int, int]:
    """Pixel box (r0, r1, c0, c1) around the projections of camera-frame points, widened by ``margin`` pixels
    and clipped to the width x height frame (principal point at the frame's centre).

    Args:
        corners: (n, 3) camera-frame points in mm, all in front of the camera (z < 0).
        focal: focal length in pixels.
        width, height: frame size in pixels.
        margin: pixels added on every side before clipping.

    Returns:
        rows r0:r1, columns c0:c1 (may be empty, r1 <= r0 or c1 <= c0, when the points are off-screen).

    Example:
        >>> pixel_box(np.array([[0.0, 0.0, -100.0], [10.0, 10.0, -100.0]]), 100.0, 64, 48, 1)
        (13, 25, 31, 43)
    """
    iz = focal / -corners[:, 2]
    u = width / 2.0 + corners[:, 0] * iz
    v = height / 2.0 - corners[:, 1] * iz
    c0, c1 = int(max(np.floor(u.min()) - margin, 0)), int(min(np.ceil(u.max()) + margin, width))
    r0, r1 = int(max(np.floor(v.min()) - margin, 0)), int(min(np.ceil(v.max()) + margin, height))
    return r0, r1, c0, c1


def box_projection(focal: float, width: int, height: int, box: tuple[int, int, int, int], sx: float, sy: float,
                   rw: int, rh: int, znear: float, zfar: float) -> np.ndarray:
    """OpenGL projection (4, 4) float64 that maps the frame box (r0, r1, c0, c1) of a width x height frame
    (focal length in pixels, principal point at the centre) onto an rw x rh viewport, scaled by (sx, sy)."""
    r0, _, c0, _ = box
    return projection_matrix(focal * sx, focal * sy, (width / 2.0 - c0) * sx, (height / 2.0 - r0) * sy, rw, rh,
                             znear, zfar)


_RAW_UNIFORMS: dict = {}


def uniform_matrix(loc: int, m: np.ndarray) -> None:
    """``glUniformMatrix{3,4}fv(loc, n, GL_TRUE, m)`` for a row-major float32 matrix (k, k) or stack (n, k, k),
    k = 3 or 4, called through ctypes straight from the GL library PyOpenGL loaded (PyOpenGL's array conversion
    and error check cost 4.8 against 1.7 us per call hot, and about 30-60 us in the video loop, where its code is
    cold). Needs a current GL context and the program in use.

    Example:
        >>> ctx = EGLContext()
        >>> prog = link_program(PRT_VERTEX_SHADER.replace("NT", "3"), COLOUR_FRAGMENT_SHADER)
        >>> from facelight_torch.render import gl as GL
        >>> GL.glUseProgram(prog)
        >>> loc = GL.glGetUniformLocation(prog, "mvp")
        >>> uniform_matrix(loc, np.arange(16, dtype=np.float32).reshape(4, 4))
        >>> out = np.zeros(16, np.float32); GL.glGetUniformfv(prog, loc, out)
        >>> out.reshape(4, 4).T[1].tolist()                                      # row 1 of the matrix
        [4.0, 5.0, 6.0, 7.0]
        >>> ctx.release()
    """
    a = np.ascontiguousarray(m, np.float32)
    k = a.shape[-1]
    if k not in (3, 4) or a.ndim not in (2, 3) or a.shape[-2] != k:
        raise InputError(f"uniform matrix must be (k, k) or (n, k, k) with k = 3 or 4, got {a.shape}")
    fn = _RAW_UNIFORMS.get(k)
    if fn is None:
        import OpenGL.platform

        proto = ctypes.CFUNCTYPE(None, ctypes.c_int, ctypes.c_int, ctypes.c_ubyte, ctypes.c_void_p)
        fn = _RAW_UNIFORMS[k] = proto((f"glUniformMatrix{k}fv", OpenGL.platform.PLATFORM.GL))
    fn(int(loc), a.size // (k * k), 1, a.ctypes.data)


def begin_draw(fb: "Framebuffer", w: int, h: int, program: int, loc: dict, mvp: np.ndarray, light: np.ndarray,
               gamma: float | None) -> None:
    """Start an opaque, depth-tested draw of a PRT program into the top-left w x h box of ``fb``.

    Binds and clears the box (:meth:`Framebuffer.begin`), sets the state both layers (object and shadow) draw
    with (depth test ``GL_LESS`` with depth writes, no blending), and sets the program's common uniforms:
    ``mvp`` (4, 4) float32, ``light`` (NT, 3, 3) float32 (:func:`pack_light`) and ``inv_gamma`` (1 for
    ``gamma`` None). ``loc`` maps those uniform names to their locations. Needs a current GL context.
    """
    from facelight_torch.render import gl as GL

    fb.begin(w, h)
    GL.glEnable(GL.GL_DEPTH_TEST)
    GL.glDepthMask(GL.GL_TRUE)
    GL.glDepthFunc(GL.GL_LESS)
    GL.glDisable(GL.GL_BLEND)
    GL.glUseProgram(program)
    uniform_matrix(loc["mvp"], mvp)
    uniform_matrix(loc["light"], light)
    GL.glUniform1f(loc["inv_gamma"], 1.0 if gamma is None else 1.0 / float(gamma))


def _compile(kind: int, src: str) -> int:
    from facelight_torch.render import gl as GL

    sh = GL.glCreateShader(kind)
    GL.glShaderSource(sh, src)
    GL.glCompileShader(sh)
    if not GL.glGetShaderiv(sh, GL.GL_COMPILE_STATUS):
        log = GL.glGetShaderInfoLog(sh)
        GL.glDeleteShader(sh)
        raise GLError(f"shader does not compile: {log.decode(errors='replace') if isinstance(log, bytes) else log}")
    return sh


def link_program(vertex_src: str, fragment_src: str) -> int:
    """Compile and link a GLSL program (in the current context); returns its id. Raises :class:`GLError`."""
    from facelight_torch.render import gl as GL

    vs = _compile(GL.GL_VERTEX_SHADER, vertex_src)
    fs = _compile(GL.GL_FRAGMENT_SHADER, fragment_src)
    prog = GL.glCreateProgram()
    GL.glAttachShader(prog, vs)
    GL.glAttachShader(prog, fs)
    GL.glLinkProgram(prog)
    GL.glDeleteShader(vs)
    GL.glDeleteShader(fs)
    if not GL.glGetProgramiv(prog, GL.GL_LINK_STATUS):
        log = GL.glGetProgramInfoLog(prog)
        GL.glDeleteProgram(prog)
        raise GLError(f"program does not link: {log.decode(errors='replace') if isinstance(log, bytes) else log}")
    return int(prog)


class Framebuffer:
    """An offscreen framebuffer: RGBA8 colour + 24-bit depth renderbuffers, optionally multisampled, with a
    single-sampled resolve target, and a reused read-back buffer.

    Args:
        width, height: size in pixels.
        samples: MSAA samples (0 or 1: none). pyrender's offscreen framebuffer uses 4.
    """

    def __init__(self, width: int, height: int, samples: int = 4) -> None:
        from facelight_torch.render import gl as GL

        self.width, self.height, self.samples = int(width), int(height), int(samples)
        self._rbs = []
        self.fb = self._make(self.samples)
        self.resolve = self._make(0, depth=False) if self.samples > 1 else self.fb
        self._resolves = [self.resolve]  # resolve targets (more than one: a frame read while the next is drawn)
        self._buf = np.zeros(self.width * self.height * 4, np.uint8)
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, 0)

    def _make(self, samples: int, depth: bool = True) -> int:
        from facelight_torch.render import gl as GL

        fb = int(GL.glGenFramebuffers(1))
        GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, fb)
        for fmt, att in ((GL.GL_RGBA8, GL.GL_COLOR_ATTACHMENT0),) + (
                ((GL.GL_DEPTH_COMPONENT24, GL.GL_DEPTH_ATTACHMENT),) if depth else ()):
            rb = int(GL.glGenRenderbuffers(1))
            GL.glBindRenderbuffer(GL.GL_RENDERBUFFER, rb)
            if samples > 1:
                GL.glRenderbufferStorageMultisample(GL.GL_RENDERBUFFER, samples, fmt, self.width, self.height)
            else:
                GL.glRenderbufferStorage(GL.GL_RENDERBUFFER, fmt, self.width, self.height)
            GL.glFramebufferRenderbuffer(GL.GL_FRAMEBUFFER, att, GL.GL_RENDERBUFFER, rb)
            self._rbs.append(rb)
        status = GL.glCheckFramebufferStatus(GL.GL_FRAMEBUFFER)
        if status != GL.GL_FRAMEBUFFER_COMPLETE:
            raise GLError(f"framebuffer {self.width}x{self.height} (samples {samples}) incomplete: {status}")
        return fb

    def begin(self, w: int, h: int) -> None:
        """Bind for drawing into the top-left w x h box: viewport = that box (so that geometry outside it is
        rejected by clipping, before triangle setup: llvmpipe sets up and bins every triangle inside the
        viewport, scissored or not), clear it to (0, 0, 0, 0) and depth 1 (multisampled: the box, scissored;
        else the whole buffer, which llvmpipe clears without drawing)."""
        from facelight_torch.render import gl as GL

        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, self.fb)
        GL.glViewport(0, self.height - h, w, h)
        if self.samples > 1:  # the box only: clearing all samples of the whole buffer costs the rasteriser more
            GL.glEnable(GL.GL_SCISSOR_TEST)
            GL.glScissor(0, self.height - h, w, h)
        else:  # the whole buffer: a scissored clear is drawn as a quad (mesa), a whole one is llvmpipe's fast clear
            GL.glDisable(GL.GL_SCISSOR_TEST)
        GL.glClearColor(0.0, 0.0, 0.0, 0.0)
        GL.glClear(GL.GL_COLOR_BUFFER_BIT | GL.GL_DEPTH_BUFFER_BIT)

    def _target(self, i: int) -> int:
        """Resolve target i (made on first use; multisampled framebuffers only, else only 0)."""
        while len(self._resolves) <= i:
            if self.samples <= 1:
                raise InputError("a framebuffer without MSAA has one target (use a second framebuffer)")
            from facelight_torch.render import gl as GL

            self._resolves.append(self._make(0, depth=False))
            GL.glBindFramebuffer(GL.GL_FRAMEBUFFER, 0)
        return self._resolves[i]

    def resolve_box(self, w: int, h: int, target: int = 0) -> None:
        """Queue the resolve of the top-left w x h pixels (multisampled -> single-sampled into resolve target
        ``target``; nothing without MSAA) without waiting for it: :meth:`read` with ``resolved=True`` then only
        reads. With two targets, the next frame can be drawn while the previous one waits to be read."""
        from facelight_torch.render import gl as GL

        GL.glDisable(GL.GL_SCISSOR_TEST)
        dst = self._target(target)
        if dst != self.fb:
            y0 = self.height - h  # GL rows count from the bottom
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self.fb)
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, dst)
            GL.glBlitFramebuffer(0, y0, w, self.height, 0, y0, w, self.height, GL.GL_COLOR_BUFFER_BIT,
                                 GL.GL_NEAREST)
            GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, 0)
            GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, 0)

    def read(self, w: int, h: int, resolved: bool = False, target: int = 0, flip: bool = True) -> np.ndarray:
        """Resolve (unless ``resolved``: :meth:`resolve_box` was called after the draw) and read the top-left
        w x h pixels: (h, w, 4) uint8 RGBA, top row first (a view of a reused buffer, valid until the next
        read; ``flip=False``: the contiguous buffer itself, bottom row first, as GL stores it). Waits for the
        drawing to finish."""
        from facelight_torch.render import gl as GL

        if not resolved:
            self.resolve_box(w, h, target)
        y0 = self.height - h
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, self._target(target))
        buf = self._buf[: h * w * 4].reshape(h, w, 4)
        GL.glReadPixels(0, y0, w, h, GL.GL_RGBA, GL.GL_UNSIGNED_BYTE, array=buf)
        GL.glBindFramebuffer(GL.GL_READ_FRAMEBUFFER, 0)
        GL.glBindFramebuffer(GL.GL_DRAW_FRAMEBUFFER, 0)
        return buf[::-1] if flip else buf

    def delete(self) -> None:
        from facelight_torch.render import gl as GL

        fbs = {self.fb, *self._resolves}
        GL.glDeleteFramebuffers(len(fbs), np.array(sorted(fbs), np.uint32))
        GL.glDeleteRenderbuffers(len(self._rbs), np.array(self._rbs, np.uint32))
        self._rbs = []


def vertex_cache_order(vertices: np.ndarray, faces: np.ndarray, bands: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """A drawing order of a (roughly height-field, x-y spread) mesh for llvmpipe's vertex cache: the triangles in
    ``bands`` horizontal bands of their centroids' y, alternately left to right and right to left, and the
    vertices renumbered in the order the triangles first use them (unused ones dropped).

    llvmpipe's draw module shades a vertex again when its index has left its small direct-mapped cache of recent
    indices (256 entries; measured, see reports/history.md), so a mesh whose triangles and vertex numbers jump around
    shades each vertex about twice. The picture is the same (the same triangles; only equal-depth ties between
    overlapping triangles could go the other way).

    Args:
        vertices: (V, 3) positions (only x and y are used).
        faces: (F, 3) int triangle indices into ``vertices``.
        bands: number of bands.

    Returns:
        (used (V',) int64: the old index of each new vertex, new faces (F, 3) int32 into ``vertices[used]``).

    Example:
        >>> v = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [5, 5, 0]])
        >>> used, f = vertex_cache_order(v, np.array([[3, 2, 1], [0, 1, 2]]), bands=2)
        >>> used.tolist(), f.tolist()
        ([0, 1, 2, 3], [[0, 1, 2], [3, 2, 1]])
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64).reshape(-1, 3)
    if v.ndim != 2 or v.shape[1] < 2 or (f.size and (f.min() < 0 or f.max() >= len(v))):
        raise InputError(f"vertex_cache_order: need (V, 3) vertices and faces in 0..V-1, got {v.shape}, {f.shape}")
    if not len(f):
        return np.zeros(0, np.int64), np.zeros((0, 3), np.int32)
    c = v[f].mean(axis=1)
    y0, dy = c[:, 1].min(), float(np.ptp(c[:, 1])) + 1e-9
    band = np.minimum(((c[:, 1] - y0) / dy * bands).astype(np.int64), bands - 1)
    order = np.lexsort((np.where(band % 2 == 0, c[:, 0], -c[:, 0]), band))
    idx = f[order].reshape(-1)
    uniq, first = np.unique(idx, return_index=True)
    used = uniq[np.argsort(first, kind="stable")]
    new = np.empty(len(v), np.int64)
    new[used] = np.arange(len(used))
    return used, new[f[order]].astype(np.int32)


class MeshBuffers:
    """A vertex array: one interleaved float32 VBO of per-vertex attributes, uploaded once, and an index buffer.

    Args:
        attributes: list of (location, array (V, n) or (V, m, 3) for m consecutive ``vec3`` locations).
        faces: (F, 3) triangle indices.

    Example:
        >>> ctx = EGLContext()                                                    # a GL context (EGL)
        >>> V = 3
        >>> vertices, albedo = np.eye(3, dtype=np.float32), np.ones((V, 3), np.float32)
        >>> transfer, faces = np.zeros((V, 9), np.float32), np.array([[0, 1, 2]])
        >>> mb = MeshBuffers([(0, vertices), (1, albedo), (2, transfer.reshape(V, 3, 3))], faces)
        >>> fb = Framebuffer(64, 64); fb.begin(64, 64)                            # a target to draw into
        >>> mb.draw()
        >>> ctx.release()
    """

    def __init__(self, attributes: list[tuple[int, np.ndarray]], faces: np.ndarray) -> None:
        from facelight_torch.render import gl as GL

        cols, layout = [], []
        V = None
        off = 0
        for loc, a in attributes:
            a = np.asarray(a, np.float32)
            V = a.shape[0] if V is None else V
            if a.shape[0] != V:
                raise InputError(f"vertex attribute {loc} has {a.shape[0]} rows, the others {V}")
            blocks = a.reshape(V, -1, 3) if a.ndim == 3 else a.reshape(V, 1, -1)
            for j in range(blocks.shape[1]):
                layout.append((loc + j, blocks.shape[2], off))
                off += blocks.shape[2]
            cols.append(blocks.reshape(V, -1))
        data = np.ascontiguousarray(np.concatenate(cols, axis=1), np.float32)
        idx = np.ascontiguousarray(np.asarray(faces, np.uint32).reshape(-1))
        if idx.size and idx.max() >= V:
            raise InputError(f"face index {int(idx.max())} out of range for {V} vertices")
        self.count = int(idx.size)
        self.vao = int(GL.glGenVertexArrays(1))
        GL.glBindVertexArray(self.vao)
        self.vbo, self.ebo = (int(b) for b in GL.glGenBuffers(2))
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, self.vbo)
        GL.glBufferData(GL.GL_ARRAY_BUFFER, data.nbytes, data, GL.GL_STATIC_DRAW)
        stride = data.shape[1] * 4
        for loc, n, o in layout:
            GL.glEnableVertexAttribArray(loc)
            GL.glVertexAttribPointer(loc, n, GL.GL_FLOAT, GL.GL_FALSE, stride, ctypes.c_void_p(4 * o))
        GL.glBindBuffer(GL.GL_ELEMENT_ARRAY_BUFFER, self.ebo)
        GL.glBufferData(GL.GL_ELEMENT_ARRAY_BUFFER, idx.nbytes, idx, GL.GL_STATIC_DRAW)
        GL.glBindVertexArray(0)
        GL.glBindBuffer(GL.GL_ARRAY_BUFFER, 0)

    def draw(self) -> None:
        from facelight_torch.render import gl as GL

        GL.glBindVertexArray(self.vao)
        GL.glDrawElements(GL.GL_TRIANGLES, self.count, GL.GL_UNSIGNED_INT, None)
        GL.glBindVertexArray(0)

    def delete(self) -> None:
        from facelight_torch.render import gl as GL

        GL.glDeleteVertexArrays(1, np.array([self.vao], np.uint32))
        GL.glDeleteBuffers(2, np.array([self.vbo, self.ebo], np.uint32))


def spatial_clusters(points: np.ndarray, k: int) -> np.ndarray:
    """(N,) int labels 0..k-1 of ``points`` (N, 3) in k compact groups of (nearly) equal size: median splits
    along the longest side of the bounding box, recursively (a k-d tree; deterministic, no iterations).

    Replaces k-means++ (``scipy.cluster.vq.kmeans2``), whose seeding took about 1 s of the video loop's start-up
    for the 8016-triangle head proxy; any grouping gives the same pixels (a cluster is only skipped when none
    of its triangles can matter).

    Example:
        >>> p = np.array([[0., 0, 0], [1, 0, 0], [10, 0, 0], [11, 0, 0]])
        >>> spatial_clusters(p, 2).tolist()
        [0, 0, 1, 1]
    """
    p = np.asarray(points, np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"points must be (N, 3), got {p.shape}")
    k = int(k)
    if not 1 <= k <= max(len(p), 1):
        raise InputError(f"number of clusters must be in 1..{len(p)}, got {k}")
    label = np.zeros(len(p), np.int64)
    todo = [(np.arange(len(p)), k, 0)]
    while todo:
        idx, kk, first = todo.pop()
        if kk == 1:
            label[idx] = first
            continue
        q = p[idx]
        ax = int(np.argmax(q.max(0) - q.min(0)))
        order = idx[np.argsort(q[:, ax], kind="stable")]
        k1 = kk // 2
        n1 = int(round(len(idx) * k1 / kk))
        todo.append((order[:n1], k1, first))
        todo.append((order[n1:], kk - k1, first + k1))
    return label


@dataclass
class SphereSet:
    """Bounding spheres of parts of a mesh (head frame): ``centers`` (n, 3), ``radii`` (n,); ``labels`` (F,) int:
    the part (sphere) of each of the mesh's triangles (None if unknown)."""

    centers: np.ndarray
    radii: np.ndarray
    labels: np.ndarray | None = None

    @staticmethod
    def of(vertices: np.ndarray, faces: np.ndarray, clusters: int = 32) -> "SphereSet":
        """Spheres around :func:`spatial_clusters` of the triangles of a mesh, vertices (V, 3) and faces (F, 3) int
        (each sphere holds its triangles' vertices); at most ``clusters`` spheres."""
        v = np.asarray(vertices, np.float64)
        f = np.asarray(faces, np.int64)
        k = int(min(clusters, len(f)))
        label = spatial_clusters(v[f].mean(axis=1), k)
        cs, rs = [], []
        part = np.full(k, -1, np.int64)
        for i in range(k):
            tri = f[label == i]
            if len(tri) == 0:
                continue
            p = v[np.unique(tri)]
            c = 0.5 * (p.min(0) + p.max(0))
            part[i] = len(cs)
            cs.append(c)
            rs.append(float(np.sqrt(((p - c) ** 2).sum(1).max())) + 1e-3)
        return SphereSet(np.array(cs), np.array(rs), part[label])


def _screen_boxes(c: np.ndarray, r: np.ndarray, focal: float, cx: float, cy: float) -> np.ndarray:
    """(n, 4) pixel boxes (u0, u1, v0, v1) that contain the projections of camera-frame spheres (centres c (n, 3),
    radii r (n,)): the projected corners of each sphere's bounding cube (a sphere reaching the camera plane gets an
    unbounded box). The cube's corners are (x +- r, y +- r) at distance -z -+ r, so the extremes are the four
    (x +- r) / (-z -+ r) (and the same for y), without the 8 corners."""
    x, y, z = c[:, 0], c[:, 1], c[:, 2]
    near, far = -(z + r), -(z - r)  # distances of the cube's front and back faces
    front = near > 1e-6
    dn, df = np.where(front, near, 1.0), np.where(front, far, 1.0)
    box = np.empty((len(c), 4))
    lo, hi = focal * (x - r), focal * (x + r)
    box[:, 0] = cx + np.minimum(lo / dn, lo / df)
    box[:, 1] = cx + np.maximum(hi / dn, hi / df)
    lo, hi = focal * (y + r), focal * (y - r)  # v grows downwards
    box[:, 2] = cy - np.maximum(lo / dn, lo / df)
    box[:, 3] = cy - np.minimum(hi / dn, hi / df)
    box[~front] = (-np.inf, np.inf, -np.inf, np.inf)
    return box


class ClusteredMesh:
    """A depth-only occluder whose triangles are grouped into spatial clusters, so that a frame draws only the
    clusters that can matter (exact: a skipped cluster cannot change a pixel).

    llvmpipe spends ~0.4 us per visible triangle at 4x MSAA; the SFM head proxy has 8016 small triangles, 2763
    of them inside the nose's 57 x 47 pixel region (1.2 ms). A cluster is drawn only when its bounding sphere
    (a) reaches into the viewport's frustum and (b) is nearer to the camera than the object's farthest point
    (an occluder entirely behind the object hides nothing of it).

    Args:
        vertices: (V, 3) float32, faces: (F, 3), clusters: number of :func:`spatial_clusters` of the triangle
            centroids.
        closed: (F,) bool, optional: triangles of a closed (watertight), outward-wound surface the camera is
            always outside of (the skull ellipsoid): clustered apart and drawn with back faces culled (exact:
            a ray meets that surface first through a front face, so its back faces are never the nearest).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, clusters: int = 512,
                 closed: np.ndarray | None = None) -> None:
        v = np.asarray(vertices, np.float64)
        f = np.asarray(faces, np.int64)
        k = int(min(clusters, len(f)))
        cl = np.zeros(len(f), bool) if closed is None else np.asarray(closed, bool)
        if cl.shape != (len(f),):
            raise InputError(f"closed must be one bool per face ({len(f)}), got shape {cl.shape}")
        # the open part's clusters first, then the closed part's (k split by their triangle counts)
        k_closed = 0 if not cl.any() else (k if cl.all() else min(max(1, round(k * cl.mean())), k - 1))
        label = np.empty(len(f), np.int64)
        for part, kk, first in ((~cl, k - k_closed, 0), (cl, k_closed, k - k_closed)):
            if kk:
                label[part] = first + spatial_clusters(v[f[part]].mean(axis=1), kk)
        order = np.argsort(label, kind="stable")
        f, label = f[order], label[order]
        self.first_closed = k - k_closed  # clusters from here on are of the closed part: back faces culled
        self.starts = np.searchsorted(label, np.arange(k + 1)).astype(np.int64)  # triangle ranges per cluster
        self.centers = np.zeros((k, 3))
        self.radii = np.zeros(k)
        for i in range(k):
            tri = f[self.starts[i]:self.starts[i + 1]]
            if len(tri) == 0:
                continue
            p = v[np.unique(tri)]
            c = 0.5 * (p.min(0) + p.max(0))
            self.centers[i] = c
            self.radii[i] = float(np.sqrt(((p - c) ** 2).sum(1).max())) + 1e-3
        self.mesh = MeshBuffers([(0, v.astype(np.float32))], f)
        self.vertices, self.faces = v, f  # the triangles in cluster order (SeparatingPlanes.build)
        self.drawn = 0  # triangles drawn by the last call (for checks)

    def select(self, mvp: np.ndarray, R: np.ndarray, t: np.ndarray, z_far: float,
               occludee: "SphereSet | None" = None, pixels: tuple[float, float, float] | None = None,
               planes: "SeparatingPlanes | None" = None) -> np.ndarray:
        """(k,) bool: clusters that reach into the clip volume of ``mvp`` (head -> clip) and can be in front of
        the object: nearer than ``z_far`` (the object's farthest camera z, negative in front), and, with
        ``occludee`` (the object's own bounding spheres) and ``pixels`` = (focal, cx, cy), in front of the far
        side of some object part whose screen box overlaps the cluster's and, with ``planes`` (built for this
        mesh and ``occludee``), not separated from that part by a plane with the camera on the part's side
        (:class:`SeparatingPlanes`)."""
        c = self.centers @ R.T + t  # camera frame
        ok = (c[:, 2] + self.radii) > z_far
        # sphere vs the 4 side planes of the frustum (w + x >= 0, w - x >= 0, w + y >= 0, w - y >= 0 in clip
        # space = planes (row 3 +- row 0 or 1) . (x, 1) >= 0 in head coordinates): signed distance > -radius
        rows = mvp.astype(np.float64)
        for sign, ax in ((1, 0), (-1, 0), (1, 1), (-1, 1)):
            pl = rows[3] + sign * rows[ax]
            nrm = np.linalg.norm(pl[:3])
            d = (self.centers @ pl[:3] + pl[3]) / max(nrm, 1e-30)
            ok &= d > -self.radii
        if occludee is not None and pixels is not None and ok.any():
            idx = np.flatnonzero(ok)  # the finer test only for the clusters still in (a few of the k)
            ci, ri = c[idx], self.radii[idx]
            oc = occludee.centers @ R.T + t
            bp = _screen_boxes(ci, ri, *pixels)  # (n, 4) u0, u1, v0, v1
            bo = _screen_boxes(oc, occludee.radii, *pixels)
            pair = ((bp[:, None, 0] <= bo[None, :, 1]) & (bo[None, :, 0] <= bp[:, None, 1])
                    & (bp[:, None, 2] <= bo[None, :, 3]) & (bo[None, :, 2] <= bp[:, None, 3]))
            pair &= (ci[:, None, 2] + ri[:, None]) > (oc[None, :, 2] - occludee.radii[None, :])  # in front
            if planes is not None:
                pair &= ~planes.separated(-(R.T @ t), idx)  # the camera centre in the head frame
            ok[idx] = pair.any(axis=1)
        return ok

    def draw(self, selected: np.ndarray) -> None:
        """Draw the triangles of the selected clusters, ``selected`` (k,) bool (:meth:`select`): runs of
        consecutive clusters, one ``glMultiDrawElements``."""
        from facelight_torch.render import gl as GL

        sel = np.asarray(selected, bool)
        self.drawn = 0
        GL.glBindVertexArray(self.mesh.vao)
        for lo, hi, cull in ((0, self.first_closed, False), (self.first_closed, len(sel), True)):
            edges = np.diff(np.concatenate([[0], sel[lo:hi].astype(np.int8), [0]]))
            first, last = np.nonzero(edges == 1)[0] + lo, np.nonzero(edges == -1)[0] + lo  # runs first..last-1
            a, b = self.starts[first], self.starts[last]
            if len(a) == 0:
                continue
            self.drawn += int((b - a).sum())
            n = len(a)
            counts = (ctypes.c_int * n)(*(3 * (b - a)).tolist())
            offsets = (ctypes.c_void_p * n)(*(12 * a).tolist())
            if cull:  # a closed surface seen from outside: every ray meets a front face of it first
                GL.glEnable(GL.GL_CULL_FACE)
                GL.glCullFace(GL.GL_BACK)
            GL.glMultiDrawElements(GL.GL_TRIANGLES, counts, GL.GL_UNSIGNED_INT, offsets, n)
            if cull:
                GL.glDisable(GL.GL_CULL_FACE)
        GL.glBindVertexArray(0)

    def delete(self) -> None:
        self.mesh.delete()


class SeparatingPlanes:
    """Planes that separate the clusters of an occluder (:class:`ClusteredMesh`) from the parts of an object
    (:class:`SphereSet` with ``labels``), both rigid in one frame, for an exact per-frame cull.

    If a plane has a cluster P on one side (``d . x <= h`` for all of P's vertices) and an object part O strictly
    on the other (``d . x > h``), a ray from a camera centre c with ``d . c > h`` can only move from O's side to
    P's side once: it cannot meet P and then O, so P hides none of O from c (on any pixel, any sample, at any
    resolution). Per (P, O) pair that some plane separates, up to ``per_pair`` planes are kept, normals from a
    fixed set of ``directions`` (Fibonacci sphere) and ``h`` = the largest ``d . x`` over P; which ones is steered
    by sample cameras in front of the meshes (+z, 300-1500 mm: the head frame's front), chosen greedily to cover
    most of them. The samples only decide which exact planes are kept, never whether a cull is exact.

    Measured on the demo recording (``facelight demo --object O``, SFM head proxy, 512 clusters): the proxy
    triangles drawn per frame, glasses 3181 -> about 750, cap 4437 -> about 2900, nose 770 -> about 310, same
    pixels. Built once per (proxy, object) and kept in the disk cache (:func:`facelight_torch.render.prt.cached_arrays`).

    Attributes:
        directions: (n, 3) unit normals; direction, offset, owner, bits: (Q,) per plane: index into
            ``directions``, h, the occluder cluster, the object parts it separates (bit j = part j; at most 64).
    """

    MAX_PARTS = 64

    def __init__(self, directions: np.ndarray, direction: np.ndarray, offset: np.ndarray, owner: np.ndarray,
                 bits: np.ndarray, clusters: int, parts: int) -> None:
        self.directions = np.asarray(directions, np.float64)
        order = np.argsort(np.asarray(owner), kind="stable")
        self.direction = np.asarray(direction, np.int64)[order]
        self.offset = np.asarray(offset, np.float64)[order]
        self.owner = np.asarray(owner, np.int64)[order]
        self.bits = np.asarray(bits, np.uint64)[order]
        self.clusters, self.parts = int(clusters), int(parts)
        self._first = np.flatnonzero(np.r_[True, self.owner[1:] != self.owner[:-1]]) if len(self.owner) else \
            np.zeros(0, np.int64)
        self._owners = self.owner[self._first]
        self._part_bits = np.uint64(1) << np.arange(self.parts, dtype=np.uint64)

    @classmethod
    def build(cls, mesh: "ClusteredMesh", vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray,
              directions: int = 256, per_pair: int = 4, cameras: int = 256, seed: int = 0
              ) -> "SeparatingPlanes":
        """Planes between the clusters of ``mesh`` and the parts (``labels`` (F,) of ``faces``, as
        :attr:`SphereSet.labels`) of the object ``vertices`` (V, 3), ``faces`` (F, 3)."""
        from facelight_torch.light.sh_numpy import fibonacci_sphere_np

        lab = np.asarray(labels, np.int64)
        m = int(lab.max()) + 1
        if m > cls.MAX_PARTS:
            raise InputError(f"at most {cls.MAX_PARTS} object parts, got {m}")
        D = fibonacci_sphere_np(int(directions)).astype(np.float64)
        n = len(D)
        k = len(mesh.starts) - 1
        proj_p = (mesh.vertices @ D.T)[mesh.faces].max(axis=1)  # (F, n) per triangle
        pmax = np.full((k, n), np.inf)
        full = np.flatnonzero(np.diff(mesh.starts) > 0)
        pmax[full] = np.maximum.reduceat(proj_p, mesh.starts[full], axis=0)
        f = np.asarray(faces, np.int64)
        proj_o = (np.asarray(vertices, np.float64) @ D.T)[f].min(axis=1)
        omin = np.full((m, n), -np.inf)
        for j in range(m):
            if (lab == j).any():
                omin[j] = proj_o[lab == j].min(axis=0)
        rng = np.random.default_rng(seed)
        cam = rng.normal(size=(int(cameras), 3))
        cam[:, 2] = np.abs(cam[:, 2])
        cam *= rng.uniform(300.0, 1500.0, (len(cam), 1)) / np.linalg.norm(cam, axis=1, keepdims=True)
        proj_c = cam @ D.T  # (S, n)
        cols = np.arange(m)
        q_dir, q_off, q_own, q_bits = [], [], [], []
        for p in range(k):
            sep = pmax[p][:, None] < omin.T  # (n, m): direction d separates cluster p below part j
            if not sep.any():
                continue
            cover = (proj_c > pmax[p][None, :]).astype(np.float32)  # (S, n): cameras each plane culls for
            left = np.ones((len(cam), m), np.float32)
            chosen = np.zeros((n, m), bool)
            for _ in range(int(per_pair)):
                gain = cover.T @ left
                gain[~sep | chosen] = -1.0
                j = gain.argmax(axis=0)
                good = gain[j, cols] > 0
                if not good.any():
                    break
                chosen[j[good], cols[good]] = True
                left[:, good] *= 1.0 - cover[:, j[good]]
            for d in np.flatnonzero(chosen.any(axis=1)):
                q_dir.append(d)
                q_off.append(pmax[p, d])
                q_own.append(p)
                q_bits.append(int((chosen[d].astype(np.uint64) << np.arange(m, dtype=np.uint64)).sum()))
        return cls(D, np.array(q_dir, np.int64), np.array(q_off), np.array(q_own, np.int64),
                   np.array(q_bits, np.uint64), k, m)

    def arrays(self) -> tuple[np.ndarray, ...]:
        """For the disk cache: directions (n, 3), direction (Q,), offset (Q,), owner (Q,), bits (Q,) uint64 and
        (2,) [clusters, parts]."""
        return (self.directions, self.direction, self.offset, self.owner, self.bits,
                np.array([self.clusters, self.parts], np.int64))

    @classmethod
    def from_arrays(cls, a: tuple[np.ndarray, ...]) -> "SeparatingPlanes":
        """The planes from :meth:`arrays`' six arrays ((n, 3), four (Q,), (2,))."""
        return cls(*a[:5], int(a[5][0]), int(a[5][1]))

    def culled(self, camera: np.ndarray) -> np.ndarray:
        """(k,) uint64: per occluder cluster, the object parts (bits) it cannot hide from the camera centre
        ``camera`` (3,) (in the meshes' frame)."""
        out = np.zeros(self.clusters, np.uint64)
        if len(self.owner):
            hit = (self.directions @ np.asarray(camera, np.float64))[self.direction] > self.offset
            out[self._owners] = np.bitwise_or.reduceat(np.where(hit, self.bits, np.uint64(0)), self._first)
        return out

    def separated(self, camera: np.ndarray, clusters: np.ndarray) -> np.ndarray:
        """(len(clusters), parts) bool: True where the cluster cannot hide the part from ``camera`` (3,)."""
        c = self.culled(camera)[np.asarray(clusters)]
        return (c[:, None] & self._part_bits[None, :]) != 0
