"""Render virtual objects lit by an SH light with PRT and composite them over the video frame.

Per frame: the head pose (rotation R, translation t, head -> camera in the calibrated head frame of
:mod:`facelight_torch.face.head_frame`, camera frame x right / y up / z toward the viewer) places the asset and
the head proxy (built in the SFM frame, so they are placed at ``sfm_pose(R)``); the light ``sh`` (3, K) is given
in the **head** frame (``sh_head`` of ``lighting.jsonl``; a camera-frame light is ``rotate_sh(E_cam, R^T)``
first), used as it is up to the fixed head -> SFM turn of the calibration (``head_frame.sh_sfm_from_head``), where
the asset's transfer ``T`` (V, K) was precomputed once (the transfer is not rotated). Vertex colour =
``albedo * (T @ E_sfm^T)`` per RGB channel (no 1/pi: see :mod:`facelight_torch.render.prt`),
optionally gamma-encoded, in the units of the frame's pixel values / 255.

Rendering (raw OpenGL in an EGL context made as pyrender's ``OffscreenRenderer`` makes it, without importing
pyrender: :class:`~facelight_torch.render.prt_gl.EGLContext`): the asset's PRT is a
static vertex attribute and the head-frame light a shader uniform, so per frame only two uniforms change (no
vertex upload, no pyrender scene traversal). The object's 8 bounding-box corners are projected and that region
of interest is mapped onto the GL viewport (at most ``roi_size`` pixels a side, default 256; a larger region is
rendered at reduced resolution and upscaled); 4x MSAA gives antialiased edges, and only the region is resolved
and read back. The head proxy (SFM mean + skull; without the SFM the bundled coarse proxy: the FaceMesh template on the SFM
mean, FaceMesh's own triangles, + skull) is drawn first into depth only (colour writes off), as 512 k-d clusters of which only those that
reach into the region and are in front of a part of the object whose screen box they overlap, without a plane
between them that has the camera on the part's side (:class:`~facelight_torch.render.prt_gl.SeparatingPlanes`,
cached per asset), are drawn (exact: the others cannot hide any of it; the same pixels as the whole proxy), so the glasses' temples and the back of the cap vanish behind the head. The resolved colour is
premultiplied by coverage, so the composite is ``out = frame * (1 - alpha) + colour`` inside the region.
Before that, with ``shadow=True`` (default), the face is darkened where the object blocks the light
(:mod:`facelight_torch.render.shadow`).

Reuse: the GL context, programs, framebuffers and one vertex array per asset are made once; the read-back
buffer is reused.

Measured: ``python -m facelight_torch.render.compositor --bench`` (640 x 480, llvmpipe) and the
``render_parts_ms`` of ``summary.json``; figures in reports/history.md (the pyrender path this replaced spent its time in
two draws through pyrender's generic shader, which inverts a 4 x 4 matrix per vertex, and in ~8000 head-proxy
triangles that llvmpipe sets up even outside the region: ~0.4 us each).

Fresh machines: :func:`load_asset` returns the asset from :mod:`facelight_torch.render.assets` when the SFM is
installed, else the copy baked into ``facelight_torch/data/demo/assets.npz`` (geometry, albedo and PRT made by
``python -m facelight_torch.render.compositor --bake``).

Example:
    >>> R, t = np.eye(3), np.array([0.0, 0.0, -540.0])           # head pose (a TrackResult's rotation, translation)
    >>> comp = Compositor(640, 480, focal=640.0)
    >>> out = comp.render(frame_bgr, R, t, sh_rgb, load_asset("glasses"))
    >>> out = draw_light_inset(out, sh_rgb)
    >>> out.shape, out.dtype
    ((480, 640, 3), dtype('uint8'))
    >>> comp.close()
"""
from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from facelight_torch.render.assets import Asset, head_proxy
from facelight_torch.camera import Camera
from facelight_torch.errors import InputError
from facelight_torch.face.head_frame import head_from_sfm
from facelight_torch.face.landmarks import to_bgr
from facelight_torch.light.core import LUMA
from facelight_torch.light.sh_numpy import (band_index, clamped_cosine_values, degree_of, latlong_directions_np,
                                            rotate_sh_np, sh_basis_np)
from facelight_torch.paths import DEMO_DIR
from facelight_torch.render.prt_gl import begin_draw, box_projection, pack_light, pixel_box, uniform_matrix

__all__ = ["Compositor", "shade_vertices", "light_to_head", "draw_light_inset", "light_inset", "place_inset",
           "lit_sphere_image",
           "release_offscreen", "load_asset", "baked_occluder", "bake_assets", "BAKED_PATH"]

BAKED_PATH = DEMO_DIR / "assets.npz"


def release_offscreen(renderer) -> None:
    """Free a ``pyrender.OffscreenRenderer``'s GL objects and context **without** ``eglTerminate``.

    pyrender's own ``delete()`` terminates the EGL display, which is shared by every renderer of the process
    (EGL does not reference-count ``eglInitialize``), and so breaks all other live renderers (EGL_BAD_DISPLAY).
    """
    plat = getattr(renderer, "_platform", None)
    if plat is None:
        return
    try:
        plat.make_current()
        renderer._renderer.delete()
        if getattr(plat, "_egl_context", None) is not None:
            from OpenGL.EGL import eglDestroyContext, eglMakeCurrent, EGL_NO_CONTEXT, EGL_NO_SURFACE

            eglMakeCurrent(plat._egl_display, EGL_NO_SURFACE, EGL_NO_SURFACE, EGL_NO_CONTEXT)
            eglDestroyContext(plat._egl_display, plat._egl_context)
            plat._egl_context = None
            # and forget the display: the platform's __del__ would otherwise eglTerminate it when collected
            plat._egl_display = None
        else:  # non-EGL platforms (pyglet, osmesa) own their display
            plat.delete_context()
    finally:
        renderer._renderer = None
        renderer._platform = None


def _as_sh(sh, K: int | None = None) -> np.ndarray:
    s = np.asarray(sh, np.float64)  # numpy, or a CPU torch tensor (no torch import needed here)
    if s.ndim == 1:
        s = np.broadcast_to(s, (3, s.shape[0]))
    if s.ndim != 2 or s.shape[0] != 3:
        raise InputError(f"light sh must be (3, K) RGB (or (K,) grey), got {tuple(s.shape)}")
    degree_of(s.shape[1])  # raises for a bad K
    if K is not None and s.shape[1] < K:
        raise InputError(f"light has {s.shape[1]} SH coefficients but the transfer needs {K}")
    if not np.isfinite(s).all():
        raise InputError("light sh contains NaN or infinity")
    return s[:, :K] if K is not None else s


def _unchanged(frame_bgr: np.ndarray) -> np.ndarray:
    return frame_bgr


