"""Virtual objects to light (a clown nose, glasses, a cap) and the head proxy that occludes and shadows them.

Everything is built by code from simple parametric parts (spheres, swept tubes, slabs, an ellipsoid dome), in the
Surrey Face Model (SFM) head frame: millimetres, x = the face's left (image right for a frontal face), y = up,
z = out of the face. The objects are anchored to SFM mean-face vertices: the nose tip (max-z vertex), eye corners
and eyebrows (ibug ids mapped to SFM vertices by ``ibug_to_sfm.txt``), and the side of the face mask.

Head proxy: the SFM mean face is only a mask (no back of the head). :func:`head_proxy` adds an ellipsoid skull
behind it, sized so that it stays behind the mask everywhere (no mask vertex is inside it) and reaches back to
z = -210 mm: together they occlude the temples of the glasses and the back of the cap in the compositor, and they
shadow the objects in the PRT (:meth:`Asset.transfer`).

Every asset has per-vertex analytic normals (faces are wound to agree with them) and a per-vertex albedo in
[0, 1] (shading = albedo * (T . E), see :mod:`facelight_torch.render.prt`).

Example:
    >>> a = get_asset("glasses")
    >>> a.vertices.shape[1], a.albedo.shape[1]     # (V, 3) mm, (V, 3) RGB
    (3, 3)
    >>> T = a.transfer(degree=2, rays=256)         # (V, 9), shadowed by the head proxy, cached on disk
    >>> T.shape == (len(a.vertices), 9)
    True
"""
from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from facelight_torch.errors import FacelightError, ModelFileError

__all__ = [
    "Asset",
    "ASSET_NAMES",
    "get_asset",
    "head_proxy",
    "HeadProxy",
    "FaceAnchors",
    "face_anchors",
    "parse_ibug_to_sfm",
    "SKULL_CENTER",
    "SKULL_RADII",
]

ASSET_NAMES = ("nose", "glasses", "cap")

# Ellipsoid skull behind the SFM mean mask (mm): every mean-face vertex is outside it (checked in head_proxy),
# front at z = -30 (behind the eyes), back at z = -210, top at y = 165.
SKULL_CENTER = np.array([0.0, 30.0, -120.0])
SKULL_RADII = np.array([72.0, 135.0, 90.0])


