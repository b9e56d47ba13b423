"""Coherent shadows: a virtual object darkens the real face where it blocks the estimated light.

Differential rendering on the head proxy (the SFM mean face + skull, posed like the tracked head). For each
asset, two transfers of the proxy's vertices are precomputed with :func:`facelight_torch.render.prt.compute_transfer`
(same rays, same seed): ``T_without`` (shadowed by the head itself) and ``T_with`` (shadowed by the head and the
object). Per frame, with the head-frame light E (3, K), the ratio per vertex and channel

    r = clamp((T_with . E + eps) / (T_without . E + eps), 0, 1),   eps = 2 % of the light's peak irradiance

(eps keeps barely lit vertices, whose ratio would be a quotient of two small noisy numbers, from being
darkened: a vertex that receives less than the eps cannot lose much of it in absolute terms)

is what the object takes away from the light reaching the face. E is the estimate with a Hann window over the
SH bands (:func:`shadow_light`): a band-limited single light rings, with a positive lobe opposite the light
(degree 2: 3 / (4 pi) of the peak), so a light from below would otherwise "shine" from above and the brim would
shade the forehead; the window makes the lobe vanish at the antipode. (The object itself is lit by the light
as estimated.) The face's pixels are then multiplied by ``1 - w (1 - r ** (1 / gamma))`` (the frame is display-encoded with ``gamma``, so a linear factor r is
``r ** (1 / gamma)`` on the pixel values). It never brightens (r <= 1). The weight w fades the layer out
where the proxy is no longer a good stand-in for the real face: over the last ``fade_mm`` before the face mask's
open boundary (static, per vertex) and at the proxy's silhouette seen from the camera (``smoothstep(0, 0.3,
n . v)`` per vertex and frame). Only the face mask's triangles receive the shadow; the rest of the frame is
unchanged. Receiver vertices enclosed by the object (under a cap's crown) take the transfers of the nearest
vertex that is not (:func:`_fill_enclosed`), so no ratio ~0 is interpolated across the contact line.

Rendering: one draw of the face mask (no MSAA; the layer is smooth) into a small viewport (``size``) that covers
the projected box of the shadowed triangles, depth-tested (the nose hides the cheek behind it), ratio computed
in the vertex shader from the PRT attributes and the light uniform, read back, upscaled (bilinear) to the box
and multiplied into the frame.

Example (the layer itself, ``ShadowLayer(st, 640, 480, focal=640.0).apply(frame_bgr, R_sfm, t, e_sfm, gamma)``,
needs the GL context the :class:`~facelight_torch.render.compositor.Compositor` owns; it draws it per frame):
    >>> from facelight_torch.render.compositor import load_asset
    >>> st = shadow_transfer(load_asset("cap"))                # cached on disk like every PRT
    >>> st.with_object.shape == st.without_object.shape == (len(st.vertices), 9)
    True
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from facelight_torch.errors import InputError
from facelight_torch.light.core import C1, Y00
from facelight_torch.light.sh_numpy import clamped_cosine_values
from facelight_torch.render.assets import Asset

__all__ = ["ShadowTransfer", "shadow_transfer", "receiver_mesh", "decimate_face", "shadow_light", "darken",
           "ShadowLayer", "SHADOW_VERTEX_SHADER", "FADE_MM"]

FADE_MM = 12.0  # the shadow fades out over this distance before the face mask's boundary
RECEIVER_FACES = 1500  # triangles of the decimated face mask that receives the shadow
SHADOW_RAYS = 1024  # rays per receiver vertex (offline, cached; 256 leave visible Monte Carlo blotches)
RATIO_EPS = 0.02  # of the light's peak irradiance, added to both sides of the ratio
ENCLOSED_FRAC = 0.02  # a receiver vertex with less DC transfer than this fraction of the head-only one is enclosed

SHADOW_VERTEX_SHADER = """#version 330 core
layout(location = 0) in vec3 position;
layout(location = 1) in vec3 normal;
layout(location = 2) in float weight;
layout(location = 3) in vec3 t_with[NT];
layout(location = LOC_WITHOUT) in vec3 t_without[NT];
uniform mat4 mvp;
uniform mat3 rot;
uniform vec3 trans;
uniform mat3 light[NT];
uniform float inv_gamma;
uniform vec3 eps;
out vec4 colour;
void main() {
    gl_Position = mvp * vec4(position, 1.0);
    vec3 iw = vec3(0.0);
    vec3 io = vec3(0.0);
    for (int i = 0; i < NT; ++i) {
        iw += light[i] * t_with[i];
        io += light[i] * t_without[i];
    }
    vec3 r = clamp((iw + eps) / max(io + eps, vec3(1e-12)), 0.0, 1.0);
    if (inv_gamma != 1.0) r = pow(r, vec3(inv_gamma));
    vec3 p = rot * position + trans;
    float facing = dot(normalize(rot * normal), normalize(-p));
    float w = weight * smoothstep(0.0, 0.3, facing);
    colour = vec4(w * (1.0 - r), 1.0);
}
"""


def darken(frame_bgr: np.ndarray, layer: np.ndarray, rows: slice, cols: slice) -> np.ndarray:
    """Darken ``frame_bgr`` (H, W, 3) uint8 in place by a layer of :meth:`ShadowLayer.collect` (h, w, 3) uint8
    BGR (255 = black) over its box: ``frame * (255 - layer) / 255`` rounded to nearest (``layer`` is turned
    into ``255 - layer`` in place); returns the frame. Needs no GL context. Not checked (the compositor's
    per-frame step, with the layer it has just read back).

    Example:
        >>> frame = np.full((4, 6, 3), 200, np.uint8)
        >>> layer = np.full((2, 3, 3), 255 // 2, np.uint8)               # half black over rows 1-2, cols 2-4
        >>> darken(frame, layer, slice(1, 3), slice(2, 5))[:, :, 0]
        array([[200, 200, 200, 200, 200, 200],
               [200, 200, 100, 100, 100, 200],
               [200, 200, 100, 100, 100, 200],
               [200, 200, 200, 200, 200, 200]], dtype=uint8)
    """
    import cv2

    region = frame_bgr[rows, cols]  # a view: cv2 writes into the frame
    keep = cv2.bitwise_not(layer, dst=layer)  # 255 - a (255 = unchanged), in place
    cv2.multiply(region, keep, dst=region, scale=1.0 / 255.0)  # rounds to nearest
    return frame_bgr


def shadow_light(sh: np.ndarray) -> np.ndarray:
    """The light the shadow uses: (3, K) SH with band l scaled by the Hann window ``(1 + cos(pi l / (L + 1))) / 2``
    (L = the degree of K). For degree 2: bands x (1, 0.75, 0.25), which makes a delta light's band-limited
    radiance 0 at the antipode (``1 - 3 w1 + 5 w2 = 0``).

    Example:
        >>> shadow_light(np.ones((3, 9)))[0]
        array([1.  , 0.75, 0.75, 0.75, 0.25, 0.25, 0.25, 0.25, 0.25])
    """
    s = np.asarray(sh, np.float64)
    K = s.shape[-1]
    L = int(round(math.sqrt(K))) - 1
    if (L + 1) ** 2 != K:
        raise InputError(f"light must have (L + 1)^2 SH coefficients, got {K}")
    band = np.floor(np.sqrt(np.arange(K))).astype(int)
    return s * (0.5 * (1.0 + np.cos(math.pi * band / (L + 1))))


def peak_irradiance(sh: np.ndarray) -> np.ndarray:
    """(3,) upper estimate of the unshadowed irradiance of a light (3, K) over all normals, bands 0 and 1:
    ``pi Y00 E_0 + (2 pi / 3) sqrt(3 / (4 pi)) |E_1|`` (the maximum of the clamped-cosine convolution of those
    bands). Not checked (:meth:`ShadowLayer.submit` calls it per frame).

    Example:
        >>> peak_irradiance(np.array([[np.sqrt(4 * np.pi), 0.0, 0.0, 0.0]] * 3))     # uniform radiance 1: pi
        array([3.14159265, 3.14159265, 3.14159265])
    """
    s = np.asarray(sh, np.float64)
    a = clamped_cosine_values(1)
    e1 = np.linalg.norm(s[:, 1:4], axis=1) if s.shape[1] >= 4 else 0.0
    return a[0] * Y00 * s[:, 0] + a[1] * C1 * e1


@dataclass
class ShadowTransfer:
    """The head proxy's transfer with and without one object (the proxy's SFM frame, mm).

    Attributes:
        name: the asset's name.
        vertices, normals: (V, 3) float32 of the receiver (the head proxy's face mask, decimated by
            :func:`decimate_face`); faces: (F, 3) int32, its triangles that can receive the shadow (at least one
            vertex darkened by the object).
        with_object, without_object: (V, K) float32 PRT of the receiver shadowed by head + object / head only.
        weight: (V,) float32 static fade (0 at the face mask's boundary, 1 inside).

    Example: :func:`shadow_transfer` makes one (the module docstring, with the Surrey Face Model installed).
    """

    name: str
    vertices: np.ndarray
    normals: np.ndarray
    faces: np.ndarray
    with_object: np.ndarray
    without_object: np.ndarray
    weight: np.ndarray


def receiver_mesh() -> tuple[np.ndarray, np.ndarray, int]:
    """The head proxy as shadow receiver: (vertices (V, 3) float32, faces (F, 3) int32, number of face-mask
    vertices (the first ones)). The SFM mean + skull when the SFM is installed, else the bundled coarse proxy
    (FaceMesh template (468 vertices) on the SFM mean, FaceMesh's tessellation, + skull: ``compositor._coarse_occluder``).

    Example:
        >>> v, f, n_face = receiver_mesh()
        >>> v.shape[1], f.shape[1], 0 < n_face < len(v), str(v.dtype), str(f.dtype)
        (3, 3, True, 'float32', 'int32')
    """
    from facelight_torch.errors import FacelightError
    from facelight_torch.render.assets import head_proxy

    try:
        hp = head_proxy()
        return hp.vertices, hp.faces, int(hp.num_face_vertices)
    except (FacelightError, OSError):
        from facelight_torch.face.tracking import load_template
        from facelight_torch.render.compositor import baked_occluder

        v, f = baked_occluder()
        return v, f, int(len(load_template()))


def decimate_face(vertices: np.ndarray, faces: np.ndarray, n_face: int, target: int = RECEIVER_FACES,
                  cache: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The face mask of a receiver (its first ``n_face`` vertices and their triangles), decimated to about
    ``target`` triangles by quadric edge collapse (``fast_simplification`` through trimesh): (vertices (V', 3)
    float32, faces (F', 3) int32). The layer is smooth, and llvmpipe spends ~0.4 us per triangle: the SFM's 6736
    mask triangles would cost ~2.5 ms, 1500 cost ~0.6 ms. Without ``fast_simplification`` the mask is returned
    as it is (slower, same picture up to the decimation's ~1 mm). The result is kept in the disk cache
    (:func:`facelight_torch.render.prt.cached_arrays`; ``cache=False`` recomputes), so later runs import
    neither trimesh nor scipy. :class:`~facelight_torch.errors.InputError` unless ``vertices`` is (V, 3) and
    ``faces`` (F, 3).

    Example:
        >>> v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [5, 5, 5]])     # the last is not the mask's
        >>> decimate_face(v, np.array([[0, 1, 2], [1, 3, 2], [2, 3, 4]]), n_face=4, cache=False)[1]   # 2 <= target
        array([[0, 1, 2],
               [1, 3, 2]], dtype=int32)
    """
    from facelight_torch.render.prt import cached_arrays, library_version

    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise InputError(f"receiver mesh must be vertices (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    v = v[:n_face]
    f = f[(f < n_face).all(axis=1)]

    def build():
        import trimesh

        m = trimesh.Trimesh(v, f, process=False)
        if len(f) > target:
            try:
                m = m.simplify_quadric_decimation(face_count=int(target))
            except ImportError:  # pragma: no cover - fast-simplification is a dependency
                pass
        return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32)

    if not cache:
        return build()
    key = (v, f, int(target), library_version("trimesh"), library_version("fast_simplification"))
    return cached_arrays("decimated-face", key, build)


def _boundary_fade(v: np.ndarray, f_face: np.ndarray, n_face: int, fade_mm: float) -> np.ndarray:
    """(V,) weight: smoothstep(0, fade_mm, distance to the nearest boundary vertex of the face mask); 0 off it."""
    from scipy.spatial import cKDTree

    e = np.sort(np.concatenate([f_face[:, [0, 1]], f_face[:, [1, 2]], f_face[:, [2, 0]]]), axis=1)
    uniq, cnt = np.unique(e, axis=0, return_counts=True)
    border = np.unique(uniq[cnt == 1])
    w = np.zeros(len(v), np.float32)
    if len(border) == 0:
        w[:n_face] = 1.0
        return w
    d, _ = cKDTree(v[border]).query(v[:n_face])
    x = np.clip(d / fade_mm, 0.0, 1.0)
    w[:n_face] = x * x * (3.0 - 2.0 * x)
    return w


def _fill_enclosed(v: np.ndarray, t_w: np.ndarray, t_wo: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Receiver vertices enclosed by the object (under a cap's crown: unshadowed DC transfer below
    ``ENCLOSED_FRAC`` of the head-only one) are never seen, but a triangle from one of them to a visible vertex
    crosses the object's contact line, and its ratio (~0) would be interpolated into the visible face there (a
    dark band under the brim for every light). They take both transfers of the nearest vertex that is not
    enclosed, so the ratio at the contact line is the visible side's. Returns new (t_w, t_wo) (V, K)."""
    from scipy.spatial import cKDTree

    enclosed = t_w[:, 0] <= ENCLOSED_FRAC * np.maximum(t_wo[:, 0], 0.0)
    if not enclosed.any() or enclosed.all():
        return t_w, t_wo
    free = np.nonzero(~enclosed)[0]
    _, j = cKDTree(v[free]).query(v[enclosed])
    t_w, t_wo = t_w.copy(), t_wo.copy()
    t_w[enclosed], t_wo[enclosed] = t_w[free[j]], t_wo[free[j]]
    return t_w, t_wo


def shadow_transfer(asset: Asset, degree: int = 2, rays: int = SHADOW_RAYS, seed: int = 0,
                    receiver: tuple[np.ndarray, np.ndarray, int] | None = None, fade_mm: float = FADE_MM,
                    cache: bool = True) -> ShadowTransfer:
    """Precompute the receiver's transfer with and without ``asset`` as occluder (both cached on disk).

    Args:
        asset: the object (its mesh casts the shadow).
        degree, rays, seed: of :func:`facelight_torch.render.prt.compute_transfer` (one seed: the same rays
            for both, so a vertex the object does not shadow has exactly ratio 1).
        receiver: (vertices (V, 3) mm, faces (F, 3) int, number of face-mask vertices); default
            :func:`receiver_mesh`.
        fade_mm: width of the fade before the mask's boundary.

    Returns:
        :class:`ShadowTransfer` (faces: only the mask triangles the object darkens for some light).
    """
    from facelight_torch.render.prt import cached_arrays, compute_transfer, library_version, vertex_normals

    rv, rf, n_face = receiver if receiver is not None else receiver_mesh()
    rv = np.asarray(rv, np.float32)
    rf = np.asarray(rf, np.int64)
    if not 0 < n_face <= len(rv):
        raise InputError(f"receiver: number of face vertices must be in 1..{len(rv)}, got {n_face}")
    v, f = decimate_face(rv, rf, n_face, cache=cache)
    rest = rf[(rf >= n_face).all(axis=1)] - n_face  # the skull: an occluder, receives nothing
    head_rest = [(rv[n_face:], rest)] if len(rest) else []
    n = vertex_normals(v, f)
    kw = dict(degree=degree, rays=rays, seed=seed, cache=cache)
    t_wo = compute_transfer(v, f, n, occluders=head_rest, **kw)
    t_w = compute_transfer(v, f, n, occluders=head_rest + [(asset.vertices, asset.faces)], **kw)
    # the two nearest-neighbour steps (scipy cKDTree) are cached too: later runs do not import scipy
    def fade():
        return (_boundary_fade(v.astype(np.float64), f, len(v), float(fade_mm)),)

    def fill():
        return _fill_enclosed(v, t_w, t_wo)

    scipy_v = library_version("scipy")
    weight = cached_arrays("boundary-fade", (v, f, float(fade_mm), scipy_v), fade)[0] if cache else fade()[0]
    # a vertex can be darkened iff the object blocked one of its rays (same rays: the transfers differ)
    touched = np.abs(t_w - t_wo).max(axis=1) > 0
    t_w, t_wo = cached_arrays("fill-enclosed", (v, t_w, t_wo, scipy_v), fill) if cache else fill()
    keep = touched[f].any(axis=1) & (weight[f].max(axis=1) > 0)
    return ShadowTransfer(asset.name, v, n, f[keep].astype(np.int32), t_w, t_wo, weight)


class ShadowLayer:
    """Draws a :class:`ShadowTransfer` as a multiplicative layer into frames (needs a current GL context: the
    :class:`~facelight_torch.render.compositor.Compositor` makes and owns it).

    Args:
        st: the precomputed transfers.
        width, height, focal: the frame's size and focal length (pixels).
        size: side of the square viewport (pixels) the layer is rendered at before upscaling.
        znear, zfar: clip planes (mm).

    No example: it draws with OpenGL in the compositor's context (tested with a real context in
    ``tests/test_shadow.py``; :func:`darken` is its frame step, with an example).
    """

    def __init__(self, st: ShadowTransfer, width: int, height: int, focal: float, size: int = 128,
                 znear: float = 10.0, zfar: float = 1e4) -> None:
        from facelight_torch.render import gl as GL

        from facelight_torch.render.prt_gl import (COLOUR_FRAGMENT_SHADER, Framebuffer, MeshBuffers, blocks_of,
                                                   link_program, vertex_cache_order)

        self.st, self.width, self.height, self.focal = st, int(width), int(height), float(focal)
        self.znear, self.zfar = float(znear), float(zfar)
        self.K = st.with_object.shape[1]
        nt = blocks_of(self.K)
        src = SHADOW_VERTEX_SHADER.replace("LOC_WITHOUT", str(3 + nt)).replace("NT", str(nt))
        self._prog = link_program(src, COLOUR_FRAGMENT_SHADER)
        self._loc = {k: GL.glGetUniformLocation(self._prog, k)
                     for k in ("mvp", "rot", "trans", "light", "inv_gamma", "eps")}

        def blocks(T: np.ndarray) -> np.ndarray:
            b = np.zeros((T.shape[0], 3 * nt), np.float32)
            b[:, : self.K] = T
            return b.reshape(-1, nt, 3)

        self.empty = len(st.faces) == 0
        used = np.unique(st.faces) if not self.empty else np.zeros(0, np.int64)
        self._mesh = None
        if not self.empty:
            # drawn in an order kind to llvmpipe's vertex cache (vertex_cache_order: each vertex shaded ~once)
            u, faces = vertex_cache_order(st.vertices, st.faces)
            self._mesh = MeshBuffers([(0, st.vertices[u]), (1, st.normals[u]), (2, st.weight[u, None]),
                                      (3, blocks(st.with_object[u])), (3 + nt, blocks(st.without_object[u]))], faces)
            p = st.vertices[used].astype(np.float64)
            lo, hi = p.min(0), p.max(0)
            self._bbox = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                   for z in (lo[2], hi[2])])
        self.size = int(size)
        self._fb = Framebuffer(self.size, self.size, samples=0)
        self._fbs = [self._fb, None]  # slot 1: a second frame queued before the first is collected
        self._light = np.zeros((nt, 3, 3), np.float32)
        self._window = shadow_light(np.ones((1, self.K)))[0]  # (K,) the Hann window of :func:`shadow_light`
        self._pose = np.eye(4)
        self._pending: list[tuple | None] = [None, None]  # per slot: the queued draw's viewport and frame box
        self.last_ms = 0.0

    def _box(self, R: np.ndarray, t: np.ndarray) -> tuple[int, int, int, int] | None:
        p = self._bbox @ R.T + t
        if np.any(p[:, 2] > -self.znear):
            return None  # the face reaches behind the near plane: no shadow (a degenerate frame)
        from facelight_torch.render.prt_gl import pixel_box

        r0, r1, c0, c1 = pixel_box(p, self.focal, self.width, self.height, margin=1)
        if c1 - c0 < 2 or r1 - r0 < 2:
            return None
        return r0, r1, c0, c1

    def attenuation(self, R: np.ndarray, t: np.ndarray, e_head: np.ndarray, gamma: float | None = None
                    ) -> tuple[np.ndarray | None, tuple[slice, slice]]:
        """The layer ``a`` = w (1 - r^(1/gamma)) as (h, w, 3) uint8 **BGR** (255 = black) over the frame box
        (rows, cols) it covers, or (None, empty slices) when nothing is shadowed in view."""
        self.submit(R, t, e_head, gamma)
        return self.collect()

    def submit(self, R: np.ndarray, t: np.ndarray, e_head: np.ndarray, gamma: float | None = None,
               slot: int = 0) -> None:
        """Queue the layer's drawing (see :meth:`attenuation`; ``R`` (3, 3), ``t`` (3,), ``e_head`` (3, K)) into
        ``slot``'s framebuffer (0 or 1) without waiting for it; :meth:`collect` reads it back. The caller may do
        other work in between while the GL driver's threads rasterise."""
        self._pending[slot] = None
        if self.empty:
            return
        box = self._box(R, t)
        if box is None:
            return
        from facelight_torch.render import gl as GL

        from facelight_torch.render.prt_gl import begin_draw, box_projection, pack_light, uniform_matrix

        r0, r1, c0, c1 = box
        h, w = r1 - r0, c1 - c0
        s = min(1.0, self.size / w, self.size / h)
        rw, rh = min(self.size, max(2, int(math.ceil(w * s)))), min(self.size, max(2, int(math.ceil(h * s))))
        sx, sy = rw / w, rh / h  # exact fit of the box onto the viewport (the layer is resized back)
        P = box_projection(self.focal, self.width, self.height, box, sx, sy, rw, rh, self.znear, self.zfar)
        M = self._pose
        M[:3, :3], M[:3, 3] = R, t
        mvp = (P @ M).astype(np.float32)
        e = np.asarray(e_head, np.float64)[:, : self.K] * self._window  # = shadow_light(e_head), window kept
        pack_light(e, self.K, out=self._light)
        eps = RATIO_EPS * np.maximum(peak_irradiance(e), 1e-9)
        if self._fbs[slot] is None:
            from facelight_torch.render.prt_gl import Framebuffer

            self._fbs[slot] = Framebuffer(self.size, self.size, samples=0)
        fb = self._fbs[slot]
        begin_draw(fb, rw, rh, self._prog, self._loc, mvp, self._light, gamma)
        GL.glEnable(GL.GL_CULL_FACE)
        GL.glCullFace(GL.GL_BACK)
        uniform_matrix(self._loc["rot"], R)
        GL.glUniform3f(self._loc["trans"], *map(float, t))
        GL.glUniform3f(self._loc["eps"], *map(float, eps))
        self._mesh.draw()
        GL.glUseProgram(0)
        fb.resolve_box(rw, rh)
        self._pending[slot] = (rw, rh, w, h, r0, r1, c0, c1)

    def collect(self, slot: int = 0) -> tuple[np.ndarray | None, tuple[slice, slice]]:
        """Read back the layer queued by :meth:`submit` into ``slot``: (h, w, 3) uint8 BGR over the frame box
        (rows, cols), as :meth:`attenuation` returns it, or (None, empty slices)."""
        if self._pending[slot] is None:
            return None, (slice(0, 0), slice(0, 0))
        import cv2

        rw, rh, w, h, r0, r1, c0, c1 = self._pending[slot]
        self._pending[slot] = None
        rgba = self._fbs[slot].read(rw, rh, resolved=True, flip=False)  # bottom row first
        bgr = cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGR)  # one SIMD pass (numpy's channel reversal cost ~8x more)
        cv2.flip(bgr, 0, dst=bgr)  # top row first
        a = cv2.resize(bgr, (w, h), interpolation=cv2.INTER_LINEAR)
        return a, (slice(r0, r1), slice(c0, c1))

    def apply(self, frame_bgr: np.ndarray, R: np.ndarray, t: np.ndarray, e_head: np.ndarray,
              gamma: float | None = None) -> np.ndarray:
        """Darken ``frame_bgr`` (H, W, 3) uint8 in place by the object's shadow; returns it. ``R``, ``t``: the
        receiver's pose, i.e. the SFM-frame pose ``head_frame.sfm_pose(R_head)``; ``e_head``: the light (3, K)
        in that same (SFM) frame, ``head_frame.sh_sfm_from_head(sh_head)``."""
        t0 = time.perf_counter()
        self.submit(R, t, e_head, gamma)
        self.apply_pending(frame_bgr)
        self.last_ms = 1e3 * (time.perf_counter() - t0)
        return frame_bgr

    def apply_pending(self, frame_bgr: np.ndarray, slot: int = 0) -> np.ndarray:
        """Darken ``frame_bgr`` (H, W, 3) uint8 in place by the layer queued by :meth:`submit` into ``slot``
        (nothing if none); returns it."""
        a, (rs, cs) = self.collect(slot)
        if a is not None:
            darken(frame_bgr, a, rs, cs)
        return frame_bgr

    def delete(self) -> None:
        """Free the layer's GL objects (mesh buffers, framebuffers, program) in the current context."""
        from facelight_torch.render import gl as GL

        if self._mesh is not None:
            self._mesh.delete()
        for fb in self._fbs:
            if fb is not None:
                fb.delete()
        GL.glDeleteProgram(self._prog)