def _composite(frame_bgr: np.ndarray, crop: np.ndarray, rs: slice, cs: slice) -> None:
    """``frame[rs, cs] = frame * (255 - alpha) / 255 + colour`` in place for a premultiplied RGBA (h, w, 4) uint8
    ``crop`` (RGB order) over the (H, W, 3) uint8 BGR frame's box (rows ``rs``, columns ``cs``)."""
    import cv2

    if crop.strides[0] < 0:
        crop = np.ascontiguousarray(crop)  # the read-back's top-row-first view: a copy row by row
    alpha = cv2.extractChannel(crop, 3)
    if alpha.max() > 0:
        # frame * (255 - alpha) / 255 rounded to nearest (= (x + 127) // 255 for integers x), plus the
        # premultiplied colour, saturated, written into the frame: each step one cv2 SIMD pass (numpy's
        # RGB -> BGR channel reversal cost ~7x cv2's)
        region = frame_bgr[rs, cs]  # a view: cv2 writes into the frame
        inv = cv2.cvtColor(cv2.bitwise_not(alpha, dst=alpha), cv2.COLOR_GRAY2BGR)
        cv2.multiply(region, inv, dst=region, scale=1.0 / 255.0)
        cv2.add(region, cv2.cvtColor(crop, cv2.COLOR_RGBA2BGR), dst=region)