class AssetError(FacelightError, KeyError):
    """Unknown asset name; the message lists the available ones."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


# ----------------------------------------------------------------------------------------------------------------
# data


@dataclass
class Asset:
    """A virtual object in the SFM head frame (mm).

    Attributes:
        name: "nose", "glasses" or "cap".
        vertices: (V, 3) float32 positions.
        faces: (F, 3) int32 triangles, counter-clockwise seen from outside.
        normals: (V, 3) float32 unit normals.
        albedo: (V, 3) float32 RGB in [0, 1].
        anchors: named points (3,) the asset was placed at (for checks and debugging).
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    albedo: np.ndarray
    anchors: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    def trimesh(self):
        """The mesh as a ``trimesh.Trimesh`` (not processed: vertex order kept)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, vertex_normals=self.normals, process=False)

    def transfer(self, degree: int = 2, rays: int = 256, seed: int = 0, with_head: bool = True,
                 cache: bool = True) -> np.ndarray:
        """PRT (V, K) float32 of the asset, self-shadowed and (by default) shadowed by :func:`head_proxy`."""
        from facelight_torch.render.prt import compute_transfer

        occ = [(head_proxy().vertices, head_proxy().faces)] if with_head else []
        return compute_transfer(self.vertices, self.faces, self.normals, occluders=occ, degree=degree, rays=rays,
                                seed=seed, cache=cache)


@dataclass
class HeadProxy:
    """Occluder of the head: SFM mean face + ellipsoid skull, one mesh (mm, head frame).

    ``vertices`` (V, 3) float32, ``faces`` (F, 3) int32, ``num_face_vertices``: the first vertices are the mask's.
    """

    vertices: np.ndarray
    faces: np.ndarray
    num_face_vertices: int


@dataclass
class FaceAnchors:
    """Points of the SFM mean face used to place objects (mm, head frame, each (3,) float64)."""

    nose_tip: np.ndarray
    nose_bridge: np.ndarray
    right_eye: np.ndarray  # subject's right = image left = -x
    left_eye: np.ndarray
    right_eye_outer: np.ndarray
    left_eye_outer: np.ndarray
    right_brow_outer: np.ndarray
    left_brow_outer: np.ndarray
    brow_mid: np.ndarray
    chin: np.ndarray


# ----------------------------------------------------------------------------------------------------------------
# the face model side


def parse_ibug_to_sfm(path: str | os.PathLike) -> dict[int, int]:
    """ibug 68-landmark id (1-based) -> SFM vertex id, from eos' ``ibug_to_sfm.txt`` (TOML).

    Example:
        >>> parse_ibug_to_sfm(shared / "facemodels" / "sfm" / "ibug_to_sfm.txt")[31]        # nose tip
        114
    """
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ModelFileError(f"{p}: ibug-to-SFM landmark mapping not found (it ships with the SFM in eos' share/)") from None
    except (tomllib.TOMLDecodeError, OSError) as e:
        raise ModelFileError(f"{p}: cannot parse the ibug-to-SFM mapping: {e}") from None
    table = data.get("landmark_mappings")
    if not isinstance(table, dict) or not table:
        raise ModelFileError(f"{p}: no [landmark_mappings] table")
    out = {}
    for k, v in table.items():
        try:
            out[int(k)] = int(v)
        except (TypeError, ValueError):
            raise ModelFileError(f"{p}: bad mapping {k!r} = {v!r} (expected integers)") from None
    return out


@lru_cache(maxsize=1)
def _mean_face() -> tuple[np.ndarray, np.ndarray, dict[int, int]]:
    """SFM mean (V, 3) float64, triangles (F, 3) int64 and the ibug -> SFM vertex map; kept in the disk cache
    (keyed by the model files' size and modification time) so that the video loop's start-up loads neither
    eos nor the PCA basis."""
    from facelight_torch.render.prt import cached_arrays
    from facelight_torch.synth.facemodel import FaceModel, default_model_dir

    def build():
        fm = FaceModel.load()
        mapping = parse_ibug_to_sfm(fm.path / "ibug_to_sfm.txt")
        bad = [v for v in mapping.values() if not 0 <= v < fm.num_vertices]
        if bad:
            raise ModelFileError(f"{fm.path / 'ibug_to_sfm.txt'}: vertex ids {bad[:5]} out of range "
                                 f"0..{fm.num_vertices - 1}")
        ids = np.array(sorted(mapping), np.int64)
        return (fm.mean.astype(np.float64), fm.triangles.astype(np.int64), ids,
                np.array([mapping[i] for i in ids], np.int64))

    d = default_model_dir()
    try:
        key = tuple((n, st.st_size, st.st_mtime_ns) for n in ("sfm_shape_3448.bin", "ibug_to_sfm.txt")
                    for st in [(d / n).stat()])
    except OSError:
        key = None
    mean, tris, ids, verts = build() if key is None else cached_arrays("sfm-mean-face", (str(d.resolve()), key), build)
    return mean, tris, dict(zip(ids.tolist(), verts.tolist()))


@lru_cache(maxsize=1)
def face_anchors() -> FaceAnchors:
    """Anchor points of the SFM mean face (nose tip = max-z vertex; the rest from ibug ids)."""
    mean, _, ib = _mean_face()

    def at(*ids: int) -> np.ndarray:
        missing = [i for i in ids if i not in ib]
        if missing:
            raise ModelFileError(f"ibug_to_sfm.txt: ibug landmarks {missing} are not mapped")
        return mean[[ib[i] for i in ids]].mean(axis=0)

    return FaceAnchors(
        nose_tip=mean[int(np.argmax(mean[:, 2]))].copy(),
        nose_bridge=at(28),
        right_eye=at(37, 38, 39, 40, 41, 42),
        left_eye=at(43, 44, 45, 46, 47, 48),
        right_eye_outer=at(37),
        left_eye_outer=at(46),
        right_brow_outer=at(18),
        left_brow_outer=at(27),
        brow_mid=at(20, 25),
        chin=at(9),
    )


@lru_cache(maxsize=1)
def head_proxy() -> HeadProxy:
    """SFM mean face + ellipsoid skull (see module doc), merged into one mesh."""
    mean, tris, _ = _mean_face()
    e = (((mean - SKULL_CENTER) / SKULL_RADII) ** 2).sum(axis=1)
    if e.min() < 1.0:  # the constants were fitted to the SFM mean; a different model would need a refit
        raise ModelFileError(f"skull ellipsoid pokes through the face mask ({int((e < 1).sum())} mask vertices inside)")
    sv, sf, _ = _ellipsoid(SKULL_CENTER, SKULL_RADII, subdivisions=3)
    v = np.concatenate([mean, sv]).astype(np.float32)
    f = np.concatenate([tris, sf + len(mean)]).astype(np.int32)
    return HeadProxy(v, f, len(mean))


# ----------------------------------------------------------------------------------------------------------------
# parametric parts: each returns vertices (V, 3), faces (F, 3), normals (V, 3), faces wound to agree with normals


def _orient(v: np.ndarray, f: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Flip faces whose geometric normal disagrees with the mean of their vertex normals."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    bad = (fn * n[f].sum(axis=1)).sum(axis=1) < 0
    f = f.copy()
    f[bad] = f[bad][:, ::-1]
    return f


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-12)


def _unit_icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """trimesh's unit icosphere (vertices (V, 3) float64, faces (F, 3) int64), kept in the disk cache so that
    later runs do not import trimesh (:func:`facelight_torch.render.prt.cached_arrays`)."""
    from facelight_torch.render.prt import cached_arrays, library_version

    def build():
        import trimesh

        s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
        return np.asarray(s.vertices, np.float64), np.asarray(s.faces, np.int64)

    return cached_arrays("icosphere", (int(subdivisions), library_version("trimesh")), build)


def _ellipsoid(center, radii, subdivisions: int = 3):
    u, f = _unit_icosphere(subdivisions)
    v = u * radii + center
    n = _unit(u / radii)  # normal of an ellipsoid: gradient (x / a^2, ...)
    return v, _orient(v, f, n), n


def _grid_faces(rows: int, cols: int, closed_cols: bool, offset: int = 0) -> np.ndarray:
    """Quads of a (rows, cols) vertex grid as triangles; columns wrap when ``closed_cols``."""
    faces = []
    cmax = cols if closed_cols else cols - 1
    for i in range(rows - 1):
        for j in range(cmax):
            a = i * cols + j
            b = i * cols + (j + 1) % cols
            c = (i + 1) * cols + j
            d = (i + 1) * cols + (j + 1) % cols
            faces += [(a, c, b), (b, c, d)]
    return np.asarray(faces, np.int64) + offset


def _tube(path: np.ndarray, radius: float, sides: int = 10, closed: bool = False):
    """A tube of circular section swept along a polyline (P, 3) with parallel-transported frames; open tubes
    get flat end caps."""
    p = np.asarray(path, np.float64)
    P = len(p)
    if closed:
        t = _unit(np.roll(p, -1, axis=0) - np.roll(p, 1, axis=0))
    else:
        t = np.gradient(p, axis=0)
        t = _unit(t)
    ref = np.array([0.0, 0.0, 1.0]) if abs(t[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    n1 = np.zeros_like(p)
    n1[0] = _unit(np.cross(t[0], ref))
    for i in range(1, P):  # parallel transport
        q = n1[i - 1] - np.dot(n1[i - 1], t[i]) * t[i]
        n1[i] = _unit(q)
    n2 = np.cross(t, n1)
    a = np.linspace(0, 2 * math.pi, sides, endpoint=False)
    radial = np.cos(a)[None, :, None] * n1[:, None, :] + np.sin(a)[None, :, None] * n2[:, None, :]  # (P, S, 3)
    v = (p[:, None, :] + radius * radial).reshape(-1, 3)
    n = radial.reshape(-1, 3)
    if closed:
        f = _grid_faces(P + 1, sides, True)
        f = np.where(f >= P * sides, f - P * sides, f)  # wrap the last ring onto the first
    else:
        f = _grid_faces(P, sides, True)
    f = _orient(v, f, n)
    if not closed:  # end caps with their own vertices (sharp edge)
        parts_v, parts_f, parts_n = [v], [f], [n]
        base = len(v)
        for i, sgn in ((0, -1.0), (P - 1, 1.0)):
            ring = v.reshape(P, sides, 3)[i]
            cv = np.concatenate([ring, p[i:i + 1]])
            cn = np.repeat(sgn * t[i:i + 1], sides + 1, axis=0)
            cf = np.array([(sides, j, (j + 1) % sides) for j in range(sides)], np.int64)
            parts_v.append(cv)
            parts_n.append(cn)
            parts_f.append(_orient(cv, cf, cn) + base)
            base += sides + 1
        v, f, n = np.concatenate(parts_v), np.concatenate(parts_f), np.concatenate(parts_n)
    return v, f, n


def _strip_slab(inner: np.ndarray, outer: np.ndarray, thickness: float, up_hint: np.ndarray, rings: int = 4):
    """A thin slab between two matching curves (P, 3) (top/bottom with separate vertices for sharp edges,
    plus a rim around the outline). ``up_hint`` picks which side is the top."""
    inner, outer = np.asarray(inner, np.float64), np.asarray(outer, np.float64)
    P = len(inner)
    s = np.linspace(0, 1, rings)[:, None, None]
    mid = (1 - s) * inner[None] + s * outer[None]  # (R, P, 3)
    fa = _grid_faces(rings, P, False)
    # surface normal from the grid
    du = np.gradient(mid, axis=1)
    dv = np.gradient(mid, axis=0)
    up = _unit(np.cross(du, dv)).reshape(-1, 3)
    if (up @ up_hint).mean() < 0:
        up = -up
    flat = mid.reshape(-1, 3)
    top, bot = flat + 0.5 * thickness * up, flat - 0.5 * thickness * up
    parts = [(top, _orient(top, fa, up), up), (bot, _orient(bot, fa, -up), -up)]
    # rim: the boundary loop of the grid, extruded across the thickness
    grid_ids = np.arange(rings * P).reshape(rings, P)
    loop = np.concatenate([grid_ids[0], grid_ids[1:, -1], grid_ids[-1, ::-1][1:], grid_ids[::-1, 0][1:-1]])
    lp = flat[loop]
    lu = up[loop]
    centre = flat.mean(axis=0)
    side_v = np.concatenate([lp + 0.5 * thickness * lu, lp - 0.5 * thickness * lu])
    tang = _unit(np.roll(lp, -1, axis=0) - np.roll(lp, 1, axis=0))
    out_n = _unit(np.cross(tang, lu))
    if ((lp - centre) * out_n).sum() < 0:
        out_n = -out_n
    side_n = np.concatenate([out_n, out_n])
    L = len(loop)
    side_f = []
    for j in range(L):
        a, b = j, (j + 1) % L
        side_f += [(a, b, a + L), (b, b + L, a + L)]
    side_f = np.asarray(side_f, np.int64)
    parts.append((side_v, _orient(side_v, side_f, side_n), side_n))
    return _merge(parts)


def _disc_slab(center: np.ndarray, ex: np.ndarray, ey: np.ndarray, rx: float, ry: float, thickness: float,
               segments: int = 48):
    """An elliptical disc of semi-axes (rx, ry) in the plane spanned by unit ex, ey, of the given thickness:
    two flat fans and a side band, each with its own vertices (sharp edges)."""
    a = np.linspace(0, 2 * math.pi, segments, endpoint=False)
    nz = _unit(np.cross(ex, ey))
    ring = center + rx * np.cos(a)[:, None] * ex + ry * np.sin(a)[:, None] * ey
    parts = []
    for sgn in (1.0, -1.0):
        off = 0.5 * thickness * sgn * nz
        v = np.concatenate([ring + off, (center + off)[None]])
        n = np.repeat(sgn * nz[None], segments + 1, axis=0)
        f = np.array([(segments, j, (j + 1) % segments) for j in range(segments)], np.int64)
        parts.append((v, _orient(v, f, n), n))
    side_v = np.concatenate([ring + 0.5 * thickness * nz, ring - 0.5 * thickness * nz])
    radial = _unit(np.cos(a)[:, None] * ex / rx + np.sin(a)[:, None] * ey / ry)
    side_n = np.concatenate([radial, radial])
    side_f = _grid_faces(2, segments, True)
    parts.append((side_v, _orient(side_v, side_f, side_n), side_n))
    return _merge(parts)


def _dome(center, radii, plane_point, plane_normal, n_lat: int = 24, n_lon: int = 64):
    """The part of an ellipsoid on the positive side of a plane (pole at +y) plus a flat bottom disc."""
    c, r = np.asarray(center, np.float64), np.asarray(radii, np.float64)
    pn = _unit(np.asarray(plane_normal, np.float64))
    pp = np.asarray(plane_point, np.float64)
    lon = np.linspace(0, 2 * math.pi, n_lon, endpoint=False)
    # for every longitude find the polar angle where the ellipsoid meets the plane (bisection)
    lo, hi = np.zeros(n_lon), np.full(n_lon, math.pi)

    def pt(theta, phi):
        u = np.stack([np.sin(theta) * np.sin(phi), np.cos(theta), np.sin(theta) * np.cos(phi)], axis=-1)
        return c + u * r, u

    for _ in range(50):
        mid = 0.5 * (lo + hi)
        p, _ = pt(mid, lon)
        above = ((p - pp) @ pn) > 0
        lo = np.where(above, mid, lo)
        hi = np.where(above, hi, mid)
    tmax = 0.5 * (lo + hi)
    frac = np.linspace(0, 1, n_lat + 1)[1:]  # skip the pole; add it separately
    theta = frac[:, None] * tmax[None, :]
    p, u = pt(theta, lon[None, :])
    v = np.concatenate([(c + np.array([0, r[1], 0]))[None], p.reshape(-1, 3)])
    n = np.concatenate([np.array([[0.0, 1.0, 0.0]]), _unit((u / r).reshape(-1, 3))])
    f = [(0, 1 + (j + 1) % n_lon, 1 + j) for j in range(n_lon)]
    f = np.concatenate([np.asarray(f, np.int64), _grid_faces(n_lat, n_lon, True, offset=1)])
    shell = (v, _orient(v, f, n), n)
    ring = p[-1]
    bc = ring.mean(axis=0)
    bv = np.concatenate([ring, bc[None]])
    bn = np.repeat(-pn[None], n_lon + 1, axis=0)
    bf = np.array([(n_lon, j, (j + 1) % n_lon) for j in range(n_lon)], np.int64)
    bottom = (bv, _orient(bv, bf, bn), bn)
    return _merge([shell, bottom]), ring, lon


def _merge(parts):
    vs, fs, ns, base = [], [], [], 0
    for v, f, n in parts:
        vs.append(v)
        fs.append(f + base)
        ns.append(n)
        base += len(v)
    return np.concatenate(vs), np.concatenate(fs), np.concatenate(ns)


def _colour(n: int, rgb) -> np.ndarray:
    return np.repeat(np.asarray(rgb, np.float32)[None], n, axis=0)


def _finish(name: str, parts_with_colour, anchors) -> Asset:
    vs, fs, ns, cs, base = [], [], [], [], 0
    for (v, f, n), rgb in parts_with_colour:
        vs.append(v)
        fs.append(f + base)
        ns.append(n)
        cs.append(_colour(len(v), rgb))
        base += len(v)
    v = np.concatenate(vs).astype(np.float32)
    f = np.concatenate(fs).astype(np.int32)
    n = _unit(np.concatenate(ns)).astype(np.float32)
    c = np.clip(np.concatenate(cs), 0, 1).astype(np.float32)
    return Asset(name, v, f, n, c, {k: np.asarray(p, np.float64) for k, p in anchors.items()})


# ----------------------------------------------------------------------------------------------------------------
# the assets


NOSE_RADIUS = 16.0
NOSE_EMBED = 5.0  # how deep the ball sits on the nose (mm)


def _build_nose() -> Asset:
    a = face_anchors()
    c = a.nose_tip + np.array([0.0, 0.0, NOSE_RADIUS - NOSE_EMBED])
    part = _ellipsoid(c, np.full(3, NOSE_RADIUS), subdivisions=3)
    return _finish("nose", [(part, (0.85, 0.06, 0.05))], {"nose_tip": a.nose_tip, "center": c})


def _face_half_width(mean: np.ndarray, y: float, z: np.ndarray, band: float = 8.0) -> np.ndarray:
    """Max |x| of mean-face vertices near height y, per depth z (mm); interpolated, monotone towards the back."""
    sel = np.abs(mean[:, 1] - y) < band
    pts = mean[sel]
    zs = np.arange(10.0, -112.0, -4.0)
    w = np.array([np.abs(pts[(pts[:, 2] <= z0 + 4) & (pts[:, 2] > z0 - 4), 0]).max(initial=0.0) for z0 in zs])
    w = np.maximum.accumulate(w)  # the head only widens towards the ears
    return np.interp(-z, -zs, w)


def _build_glasses() -> Asset:
    a = face_anchors()
    mean, _, _ = _mean_face()
    frame_rgb, lens_rgb = (0.62, 0.36, 0.16), (0.10, 0.13, 0.18)
    eye_y = 0.5 * (a.right_eye[1] + a.left_eye[1]) - 1.0
    lens_z = a.nose_bridge[2] + 5.0  # the lens plane, a little in front of the nose bridge
    half_ipd = 0.5 * (a.left_eye[0] - a.right_eye[0])
    rx, ry, r_tube = 24.0, 17.0, 1.6
    parts = []
    centres = []
    ex, ey = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    for sgn in (-1.0, 1.0):
        cx = sgn * half_ipd
        c = np.array([cx, eye_y, lens_z])
        centres.append(c)
        t = np.linspace(0, 2 * math.pi, 64, endpoint=False)
        # rims bend back a little towards the temples (wrap)
        rim = np.stack([cx + rx * np.cos(t), eye_y + ry * np.sin(t),
                        lens_z - 4.0 * np.clip(sgn * np.cos(t), 0, None) ** 2], axis=1)
        parts.append((_tube(rim, r_tube, 8, closed=True), frame_rgb))
        # the lens's edge just inside the rim tube: inside the tube (rx - 0.5) its edge vertices saw no sky, so the
        # lens was black but for a bright wedge at the outer side, where the rim bends back behind it
        lr = r_tube + 0.2
        parts.append((_disc_slab(c + np.array([0, 0, -0.8]), ex, ey, rx - lr, ry - lr, 1.0, 48), lens_rgb))
    # bridge: an arc over the nose between the inner rim points
    xb = half_ipd - rx
    tb = np.linspace(-1, 1, 12)
    bridge = np.stack([xb * tb, eye_y + 4.0 + 3.0 * (1 - tb ** 2), lens_z + 1.0 * (1 - tb ** 2)], axis=1)
    parts.append((_tube(bridge, 1.3, 8), frame_rgb))
    # temples: from the hinge at the outer rim straight back along the side of the head, clear of the mask,
    # then bending down behind the ear
    temple_y = eye_y + 4.0
    zs = np.linspace(lens_z - 4.0, -100.0, 26)
    hw = _face_half_width(mean, temple_y, zs) + 3.5
    hinge_x = half_ipd + rx + 1.0
    x = np.maximum(hinge_x, hw)
    x = np.maximum.accumulate(x)  # never turn inwards before the ear
    hook_t = np.linspace(0.15, 1.0, 8)
    for sgn in (-1.0, 1.0):
        straight = np.stack([sgn * x, np.full_like(zs, temple_y), zs], axis=1)
        hook = np.stack([sgn * (x[-1] - 3.0 * hook_t), temple_y - 26.0 * hook_t ** 1.5, -100.0 - 14.0 * np.sin(hook_t * 1.2)], axis=1)
        hinge = np.array([[sgn * (hinge_x - 1.5), temple_y, lens_z - 2.0]])
        path = np.concatenate([hinge, straight, hook])
        parts.append((_tube(path, 1.5, 8), frame_rgb))
    anchors = {"right_eye": a.right_eye, "left_eye": a.left_eye, "nose_bridge": a.nose_bridge,
               "right_lens": centres[0], "left_lens": centres[1],
               "right_temple_end": np.array([-(x[-1] - 3.0), temple_y - 26.0, -100.0 - 14.0 * math.sin(1.2)]),
               "left_temple_end": np.array([x[-1] - 3.0, temple_y - 26.0, -100.0 - 14.0 * math.sin(1.2)])}
    return _finish("glasses", parts, anchors)


CAP_FRONT_ABOVE_BROW = 30.0  # mm from the eyebrows to the cap's front edge
CAP_TILT = 0.25  # the cap's edge drops by this many mm per mm towards the back
CAP_MARGIN = 3.0  # clearance over the head (mm)


def _build_cap() -> Asset:
    a = face_anchors()
    mean, _, _ = _mean_face()
    hp = head_proxy()
    front_z = float(mean[np.abs(mean[:, 0]) < 10][:, 2].max())  # ~ nose tip; only used for the plane point
    y_front = a.brow_mid[1] + CAP_FRONT_ABOVE_BROW
    plane_point = np.array([0.0, y_front, front_z])
    plane_normal = _unit(np.array([0.0, 1.0, -CAP_TILT]))  # points up and slightly backwards
    # crown: the smallest (on a coarse grid) ellipsoid around everything of the head above the cut plane
    pts = hp.vertices.astype(np.float64)
    pts = pts[((pts - plane_point) @ plane_normal) > -15.0]
    c, radii = _fit_crown(pts)
    (cv, cf, cn), ring, lon = _dome(c, radii, plane_point, plane_normal, n_lat=20, n_lon=72)
    crown_rgb, brim_rgb = (0.12, 0.28, 0.72), (0.10, 0.22, 0.60)
    parts = [((cv, cf, cn), crown_rgb)]
    # brim: a crescent in front, from the crown's bottom ring outward, drooping 12 degrees
    front = np.cos(lon) > math.cos(math.radians(78))
    order = np.argsort(np.where(lon[front] > math.pi, lon[front] - 2 * math.pi, lon[front]))
    inner = ring[front][order]
    ang = np.arctan2(inner[:, 0] - c[0], inner[:, 2] - c[2])
    length = 62.0 * np.cos(np.clip(ang / math.radians(78), -1, 1) * math.pi / 2) ** 0.6 + 2.0
    out_dir = _unit(np.stack([np.sin(ang), np.zeros_like(ang), np.cos(ang)], axis=1))
    droop = math.tan(math.radians(12))
    outer = inner + out_dir * length[:, None] - np.array([0.0, 1.0, 0.0]) * (droop * length)[:, None]
    inner = inner - out_dir * 2.0  # tuck the brim under the crown's edge
    # its top face 0.5 mm below the crown's bottom ring: a ring inside the slab saw no sky (its rays started in the
    # brim), so the crown rendered a dark band above the brim, one latitude row tall
    thick = 3.0
    below = np.array([0.0, 0.5 * thick + 0.5, 0.0])
    parts.append((_strip_slab(inner - below, outer - below, thick, np.array([0.0, 1.0, 0.0]), rings=5), brim_rgb))
    # a button on top
    top = c + np.array([0.0, radii[1], 0.0])
    parts.append((_ellipsoid(top, np.array([6.0, 3.0, 6.0]), subdivisions=2), (0.75, 0.1, 0.1)))
    brim_tip = outer[len(outer) // 2] - below
    anchors = {"brow_mid": a.brow_mid, "front_edge": ring[np.argmax(np.cos(lon))], "brim_tip": brim_tip,
               "top": top}
    return _finish("cap", parts, anchors)


def _fit_crown(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre (3,) and radii (3,) of a small axis-aligned ellipsoid containing ``pts`` (N, 3) with CAP_MARGIN."""
    best = None
    for cy in (30.0, 40.0, 50.0):
        for cz in (-105.0, -110.0, -115.0):
            c = np.array([0.0, cy, cz])
            d = pts + CAP_MARGIN * _unit(pts - c) - c
            for rx in np.arange(74.0, 96.0, 2.0):
                for rz in np.arange(90.0, 125.0, 3.0):
                    q = 1.0 - (d[:, 0] / rx) ** 2 - (d[:, 2] / rz) ** 2
                    if q.min() <= 0.02:
                        continue
                    ry = float(np.sqrt((d[:, 1] ** 2 / q).max()))
                    vol = rx * ry * rz
                    if best is None or vol < best[0]:
                        best = (vol, c, np.array([rx, ry, rz]))
    if best is None:  # pragma: no cover - only with a very different head model
        raise ModelFileError("cannot fit the cap's crown around the head proxy")
    return best[1], best[2]


_BUILDERS = {"nose": _build_nose, "glasses": _build_glasses, "cap": _build_cap}


@lru_cache(maxsize=None)
def _cached(name: str) -> Asset:
    return _BUILDERS[name]()


def get_asset(name: str) -> Asset:
    """The asset called ``name`` (one of :data:`ASSET_NAMES`), built once and cached (treat it as read-only).

    Raises:
        AssetError: unknown name (the message lists the names).
    """
    if not isinstance(name, str) or name.lower() not in _BUILDERS:
        raise AssetError(f"unknown asset {name!r}: choose one of {', '.join(ASSET_NAMES)}")
    return _cached(name.lower())