def light_to_head(sh: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Camera-frame light (3, K) (or (K,) grey) -> head-frame light (3, K) for a head -> camera rotation R (3, 3):
    ``rotate_sh(sh, R^T)``.

    Example:
        >>> from facelight_torch.camera import rotation_from_euler
        >>> from facelight_torch.light.sh_numpy import sh_basis_np
        >>> e = sh_basis_np(np.array([1.0, 0.0, 0.0]), 1)               # a light from camera +x (image right)
        >>> light_to_head(e, rotation_from_euler(90.0, 0.0))[0].round(4) + 0.0   # head turned to image right
        array([0.2821, 0.    , 0.4886, 0.    ])
    """
    return rotate_sh_np(_as_sh(sh), np.asarray(rotation, np.float64).T)


def shade_vertices(transfer: np.ndarray, albedo: np.ndarray, sh_head: np.ndarray, gamma: float | None = None,
                   out: np.ndarray | None = None) -> np.ndarray:
    """Vertex colours (V, 3) in [0, 1] (float32 for the assets' float32 transfers): ``albedo * (T @ E^T)``,
    clipped, optionally ``** (1 / gamma)``.

    Args:
        transfer: (V, K) PRT; albedo: (V, 3); sh_head: (3, K') head-frame light with K' >= K.
        out: optional (V, 3) float32 array to write into.

    Example:
        >>> T = np.full((1, 1), np.pi, np.float32)                  # a vertex seeing the whole sky
        >>> shade_vertices(T, np.full((1, 3), 0.5, np.float32), np.full((3, 1), 1 / np.pi))
        array([[0.5, 0.5, 0.5]], dtype=float32)
    """
    K = transfer.shape[1]
    e = np.asarray(sh_head, np.float32)[:, :K]
    res = np.matmul(transfer, e.T, out=out)
    res *= albedo
    np.clip(res, 0.0, 1.0, out=res)
    if gamma is not None and gamma != 1.0:
        np.power(res, 1.0 / gamma, out=res)
    return res


@dataclass
class _AssetNode:
    asset: Asset
    mesh: object  # prt_gl.MeshBuffers: position, albedo, PRT blocks (static)
    transfer: np.ndarray  # (V, K)
    bbox: np.ndarray  # (8, 3) corners in the head frame
    spheres: object = None  # prt_gl.SphereSet: bounding spheres of parts of the asset (proxy culling)
    planes: object = None  # prt_gl.SeparatingPlanes between the proxy's clusters and those parts
    shadow: object = None  # shadow.ShadowLayer, built on first use


def _default_occluder() -> tuple[np.ndarray, np.ndarray, int]:
    """The head proxy (SFM mean + skull) if the SFM is available, else the bundled coarse proxy: vertices, faces
    and the number of face-mask vertices (the first ones; the rest is the closed skull ellipsoid)."""
    from facelight_torch.errors import FacelightError

    try:
        hp = head_proxy()
        return hp.vertices, hp.faces, int(hp.num_face_vertices)
    except (FacelightError, OSError):
        from facelight_torch.face.tracking import load_template

        return (*baked_occluder(), len(load_template()))


class Compositor:
    """Offscreen renderer of posed, PRT-lit assets composited over video frames (see module doc).

    Args:
        width, height: frame size in pixels.
        focal: focal length in pixels (default ``max(W, H)``, as :class:`facelight_torch.camera.Camera`).
        degree: SH degree of the transfer (the light may have more coefficients; extra ones are ignored).
        rays: PRT rays per vertex (cached on disk, computed on the first use of an asset).
        gamma: encode the shading with ``1 / gamma`` (None: the frame is taken as linear).
        occlude: draw the head proxy as a depth-only occluder.
        roi_size: side of the square GL viewport (pixels, capped at the frame size) into which the object's
            region of interest is rendered; a larger region is rendered at reduced resolution and upscaled.
        occluder: (vertices (V, 3), faces (F, 3)) of the head occluder in the head frame; default the head
            proxy of :mod:`facelight_torch.render.assets`, or the bundled coarse proxy when the SFM is absent.
        shadow: darken the face where the object blocks the light (:mod:`facelight_torch.render.shadow`);
            the attribute ``shadow`` switches it per frame.

    Example:
        >>> R, t = np.eye(3), np.array([0.0, 0.0, -540.0])
        >>> comp = Compositor(640, 480)
        >>> out = comp.render(frame, R, t, sh, load_asset("cap"))      # (480, 640, 3) uint8 BGR
        >>> _ = comp.render_into(frame.copy(), R, t, sh, load_asset("cap"))       # in place, no frame copy
        >>> comp.close()
    """

    ZNEAR, ZFAR = 10.0, 1e4

    def __init__(self, width: int, height: int, focal: float | None = None, degree: int = 2, rays: int = 256,
                 gamma: float | None = None, occlude: bool = True, roi_size: int = 256,
                 occluder: tuple[np.ndarray, np.ndarray] | None = None, shadow: bool = True) -> None:
        os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
        from facelight_torch.render.prt_gl import (COLOUR_FRAGMENT_SHADER, DEPTH_FRAGMENT_SHADER,
                                                   DEPTH_VERTEX_SHADER, PRT_VERTEX_SHADER, ClusteredMesh,
                                                   EGLContext, Framebuffer, blocks_of, link_program)

        if width < 1 or height < 1:
            raise InputError(f"frame size must be positive, got {width}x{height}")
        self.width, self.height = int(width), int(height)
        self.focal = float(max(width, height)) if focal is None else float(focal)
        if not np.isfinite(self.focal) or self.focal <= 0:
            raise InputError(f"focal must be a positive number of pixels, got {focal!r}")
        if int(roi_size) < 16:
            raise InputError(f"roi_size must be >= 16 pixels, got {roi_size!r}")
        if gamma is not None and not (np.isfinite(gamma) and gamma > 0):
            raise InputError(f"gamma must be a positive number or None, got {gamma!r}")
        self.degree, self.rays, self.gamma = int(degree), int(rays), gamma
        self.K = (self.degree + 1) ** 2
        # the head frame of the tracked poses and lights (face/head_frame.py); the assets are in the SFM frame
        self._hfs = head_from_sfm()
        self._sfm_from_head = rotate_sh_np(np.eye(self.K), self._hfs.T)  # light: E_sfm = E_head @ this
        self.vw, self.vh = min(int(roi_size), self.width), min(int(roi_size), self.height)
        # the EGL context pyrender's OffscreenRenderer would create, without pyrender; the drawing is raw GL
        self._renderer = EGLContext()
        from facelight_torch.render import gl as GL

        nt = blocks_of(self.K)
        self._prog = link_program(PRT_VERTEX_SHADER.replace("NT", str(nt)), COLOUR_FRAGMENT_SHADER)
        self._loc = {k: GL.glGetUniformLocation(self._prog, k) for k in ("mvp", "light", "inv_gamma")}
        # the head proxy writes depth only: a program without the light, the gamma and the colour varying
        self._depth_prog = link_program(DEPTH_VERTEX_SHADER, DEPTH_FRAGMENT_SHADER)
        self._depth_mvp = GL.glGetUniformLocation(self._depth_prog, "mvp")
        self._fb = Framebuffer(self.vw, self.vh, samples=4)  # 4x MSAA, as pyrender's offscreen framebuffer
        if occluder is not None:
            ov, of = occluder
            closed = None
        else:  # the skull ellipsoid is closed: its back faces are culled (ClusteredMesh)
            ov, of, n_face = _default_occluder()
            closed = (np.asarray(of) >= n_face).all(axis=1)
        self._occluder = (np.asarray(ov, np.float32), np.asarray(of, np.int32))
        self._proxy = ClusteredMesh(*self._occluder, closed=closed)
        self._occlude = bool(occlude)
        self.shadow = bool(shadow)
        self._e_sfm = np.zeros((3, self.K))
        self._r_sfm = self._hfs.copy()
        self._assets: dict[str, _AssetNode] = {}
        self._light = np.zeros((nt, 3, 3), np.float32)
        self._pose = np.eye(4)
        self._corners = np.zeros((8, 3))
        self.last_ms: dict[str, float] = {}
        self.composite_ms: list[float] = []  # ms of each read_back's compositing, wherever it ran
        # two slots (resolve targets of the one multisampled framebuffer, queued state), so that a frame can be
        # queued before the previous one is read
        self._roi_pending: list[tuple | None] = [None, None]  # submit -> finish_into: the object's queued region
        self._shadow_pending: list = [None, None]  # and the shadow layer that has a queued draw
        self._shadow_ms = [0.0, 0.0]
        self._slot_ms: list[dict[str, float]] = [{}, {}]
        self._queue: list[int] = []  # slots submitted and not finished, oldest first
        # the slot whose multisampled drawing has not been resolved yet, with its viewport: the resolve (a blit
        # that waits until llvmpipe has rasterised the drawing) is queued only when the one MSAA framebuffer is
        # needed again (the next submit) or the slot is read, not right after the draw: waiting there blocked
        # the main thread 1.5 (nose) - 3.3 (cap) ms a frame while llvmpipe's threads drew (issue 12)
        self._unresolved: tuple[int, int, int] | None = None

    # -- life cycle
    def close(self) -> None:
        """Free the GL context (never ``eglTerminate``: other renderers of the process keep working)."""
        if self._renderer is not None:
            self._renderer.make_current()
            for an in self._assets.values():
                an.mesh.delete()
                if an.shadow is not None:
                    an.shadow.delete()
            self._proxy.delete()
            self._fb.delete()
            from facelight_torch.render import gl as GL

            GL.glDeleteProgram(self._prog)
            GL.glDeleteProgram(self._depth_prog)
            self._renderer.release()
            self._renderer = None

    def __enter__(self) -> "Compositor":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def occlude(self) -> bool:
        return self._occlude

    @occlude.setter
    def occlude(self, value: bool) -> None:
        self._occlude = bool(value)

    # -- assets
    def _node_for(self, asset: Asset) -> _AssetNode:
        an = self._assets.get(asset.name)
        if an is not None and an.asset is asset:
            return an
        from facelight_torch.render.prt_gl import MeshBuffers, SphereSet, blocks_of

        self._renderer.make_current()
        if an is not None:  # same name, new geometry: replace (rare; allocates)
            an.mesh.delete()
            if an.shadow is not None:
                an.shadow.delete()
        T = np.asarray(asset.transfer(degree=self.degree, rays=self.rays), np.float32)
        if T.ndim != 2 or T.shape != (asset.num_vertices, self.K):
            raise InputError(f"asset {asset.name!r}: transfer must be ({asset.num_vertices}, {self.K}), got {T.shape}")
        nt = blocks_of(self.K)
        blocks = np.zeros((T.shape[0], 3 * nt), np.float32)
        blocks[:, : self.K] = T
        mesh = MeshBuffers([(0, asset.vertices), (1, asset.albedo), (2, blocks.reshape(-1, nt, 3))], asset.faces)
        lo, hi = asset.vertices.min(0), asset.vertices.max(0)
        corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        spheres = SphereSet.of(asset.vertices, asset.faces)
        an = _AssetNode(asset, mesh, T, corners, spheres, self._planes_for(asset, spheres))
        self._assets[asset.name] = an
        return an

    def _planes_for(self, asset: Asset, spheres):
        """The :class:`~facelight_torch.render.prt_gl.SeparatingPlanes` between the head proxy's clusters and the
        asset's parts (``spheres``), from the disk cache or built (about 1-3 s, once per proxy and asset)."""
        from facelight_torch.render.prt import cached_arrays
        from facelight_torch.render.prt_gl import SeparatingPlanes

        px = self._proxy
        v, f = np.asarray(asset.vertices, np.float64), np.asarray(asset.faces, np.int64)
        key = ("separating-planes v1", px.vertices, px.faces, px.starts, v, f, spheres.labels)
        return SeparatingPlanes.from_arrays(cached_arrays(
            "separating-planes", key, lambda: SeparatingPlanes.build(px, v, f, spheres.labels).arrays()))

    def _shadow_for(self, an: _AssetNode):
        """The asset's :class:`~facelight_torch.render.shadow.ShadowLayer` (precomputed PRT of the head proxy
        with and without the object, cached on disk; GL buffers made once)."""
        if an.shadow is None:
            from facelight_torch.render.shadow import ShadowLayer, shadow_transfer

            st = shadow_transfer(an.asset, degree=self.degree)
            self._renderer.make_current()
            an.shadow = ShadowLayer(st, self.width, self.height, self.focal, znear=self.ZNEAR, zfar=self.ZFAR)
        return an.shadow

    def prepare(self, asset: Asset) -> None:
        """Build the asset's transfer, its shadow transfer (when shadows are on) and GL buffers now (the first
        frame is otherwise slower)."""
        an = self._node_for(asset)
        if self.shadow:
            self._shadow_for(an)
        sh = np.zeros((3, an.transfer.shape[1]))
        self._render_roi(np.eye(3), np.array([0.0, 0.0, -600.0]), sh, asset)

    # -- per frame
    def _roi(self, an: _AssetNode, R: np.ndarray, t: np.ndarray) -> tuple[int, int, int, int] | None:
        """Pixel box (r0, r1, c0, c1) of the projected object, clipped to the frame; None if it is off-screen."""
        p = np.matmul(an.bbox, R.T, out=self._corners)
        p += t
        if np.any(p[:, 2] > -self.ZNEAR):  # the object reaches behind the near plane: whole frame
            return 0, self.height, 0, self.width
        r0, r1, c0, c1 = pixel_box(p, self.focal, self.width, self.height, margin=2)
        if c1 <= c0 or r1 <= r0:
            return None
        return r0, r1, c0, c1

    def _mvp(self, R: np.ndarray, t: np.ndarray, box: tuple[int, int, int, int], vw: int, vh: int
             ) -> tuple[np.ndarray, float, int, int]:
        """Model-view-projection (4, 4) float32 that maps the frame box (r0, r1, c0, c1) onto a viewport of
        rw x rh pixels (the box scaled down by s <= 1 when it is larger than vw x vh), and (s, rw, rh)."""
        r0, r1, c0, c1 = box
        h, w = r1 - r0, c1 - c0
        s = min(1.0, vw / w, vh / h)  # > 1 region: render at reduced resolution
        rw, rh = min(vw, int(math.ceil(w * s))), min(vh, int(math.ceil(h * s)))
        P = box_projection(self.focal, self.width, self.height, box, s, s, rw, rh, self.ZNEAR, self.ZFAR)
        M = self._pose
        M[:3, :3], M[:3, 3] = R, t
        return (P @ M).astype(np.float32), s, rw, rh

    def _render_roi(self, rotation: np.ndarray, translation: np.ndarray, sh, asset: Asset
                    ) -> tuple[np.ndarray | None, tuple[slice, slice]]:
        """Render the object's region of interest: premultiplied RGBA (h, w, 4) uint8 **RGB** order at frame
        resolution (a view of a reused buffer, or a resized copy) and the (rows, cols) slices of the frame."""
        slot = self._free_slot()
        self._submit_roi(rotation, translation, sh, asset, slot)
        return self._read_roi(slot)

    def _free_slot(self) -> int:
        for slot in (0, 1):
            if slot not in self._queue:
                return slot
        raise RuntimeError("two frames are already queued: finish_into one before the next submit")

    def _submit_roi(self, rotation: np.ndarray, translation: np.ndarray, sh, asset: Asset, slot: int = 0) -> None:
        """Queue the drawing of the object's region into ``slot``'s framebuffer (no wait); :meth:`_read_roi`
        reads it back."""
        self._roi_pending[slot] = None
        if self._renderer is None:
            raise RuntimeError("Compositor is closed")
        R = np.asarray(rotation, np.float64)
        t = np.asarray(translation, np.float64).reshape(3)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)):
            raise InputError(f"pose must be a finite (3, 3) rotation and (3,) translation, got {R.shape}, {t.shape}")
        R = R @ self._hfs  # the SFM-frame pose of the asset and the proxy (head_frame.sfm_pose)
        self._r_sfm = R  # the shadow's receiver and transfer are in the SFM frame too (render_into)
        t0 = time.perf_counter()
        an = self._node_for(asset)
        # the light in the frame of the asset and the proxy (SFM): the head-frame light turned once
        self._e_sfm = _as_sh(sh, self.K) @ self._sfm_from_head
        box = self._roi(an, R, t)
        if box is None:
            self.last_ms = self._slot_ms[slot] = {"shade": 1e3 * (time.perf_counter() - t0), "gl": 0.0}
            return
        r0, r1, c0, c1 = box
        mvp, s, rw, rh = self._mvp(R, t, box, self.vw, self.vh)
        pack_light(self._e_sfm, self.K, out=self._light)
        t1 = time.perf_counter()
        from facelight_torch.render import gl as GL

        self._renderer.make_current()
        self._resolve()  # the previous frame's drawing leaves the MSAA framebuffer for its resolve target
        begin_draw(self._fb, rw, rh, self._prog, self._loc, mvp, self._light, self.gamma)
        GL.glEnable(GL.GL_MULTISAMPLE)
        if self._occlude:  # the head proxy: depth only (alpha stays 0, the object behind it vanishes)
            GL.glColorMask(GL.GL_FALSE, GL.GL_FALSE, GL.GL_FALSE, GL.GL_FALSE)
            GL.glDisable(GL.GL_CULL_FACE)
            GL.glUseProgram(self._depth_prog)
            uniform_matrix(self._depth_mvp, mvp)
            self._proxy.draw(self._proxy.select(mvp, R, t, float(self._corners[:, 2].min()), an.spheres,
                                                (self.focal, self.width / 2.0, self.height / 2.0), an.planes))
            GL.glColorMask(GL.GL_TRUE, GL.GL_TRUE, GL.GL_TRUE, GL.GL_TRUE)
            GL.glUseProgram(self._prog)
        GL.glEnable(GL.GL_CULL_FACE)
        GL.glCullFace(GL.GL_BACK)
        GL.glDepthFunc(GL.GL_LEQUAL)  # a tie with the proxy goes to the object (pyrender drew the proxy last)
        an.mesh.draw()
        GL.glUseProgram(0)
        self._unresolved = (slot, rw, rh)  # resolved by the next _submit_roi or by _read_roi(slot)
        t2 = time.perf_counter()
        self.last_ms = self._slot_ms[slot] = {"shade": 1e3 * (t1 - t0), "gl": 1e3 * (t2 - t1)}
        self._roi_pending[slot] = (rw, rh, s, box)

    def _resolve(self) -> None:
        """Queue the resolve of the multisampled drawing not resolved yet (if any) into its slot's target."""
        if self._unresolved is not None:
            slot, rw, rh = self._unresolved
            self._unresolved = None
            self._fb.resolve_box(rw, rh, slot)

    def _read_roi(self, slot: int = 0) -> tuple[np.ndarray | None, tuple[slice, slice]]:
        """Read back the region queued by :meth:`_submit_roi` into ``slot`` (waits for the drawing): as
        :meth:`_render_roi`."""
        if self._roi_pending[slot] is None:
            return None, (slice(0, 0), slice(0, 0))
        t0 = time.perf_counter()
        rw, rh, s, (r0, r1, c0, c1) = self._roi_pending[slot]
        self._roi_pending[slot] = None
        self._renderer.make_current()
        if self._unresolved is not None and self._unresolved[0] == slot:
            self._resolve()
        rgba = self._fb.read(rw, rh, resolved=True, target=slot)
        if s < 1.0:
            import cv2

            rgba = cv2.resize(np.ascontiguousarray(rgba), (c1 - c0, r1 - r0), interpolation=cv2.INTER_LINEAR)
        ms = self._slot_ms[slot]
        ms["gl"] = ms.get("gl", 0.0) + 1e3 * (time.perf_counter() - t0)
        return rgba, (slice(r0, r1), slice(c0, c1))

    def render_layer(self, rotation: np.ndarray, translation: np.ndarray, sh, asset: Asset
                     ) -> tuple[np.ndarray, tuple[slice, slice]]:
        """Render only the object: premultiplied RGBA (H, W, 4) uint8 in **RGB** order (a new array), and the
        bounding box slices (rows, cols) outside which alpha is 0."""
        crop, (rs, cs) = self._render_roi(rotation, translation, sh, asset)
        full = np.zeros((self.height, self.width, 4), np.uint8)
        if crop is not None:
            full[rs, cs] = crop
        return full, (rs, cs)

    def render_into(self, frame_bgr: np.ndarray, rotation: np.ndarray, translation: np.ndarray, sh,
                    asset: Asset) -> np.ndarray:
        """Composite the lit asset over ``frame_bgr`` (H, W, 3) uint8 **in place**; returns it
        (:meth:`submit` + :meth:`finish_into`)."""
        self._check_frame(frame_bgr)
        self.submit(rotation, translation, sh, asset)
        return self.finish_into(frame_bgr)

    def submit(self, rotation: np.ndarray, translation: np.ndarray, sh, asset: Asset) -> None:
        """Queue this frame's drawing (the object's region and, with ``shadow``, the shadow layer) and return
        without waiting for it: llvmpipe rasterises on its own threads while the caller does other work (the
        light inset, the JSON line, the next frame's estimate); :meth:`finish_into` reads both back and
        composites. Same pixels as :meth:`render_into`, which is the two calls in a row. Up to two frames can be
        queued (each has its own framebuffers); :meth:`finish_into` takes the oldest.

        Args:
            rotation, translation: head -> camera pose (3, 3), (3,) mm; sh: (3, K) RGB head-frame light.
        """
        slot = self._free_slot()
        self._submit_roi(rotation, translation, sh, asset, slot)
        t0 = time.perf_counter()
        self._shadow_pending[slot] = None
        if self.shadow:  # the SFM-frame pose and light of this frame (_submit_roi): the receiver, like the
            # proxy, is an SFM-frame mesh, and its transfer is lit by the SFM-frame light
            layer = self._shadow_for(self._assets[asset.name])
            layer.submit(self._r_sfm, np.asarray(translation, np.float64).reshape(3), self._e_sfm, self.gamma, slot)
            self._shadow_pending[slot] = layer
        from facelight_torch.render import gl as GL

        GL.glFlush()  # start the rasteriser threads now
        self._shadow_ms[slot] = 1e3 * (time.perf_counter() - t0)
        self._queue.append(slot)

    def finish_into(self, frame_bgr: np.ndarray) -> np.ndarray:
        """Darken ``frame_bgr`` (H, W, 3) uint8 BGR by the shadow and composite the object of the oldest frame
        queued by :meth:`submit`, in place; returns it (:meth:`read_back`, then its compositing function)."""
        self._check_frame(frame_bgr)
        return self.read_back()(frame_bgr)

    def read_back(self):
        """Read back both layers of the oldest frame queued by :meth:`submit` (GL: on the thread that owns the
        context; waits for its drawing) and return the function ``apply(frame_bgr) -> frame_bgr`` that darkens a
        (H, W, 3) uint8 BGR frame by the shadow and composites the object, in place (OpenCV only, no GL: any
        thread may call it, e.g. the video loop's encoder thread). Nothing queued: ``apply`` changes nothing.

        ``last_ms`` gets shade, gl, shadow (submit + read back) now and composite (the darkening and the
        compositing) when ``apply`` runs; ``composite_ms`` collects the latter, one entry per ``apply``."""
        if not self._queue:
            return _unchanged
        slot = self._queue.pop(0)
        t0 = time.perf_counter()
        layer, self._shadow_pending[slot] = self._shadow_pending[slot], None
        shade = None
        if layer is not None:
            self._renderer.make_current()
            shade = layer.collect(slot)  # a new array (the upscaled layer) and its frame box
        t1 = time.perf_counter()
        ms = self._slot_ms[slot]
        self.last_ms = ms = dict(ms, shadow=self._shadow_ms[slot] + 1e3 * (t1 - t0) if layer is not None else 0.0)
        crop, (rs, cs) = self._read_roi(slot)
        if crop is not None and crop.base is not None:  # a view of the reused read-back buffer: keep a copy
            crop = np.ascontiguousarray(crop) if crop.strides[0] < 0 else crop.copy()
        ms["gl"] = self._slot_ms[slot].get("gl", 0.0)
        done = self.composite_ms

        def apply(frame_bgr: np.ndarray) -> np.ndarray:
            t2 = time.perf_counter()
            if shade is not None and shade[0] is not None:  # darken the face first; the object goes over it
                from facelight_torch.render.shadow import darken

                darken(frame_bgr, shade[0], *shade[1])
            if crop is not None:
                _composite(frame_bgr, crop, rs, cs)
            ms["composite"] = 1e3 * (time.perf_counter() - t2)
            done.append(ms["composite"])
            return frame_bgr

        return apply

    def _check_frame(self, frame_bgr: np.ndarray) -> None:
        if (not isinstance(frame_bgr, np.ndarray) or frame_bgr.dtype != np.uint8 or frame_bgr.ndim != 3
                or frame_bgr.shape[2] != 3):
            raise InputError(f"frame must be (H, W, 3) uint8 BGR, got {getattr(frame_bgr, 'shape', None)}")
        if frame_bgr.shape[:2] != (self.height, self.width):
            raise InputError(f"frame is {frame_bgr.shape[1]}x{frame_bgr.shape[0]} but the compositor is "
                             f"{self.width}x{self.height}")

    def render(self, frame_bgr: np.ndarray, rotation: np.ndarray, translation: np.ndarray, sh, asset: Asset
               ) -> np.ndarray:
        """The frame (H, W, 3) uint8 BGR with the lit asset composited over it (a new array).

        Args:
            frame_bgr: (H, W, 3) or (H, W) uint8 of the compositor's size.
            rotation, translation: head -> camera pose (3, 3), (3,) mm.
            sh: (3, K) RGB light in the head frame (numpy or torch); (K,) grey is accepted.
            asset: from :func:`load_asset` (or :func:`facelight_torch.render.assets.get_asset`).
        """
        frame = to_bgr(frame_bgr)
        if frame.shape[:2] != (self.height, self.width):
            raise InputError(f"frame is {frame.shape[1]}x{frame.shape[0]} but the compositor is "
                             f"{self.width}x{self.height}")
        return self.render_into(frame.copy(), rotation, translation, sh, asset)


# ----------------------------------------------------------------------------------------------------------------
# baked assets: the objects, their PRT and a coarse occluder, for machines without the SFM


@dataclass
class BakedAsset(Asset):
    """An :class:`Asset` whose transfer was computed beforehand (``transfer_table`` (V, K))."""

    transfer_table: np.ndarray | None = None

    def transfer(self, degree: int = 2, rays: int = 256, seed: int = 0, with_head: bool = True,
                 cache: bool = True) -> np.ndarray:
        """The baked PRT (V, K) float32 truncated to ``degree`` (K = (degree + 1)^2; ``rays``/``seed``/``cache`` are
        fixed at bake time)."""
        K = (int(degree) + 1) ** 2
        T = self.transfer_table
        if T is None or T.shape[1] < K or not with_head:
            have = None if T is None else degree_of(T.shape[1])
            raise InputError(f"baked asset {self.name!r} has a degree-{have} transfer shadowed by the head; "
                             f"degree {degree} (with_head={with_head}) needs the SFM to compute")
        return T[:, :K]


def _coarse_occluder() -> tuple[np.ndarray, np.ndarray]:
    """The bundled coarse head proxy (needs the SFM to build): the tracker's FaceMesh template (MediaPipe's
    canonical face placed on the SFM mean) moved onto the SFM mean's surface, triangulated by FaceMesh's own
    tessellation (:func:`facelight_torch.face.landmarks.facemesh_triangles`, eye and mouth holes closed), each
    triangle wound to face the way the SFM mean's surface faces there, + the skull ellipsoid of
    :mod:`facelight_torch.render.assets`.

    (Before: the landmarks ray-cast onto the SFM mean, ``load_template(key="mean_face")``, triangulated by
    Delaunay over x, y. That folded at the sides of the face, where the surface turns away: a cheek vertex beside
    the eye got a normal pointing up into the head, 77 deg off the SFM's, and the cap drew a dark streak there at
    large yaw. The ray-cast landmarks themselves fold against FaceMesh's topology in 56 triangles, 9.5 mm off the
    surface at the silhouette; the canonical face moved onto the surface folds only in 10 triangles of the inner
    lips, which the winding rule turns to face outward.)"""
    from scipy.spatial import cKDTree

    from facelight_torch.render.assets import SKULL_CENTER, SKULL_RADII, _ellipsoid, head_proxy
    from facelight_torch.face.landmarks import FACE_OVAL, facemesh_triangles
    from facelight_torch.face.tracking import load_template
    from facelight_torch.render.prt import vertex_normals

    hp = head_proxy()
    nf = int(hp.num_face_vertices)
    sv = np.asarray(hp.vertices[:nf], np.float64)
    sn = vertex_normals(sv, np.asarray(hp.faces)[(np.asarray(hp.faces) < nf).all(axis=1)])
    tree = cKDTree(sv)
    p = load_template(key="points").astype(np.float64)
    for _ in range(3):  # onto the tangent plane of the nearest SFM vertex (the SFM mesh is dense: ~2 mm)
        _, j = tree.query(p)
        p = p + ((sv[j] - p) * sn[j]).sum(axis=1, keepdims=True) * sn[j]
    tri = _close_holes(p, facemesh_triangles(), keep=FACE_OVAL)
    fn = np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]])
    _, j = tree.query(p[tri].mean(axis=1))
    flip = (fn * sn[j]).sum(axis=1) < 0
    tri[flip] = tri[flip][:, ::-1]
    sv2, sf, _ = _ellipsoid(SKULL_CENTER, SKULL_RADII, subdivisions=3)
    return (np.concatenate([p, sv2]).astype(np.float32),
            np.concatenate([tri, np.asarray(sf) + len(p)]).astype(np.int32))


def _boundary_loops(faces: np.ndarray) -> list[list[int]]:
    """The boundary loops of a manifold triangle mesh (F, 3): vertex cycles along the edges of one triangle."""
    e = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    uniq, cnt = np.unique(e, axis=0, return_counts=True)
    nxt: dict[int, list[int]] = {}
    for a, b in uniq[cnt == 1].tolist():
        nxt.setdefault(a, []).append(b)
        nxt.setdefault(b, []).append(a)
    loops, seen = [], set()
    for start in sorted(nxt):
        if start in seen:
            continue
        loop, prev, cur = [start], None, start
        seen.add(start)
        while True:
            step = [q for q in nxt[cur] if q != prev]
            if not step or step[0] == start:
                break
            prev, cur = cur, step[0]
            if cur in seen:
                break
            loop.append(cur)
            seen.add(cur)
        loops.append(loop)
    return loops


def _close_holes(p: np.ndarray, faces: np.ndarray, keep=()) -> np.ndarray:
    """``faces`` (F, 3) plus triangles that close every boundary loop except those through a vertex of ``keep``
    (the outer rim): each loop is triangulated in its best-fit plane (Delaunay of its vertices, the triangles
    whose centroid lies inside the loop's polygon)."""
    from scipy.spatial import Delaunay

    extra = []
    keep = set(int(k) for k in keep)
    for loop in _boundary_loops(faces):
        if keep & set(loop) or len(loop) < 3:
            continue
        q = p[loop]
        c = q.mean(0)
        _, _, vt = np.linalg.svd(q - c)
        uv = (q - c) @ vt[:2].T  # the loop in its best-fit plane
        for t in Delaunay(uv).simplices:
            x, y = uv[t].mean(0)
            a, b = uv, np.roll(uv, -1, axis=0)  # point in polygon: crossings of a ray towards +x
            cross = ((a[:, 1] > y) != (b[:, 1] > y)) & (
                x < a[:, 0] + (y - a[:, 1]) * (b[:, 0] - a[:, 0]) / np.where(b[:, 1] == a[:, 1], 1e-30, b[:, 1] - a[:, 1]))
            if cross.sum() % 2 == 1:
                extra.append([loop[i] for i in t])
    return np.concatenate([faces, np.asarray(extra, np.int64).reshape(-1, 3)])


def bake_assets(path: str | os.PathLike = BAKED_PATH, rays: int = 256) -> Path:
    """Write every asset (vertices, faces, normals, albedo, anchors, degree-2 PRT shadowed by the head proxy)
    and the coarse occluder to ``path`` (needs the SFM). Returns the path."""
    from facelight_torch.render.assets import ASSET_NAMES, get_asset
    from facelight_torch.atomic import atomic_path

    arrays: dict[str, np.ndarray] = {}
    for name in ASSET_NAMES:
        a = get_asset(name)
        arrays[f"{name}/vertices"] = a.vertices.astype(np.float32)
        arrays[f"{name}/faces"] = a.faces.astype(np.int32)
        arrays[f"{name}/normals"] = a.normals.astype(np.float32)
        arrays[f"{name}/albedo"] = a.albedo.astype(np.float32)
        arrays[f"{name}/transfer"] = a.transfer(degree=2, rays=rays).astype(np.float32)
        for k, v in a.anchors.items():
            arrays[f"{name}/anchor/{k}"] = np.asarray(v, np.float64)
    ov, of = _coarse_occluder()
    arrays["occluder/vertices"], arrays["occluder/faces"] = ov, of
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)
    return Path(path)


@lru_cache(maxsize=1)
def _baked() -> dict[str, np.ndarray]:
    p = BAKED_PATH
    if not p.is_file():
        from facelight_torch.errors import ModelFileError

        raise ModelFileError(f"{p}: baked assets not found and the SFM is not installed; regenerate them with "
                             "`python -m facelight_torch.render.compositor --bake` (needs the SFM)")
    with np.load(p, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def baked_occluder() -> tuple[np.ndarray, np.ndarray]:
    """The bundled coarse head occluder (vertices (V, 3) float32, faces (F, 3) int32), head frame, mm."""
    b = _baked()
    return b["occluder/vertices"], b["occluder/faces"]


@lru_cache(maxsize=None)
def _load_baked(name: str) -> BakedAsset:
    b = _baked()
    if f"{name}/vertices" not in b:
        from facelight_torch.render.assets import AssetError

        raise AssetError(f"asset {name!r} is not in {BAKED_PATH}")
    anchors = {k.split("/", 2)[2]: v for k, v in b.items() if k.startswith(f"{name}/anchor/")}
    return BakedAsset(name, b[f"{name}/vertices"], b[f"{name}/faces"], b[f"{name}/normals"], b[f"{name}/albedo"],
                      anchors, transfer_table=b[f"{name}/transfer"])


def load_asset(name: str, prefer_baked: bool = False) -> Asset:
    """The asset ``name`` ("nose", "glasses", "cap"): built from the SFM when it is installed, else baked.

    Example:
        >>> load_asset("nose").transfer().shape[1]       # (V, 9)
        9
    """
    from facelight_torch.render.assets import ASSET_NAMES, AssetError, get_asset
    from facelight_torch.errors import FacelightError

    if not isinstance(name, str) or name.lower() not in ASSET_NAMES:
        raise AssetError(f"unknown asset {name!r}: choose one of {', '.join(ASSET_NAMES)}")
    if not prefer_baked:
        try:
            return get_asset(name)
        except (FacelightError, OSError):
            pass
    return _load_baked(name.lower())


# ----------------------------------------------------------------------------------------------------------------
# inset: the light as a latitude-longitude map and a lit sphere


@lru_cache(maxsize=8)
def _sphere_basis(size: int, degree: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(inside (size, size) bool, Y (N, K) float32 irradiance transfer of the N pixels inside the disc, their
    flat pixel indices (N,))."""
    c = (np.arange(size) + 0.5) / size * 2 - 1
    x, y = np.meshgrid(c, -c)
    r2 = x * x + y * y
    inside = r2 < 1.0
    n = np.stack([x, y, np.sqrt(np.clip(1 - r2, 0, None))], axis=-1)[inside]
    a = np.asarray(clamped_cosine_values(degree))[band_index(degree)]
    Y = sh_basis_np(n, degree) * a  # irradiance transfer of an unshadowed normal
    return inside, Y.astype(np.float32), np.flatnonzero(inside)


@lru_cache(maxsize=8)
def _latlong_basis(height: int, degree: int) -> np.ndarray:
    return sh_basis_np(latlong_directions_np(height), degree).reshape(-1, (degree + 1) ** 2).astype(np.float32)


_LUMA32 = LUMA.astype(np.float32)


def _unit_clip(x: np.ndarray) -> np.ndarray:
    """``np.clip(x, 0, 1)`` in place (``minimum(maximum(x, 0), 1)``: the same values, without np.clip's Python
    wrapper: the inset runs every frame with cold caches)."""
    np.maximum(x, 0.0, out=x)
    return np.minimum(x, 1.0, out=x)


def _latlong_bgr(sh: np.ndarray, height: int) -> np.ndarray:
    """Same picture as :func:`facelight_torch.light.sh.latlong_image` (BGR), with a cached basis (no torch per call).

    Each channel is made as a contiguous plane and the three are interleaved once (``cv2.merge``): per-pixel
    arithmetic on strided channel views cost several times more (the loop draws the inset every frame)."""
    import cv2

    lum = _LUMA32 @ np.asarray(sh, np.float32)
    f = (_latlong_basis(height, degree_of(lum.shape[0])) @ lum).reshape(height, 2 * height)
    m = max(float(np.abs(f).max()), 1e-12)
    v = np.divide(f, m, out=f)
    np.maximum(v, -1.0, out=v)
    np.minimum(v, 1.0, out=v)  # v = clip(f / m, -1, 1)
    neg = _unit_clip(-v)  # blue
    pos = _unit_clip(v)  # red (v in place: it is not needed any more)
    green = _unit_clip(pos * pos * 0.85 + neg * 0.35)
    planes = []
    for c in (neg, green, pos):  # B, G, R; pos and neg are already in [0, 1] (clipping again changes nothing)
        c *= 255
        c += 0.5
        planes.append(c.astype(np.uint8))
    return cv2.merge(planes)


def lit_sphere_image(sh: np.ndarray, size: int = 64, albedo: float = 0.8, background: int = 40) -> np.ndarray:
    """A diffuse sphere (seen from the camera) lit by a camera-frame light (3, K): BGR uint8 (size, size, 3).

    Pixel = albedo * irradiance (same convention as the objects), clipped to [0, 1].

    Example:
        >>> img = lit_sphere_image(np.array([np.sqrt(4 * np.pi), 0.0, 0.0, 0.0]), size=8)   # uniform radiance 1
        >>> img.shape, img[4, 4].tolist(), img[0, 0].tolist()     # irradiance pi: clipped white; the background
        ((8, 8, 3), [255, 255, 255], [40, 40, 40])
    """
    s = _as_sh(sh).astype(np.float32)
    _, Y, flat = _sphere_basis(int(size), degree_of(s.shape[1]))
    img = np.full((size, size, 3), background, np.uint8)
    col = _unit_clip(albedo * (Y @ s.T))  # (N, 3) RGB
    col *= 255
    col += 0.5
    img.reshape(-1, 3)[flat] = col[:, ::-1].astype(np.uint8)
    return img


def draw_light_inset(frame_bgr: np.ndarray, sh: np.ndarray, height: int = 64, corner: str = "top-right",
                     margin: int = 8) -> np.ndarray:
    """Draw the light into a corner of the frame (in place, also returned): its latitude-longitude map
    (``sh.latlong_image``, 2H x H) and a lit sphere (H x H) side by side with a 1 px frame.

    Example:
        >>> out = draw_light_inset(frame.copy(), sh_rgb, height=64, corner="top-left")
        >>> out.shape
        (480, 640, 3)
    """
    return place_inset(frame_bgr, light_inset(sh, height), corner, margin)


#: the corners :func:`place_inset` (and :func:`draw_light_inset`) can put the light inset in
INSET_CORNERS = ("top-left", "top-right", "bottom-left", "bottom-right")


def light_inset(sh: np.ndarray, height: int = 64) -> np.ndarray:
    """The inset of :func:`draw_light_inset` as a picture: the light's (3, K) latitude-longitude map (2H x H), a
    white 2-pixel gap and the lit sphere (H x H): (H, 3 H + 2, 3) uint8 BGR.

    Example:
        >>> light_inset(sh_rgb, height=16).shape
        (16, 50, 3)
    """
    s = _as_sh(sh)
    ll = _latlong_bgr(s, height)
    sp = lit_sphere_image(s, size=height)
    return np.concatenate([ll, np.full((height, 2, 3), 255, np.uint8), sp], axis=1)


def place_inset(frame_bgr: np.ndarray, inset: np.ndarray, corner: str = "top-right", margin: int = 8
                ) -> np.ndarray:
    """Write ``inset`` (:func:`light_inset`) with a 1 px white frame into a corner of the frame, in place (also
    returned); a frame too small for it is left untouched.

    Args:
        frame_bgr: (H, W, 3) uint8 (or (H, W) grey: a BGR copy is written and returned).
        inset: (h, w, 3) uint8 BGR.
        corner: one of :data:`INSET_CORNERS`.

    Example:
        >>> out = place_inset(np.zeros((40, 60), np.uint8), np.full((10, 20, 3), 255, np.uint8), "top-left", 2)
        >>> out.shape, out[1:13, 1:23].min(), out[20:, 30:].max()       # a BGR copy; the inset and its frame
        ((40, 60, 3), 255, 0)
        >>> place_inset(out, np.zeros((2, 2, 3), np.uint8), "middle")
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: corner must be top-left, top-right, bottom-left or bottom-right, got 'middle'
    """
    if corner not in INSET_CORNERS:
        raise InputError(f"corner must be {', '.join(INSET_CORNERS[:-1])} or {INSET_CORNERS[-1]}, got {corner!r}")
    frame = frame_bgr if frame_bgr.ndim == 3 else to_bgr(frame_bgr)
    h, w = inset.shape[:2]
    H, W = frame.shape[:2]
    if h + 2 * margin > H or w + 2 * margin > W:
        return frame  # frame too small for the inset: leave it untouched
    r0 = margin if corner.startswith("top") else H - margin - h
    c0 = margin if corner.endswith("left") else W - margin - w
    frame[r0 - 1:r0 + h + 1, c0 - 1:c0 + w + 1] = 255
    frame[r0:r0 + h, c0:c0 + w] = inset
    return frame


def _bench(width: int = 640, height: int = 480, frames: int = 60) -> None:
    """Print per-frame milliseconds of :meth:`Compositor.render` for each asset on a rendered face."""
    import torch

    from facelight_torch.render.assets import get_asset
    from facelight_torch.light.sh import project_directional
    from facelight_torch.face.tracking import Camera, render_mean_face, rotation_from_euler

    cam = Camera.for_frame(width, height)
    R = rotation_from_euler(25, 5)
    t = np.array([0.0, 0.0, -550.0])
    frame = render_mean_face(cam, R, t)
    d = torch.tensor([0.5, 0.5, 0.7], dtype=torch.float64)
    sh = project_directional(d / d.norm(), 2).expand(3, -1).numpy() * 1.2
    sh[:, 0] += 0.6
    with Compositor(width, height) as comp:
        for name in ("nose", "glasses", "cap"):
            a = get_asset(name)
            comp.render(frame, R, t, sh, a)  # first use: PRT (cached) and GL upload
            for shadow in (False, True):
                comp.shadow = shadow
                comp.render(frame, R, t, sh, a)  # first use: the shadow transfer (cached)
                ts, cpu, parts = [], [], []
                for i in range(frames):
                    Ri = rotation_from_euler(25 + 5 * np.sin(i / 5), 5)
                    t0, c0 = time.perf_counter(), time.process_time()
                    comp.render(frame, Ri, t, sh, a)
                    ts.append(time.perf_counter() - t0)
                    cpu.append(time.process_time() - c0)
                    parts.append(dict(comp.last_ms))
                p = {k: np.median([q[k] for q in parts]) for k in parts[0]}
                print(f"compositor {width}x{height} {name} ({a.num_vertices} vertices), shadow {'on ' if shadow else 'off'}:"
                      f" median {1e3 * np.median(ts):.2f} ms/frame, CPU {1e3 * np.mean(cpu):.2f} ms (shade "
                      f"{p['shade']:.2f}, GL draw+read {p['gl']:.2f}, shadow {p['shadow']:.2f}, composite "
                      f"{p['composite']:.2f})")


def _sleeps() -> int:
    """Voluntary context switches of the calling thread so far (Linux; 0 elsewhere): how often it blocked."""
    try:
        with open("/proc/thread-self/status") as f:
            return next(int(line.split()[1]) for line in f if line.startswith("voluntary_ctxt_switches"))
    except (OSError, StopIteration, ValueError):
        return 0


def _replay(run_dir: str, objects: list[str], pipelined: bool = False) -> None:
    """Replay a ``facelight demo`` run's poses and lights (``RUN/lighting.jsonl``) over the bundled recording's
    frames through :meth:`Compositor.render_into`: per object, wall and process CPU ms per frame (llvmpipe's
    threads included), proxy triangles drawn, and a hash of the composited frames (same pixels = same hash).

    ``pipelined``: in the video loop's order instead (:meth:`Compositor.submit` of frame n, then
    :meth:`Compositor.finish_into` of frame n - 1), and how often per frame the main thread blocked in ``submit``
    (voluntary context switches: waiting for llvmpipe); the hash is the same as the sequential replay's."""
    import hashlib

    import cv2

    from facelight_torch.errors import read_jsonl
    from facelight_torch.synth.recording import demo_video_path, load_recording_info

    info = load_recording_info()
    rows = read_jsonl(Path(run_dir) / "lighting.jsonl", "lighting file")
    cap = cv2.VideoCapture(str(demo_video_path()))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f)
    todo = [(r, f) for r, f in zip(rows, frames) if r.get("pose") and r.get("sh_head")]
    H, W = frames[0].shape[:2]
    with Compositor(W, H, focal=float(info["focal_px"]), gamma=float(info["gamma"])) as comp:
        for name in objects:
            a = load_asset(name)
            comp.prepare(a)
            wall, cpu, tris, h = [], [], [], hashlib.sha1()
            pending, blocked = None, 0
            for r, f in todo + [(None, None)]:
                t0, c0 = time.perf_counter(), time.process_time()
                if r is not None:
                    fr = f.copy()
                    pose = np.array(r["pose"]["rotation"]), np.array(r["pose"]["translation"])
                    if pipelined:
                        b0 = _sleeps()
                        comp.submit(*pose, np.array(r["sh_head"]), a)
                        blocked += _sleeps() - b0
                    else:
                        comp.render_into(fr, *pose, np.array(r["sh_head"]), a)
                        h.update(fr.tobytes())
                    tris.append(comp._proxy.drawn)
                if pipelined and pending is not None:
                    h.update(comp.finish_into(pending).tobytes())
                pending = fr if r is not None else None
                if r is not None or pipelined:
                    wall.append(time.perf_counter() - t0)
                    cpu.append(time.process_time() - c0)
            n = len(todo)
            print(f"replay {name}{' (pipelined)' if pipelined else ''}: {n} frames, wall median "
                  f"{1e3 * np.median(wall):.2f} ms, CPU mean {1e3 * np.sum(cpu) / n:.2f} ms per frame, proxy "
                  f"triangles mean {np.mean(tris):.0f}, " + (f"blocked in submit {blocked / n:.2f} times per frame, "
                                                            if pipelined else "") + f"frames sha1 {h.hexdigest()[:12]}")


if __name__ == "__main__":  # pragma: no cover
    import argparse

    ap = argparse.ArgumentParser(prog="python -m facelight_torch.render.compositor", description=__doc__.splitlines()[0])
    ap.add_argument("--bench", action="store_true")
    ap.add_argument("--bake", action="store_true", help=f"write the baked assets to {BAKED_PATH} (needs the SFM)")
    ap.add_argument("--demo", metavar="PNG", help="write a demo composite (all assets) to this file")
    ap.add_argument("--replay", metavar="RUN", help="replay a `facelight demo` run's poses and lights (RUN/lighting.jsonl) "
                    "over the bundled recording: ms per frame, proxy triangles, a hash of the frames")
    ap.add_argument("--objects", default="glasses,cap,nose", help="objects for --replay (comma separated)")
    ap.add_argument("--pipelined", action="store_true", help="--replay in the video loop's order (submit frame n, "
                    "then finish frame n - 1) and count how often submit blocked")
    args = ap.parse_args()
    if args.replay:
        _replay(args.replay, args.objects.split(","), pipelined=args.pipelined)
    if args.bake:
        print(f"wrote {bake_assets()}")
    if args.bench:
        _bench()
    if args.demo:
        import cv2

        import torch

        from facelight_torch.render.assets import get_asset
        from facelight_torch.light.sh import project_directional
        from facelight_torch.face.tracking import Camera, render_mean_face, rotation_from_euler

        cam = Camera.for_frame(480, 480)
        tiles = []
        d = torch.tensor([0.6, 0.5, 0.6], dtype=torch.float64)
        sh = project_directional(d / d.norm(), 2).expand(3, -1).numpy() * 1.5
        sh[:, 0] += 0.5
        with Compositor(480, 480) as comp:
            for yaw in (0, 40, -60):
                R, t = rotation_from_euler(yaw, 5), np.array([0.0, 10.0, -600.0])
                fr = render_mean_face(cam, R, t)
                row = [comp.render(fr, R, t, sh, get_asset(n)) for n in ("nose", "glasses", "cap")]
                row[0] = draw_light_inset(row[0], sh, height=48)
                tiles.append(np.concatenate(row, axis=1))
        cv2.imwrite(args.demo, np.concatenate(tiles, axis=0))
