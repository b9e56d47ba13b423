"""Synthetic skin albedo for the Surrey Face Model: tone, smooth variation, brows, lips, eyes, freckles, stubble,
make-up, and a specular (oiliness) map.

Everything is per vertex of a mesh whose topology is the SFM's (or a subdivision of it): face regions are found
once on the mean shape from the SFM's iBUG landmark vertices (:data:`IBUG_TO_SFM`), then every identity draws its
own colours. Albedo is linear RGB in [0, 1] (the diffuse reflectance; a Lambertian pixel is ``albedo / pi * E``).

Example:
    >>> regions = face_regions(fm.mean)                            # (V,) weights per region, computed once
    >>> alb = sample_albedo(np.random.default_rng(0), fm.mean, regions, SkinConfig())
    >>> alb.albedo.shape, alb.specular.shape                      # (V, 3) linear RGB, (V,) specular weight
    ((3448, 3), (3448,))
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facelight_torch.errors import ConfigError
from facelight_torch.light.core import LUMA as _LUMA64

__all__ = [
    "IBUG_TO_SFM",
    "SkinConfig",
    "FaceRegions",
    "Albedo",
    "face_regions",
    "sample_albedo",
    "luminance",
    "LUMA",
]

#: Rec. 709 luminance weights (linear RGB), float32 (:data:`facelight_torch.light.core.LUMA`).
LUMA = _LUMA64.astype(np.float32)

#: iBUG-68 landmark number (1-based) -> SFM vertex index (from the SFM's ``ibug_to_sfm.txt``; the contour points
#: 1-17 except the chin are not defined on the mesh).
IBUG_TO_SFM: dict[int, int] = {
    9: 33, 18: 225, 19: 229, 20: 233, 21: 2086, 22: 157, 23: 590, 24: 2091, 25: 666, 26: 662, 27: 658,
    28: 2842, 29: 379, 30: 272, 31: 114, 32: 100, 33: 2794, 34: 270, 35: 2797, 36: 537,
    37: 177, 38: 172, 39: 191, 40: 181, 41: 173, 42: 174, 43: 614, 44: 624, 45: 605, 46: 610, 47: 607, 48: 606,
    49: 398, 50: 315, 51: 413, 52: 329, 53: 825, 54: 736, 55: 812, 56: 841, 57: 693, 58: 411, 59: 264, 60: 431,
    62: 416, 63: 423, 64: 828, 66: 817, 67: 442, 68: 404,
}


def luminance(rgb: np.ndarray) -> np.ndarray:
    """Linear luminance of (..., 3) RGB, shape (...,).

    Example:
        >>> float(luminance(np.array([1.0, 1.0, 1.0])))
        1.0
    """
    return np.asarray(rgb, np.float32) @ LUMA


@dataclass
class SkinConfig:
    """Ranges of the albedo model (values drawn uniformly per identity unless stated).

    ``tone`` 0 = very light, 1 = very dark skin (log-linear blend between two reference albedos).
    """

    tone_range: tuple[float, float] = (0.0, 1.0)
    redness_range: tuple[float, float] = (-0.08, 0.12)  # shift of log(R/G)
    variation: float = 0.10  # std of smooth log-albedo variation
    pore_noise: float = 0.03  # std of per-vertex log-albedo noise
    brow_darkness_range: tuple[float, float] = (0.35, 0.8)  # fraction removed at the brow centre
    lip_darkness_range: tuple[float, float] = (0.1, 0.35)
    freckles_prob: float = 0.2
    stubble_prob: float = 0.25
    makeup_prob: float = 0.25
    specular_range: tuple[float, float] = (0.5, 1.6)  # multiplier on the skin Fresnel F0 = 0.028
    roughness_range: tuple[float, float] = (0.3, 0.6)  # GGX roughness (alpha = roughness^2)
    subsurface_range: tuple[float, float] = (0.3, 1.0)  # strength of the irradiance blur (red > green > blue)

    def validate(self) -> None:
        """Range checks; raises ValueError naming the field."""
        for name in ("tone_range", "brow_darkness_range", "lip_darkness_range", "subsurface_range"):
            lo, hi = getattr(self, name)
            if not (0.0 <= lo <= hi <= 1.0):
                raise ConfigError(f"skin.{name}: need 0 <= low <= high <= 1, got {[lo, hi]}")
        lo, hi = self.roughness_range
        if not (0.02 <= lo <= hi <= 1.0):
            raise ConfigError(f"skin.roughness_range: need 0.02 <= low <= high <= 1, got {[lo, hi]}")
        lo, hi = self.specular_range
        if not (0.0 <= lo <= hi):
            raise ConfigError(f"skin.specular_range: need 0 <= low <= high, got {[lo, hi]}")
        for name in ("freckles_prob", "stubble_prob", "makeup_prob"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ConfigError(f"skin.{name}: must be a probability in [0, 1], got {p}")
        if self.variation < 0 or self.pore_noise < 0:
            raise ConfigError("skin.variation and skin.pore_noise must be >= 0")


@dataclass
class FaceRegions:
    """Soft per-vertex region weights in [0, 1], each (V,), from the mean shape."""

    brows: np.ndarray
    lips: np.ndarray
    sclera: np.ndarray
    iris: np.ndarray
    beard: np.ndarray
    cheeks: np.ndarray
    eyelids: np.ndarray
    tzone: np.ndarray
    lashes: np.ndarray  # eyelashes / lid margin around the eye opening
    face: np.ndarray  # 1 inside the face oval, falling off towards the mesh border


@dataclass
class Albedo:
    """One identity's reflectance: ``albedo`` (V, 3) linear RGB, ``specular`` (V,) F0 multiplier,
    ``roughness`` and ``subsurface`` scalars, ``mean`` the mean face luminance of the albedo."""

    albedo: np.ndarray
    specular: np.ndarray
    roughness: float
    subsurface: float
    mean: float


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance of 2D points (N, 2) to segment a-b and the position t in [0, 1] along it."""
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0, 1)
    return np.linalg.norm(p - (a + t[:, None] * ab), axis=1), t


def _polyline_dist(p: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance to a polyline and arc-length parameter in [0, 1] of the nearest point."""
    lengths = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lengths)]) / max(lengths.sum(), 1e-12)
    best = np.full(len(p), np.inf)
    par = np.zeros(len(p))
    for i in range(len(pts) - 1):
        d, t = _seg_dist(p, pts[i], pts[i + 1])
        m = d < best
        best[m] = d[m]
        par[m] = cum[i] + t[m] * (cum[i + 1] - cum[i])
    return best, par


def _inside_polygon(p: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Even-odd point-in-polygon test for 2D points (N, 2) and a closed polygon (M, 2)."""
    x, y = p[:, 0], p[:, 1]
    inside = np.zeros(len(p), bool)
    j = len(poly) - 1
    for i in range(len(poly)):
        xi, yi = poly[i]
        xj, yj = poly[j]
        cross = ((yi > y) != (yj > y)) & (x < (xj - xi) * (y - yi) / (yj - yi + 1e-12) + xi)
        inside ^= cross
        j = i
    return inside


def _soft_polygon(p: np.ndarray, poly: np.ndarray, feather: float) -> np.ndarray:
    """1 inside the polygon, smooth fall-off to 0 within ``feather`` mm outside it."""
    closed = np.vstack([poly, poly[:1]])
    d, _ = _polyline_dist(p, closed)
    inside = _inside_polygon(p, poly)
    s = np.where(inside, 1.0, 1.0 - _smoothstep(d / feather))
    return s.astype(np.float32)


def face_regions(mean: np.ndarray) -> FaceRegions:
    """Region weights on the SFM mean shape (V, 3) in mm (model frame: x right in the image, y up).

    Only the frontal projection (x, y) and depth z are used; regions follow the SFM's iBUG vertices.
    """
    mean = np.asarray(mean, np.float64)
    if mean.ndim != 2 or mean.shape[1] != 3 or mean.shape[0] <= max(IBUG_TO_SFM.values()):
        raise ValueError(f"mean shape must be (V, 3) SFM vertices with V > {max(IBUG_TO_SFM.values())}, got {mean.shape}")
    p = mean[:, :2]

    def P(*ids: int) -> np.ndarray:
        return mean[[IBUG_TO_SFM[i] for i in ids], :2]

    # brows: thick in the middle, thin at the ends
    brows = np.zeros(len(p))
    for ids in ((18, 19, 20, 21, 22), (27, 26, 25, 24, 23)):
        pts = P(*ids) + np.array([0.0, -1.5])
        d, t = _polyline_dist(p, pts)
        width = 2.5 + 3.5 * np.sin(np.pi * np.clip(t * 0.85 + 0.1, 0, 1))
        brows = np.maximum(brows, 1.0 - _smoothstep((d - width * 0.5) / 2.5))
    lips = _soft_polygon(p, P(49, 50, 51, 52, 53, 54, 55, 56, 57, 58, 59, 60), 2.0)
    sclera = np.zeros(len(p))
    iris = np.zeros(len(p))
    eyelids = np.zeros(len(p))
    lashes = np.zeros(len(p))
    for ids in ((37, 38, 39, 40, 41, 42), (43, 44, 45, 46, 47, 48)):
        poly = P(*ids)
        sclera = np.maximum(sclera, _soft_polygon(p, poly, 0.8))
        c = poly.mean(axis=0)
        iris = np.maximum(iris, 1.0 - _smoothstep((np.linalg.norm(p - c, axis=1) - 5.0) / 1.2))
        d, _ = _polyline_dist(p, np.vstack([poly, poly[:1]]))
        upper = p[:, 1] > c[1] - 0.5
        lashes = np.maximum(lashes, (1 - _smoothstep(d / np.where(upper, 1.6, 0.9))))
        up = poly[:, 1].max()
        eyelids = np.maximum(eyelids, (1 - _smoothstep(np.abs(p[:, 0] - c[0]) / 16.0))
                             * _smoothstep((p[:, 1] - up + 1.0) / 3.0) * (1 - _smoothstep((p[:, 1] - up - 4.0) / 6.0)))
    iris *= sclera
    nose_base_y = mean[IBUG_TO_SFM[34], 1]
    chin = mean[IBUG_TO_SFM[9]]
    mouth_c = P(49, 55).mean(axis=0)
    # beard: below the nose base, on the lower face and jaw, not on the lips
    r = np.linalg.norm((p - mouth_c) / np.array([48.0, 40.0]), axis=1)
    beard = _smoothstep((nose_base_y - 2.0 - p[:, 1]) / 5.0) * (1 - _smoothstep((r - 0.8) / 0.4)) * (1 - lips)
    beard *= _smoothstep((p[:, 1] - (chin[1] - 15.0)) / 8.0)
    cheeks = np.zeros(len(p))
    for sx in (-1, 1):
        c = np.array([sx * 38.0, mean[IBUG_TO_SFM[30], 1]])
        cheeks = np.maximum(cheeks, np.exp(-np.sum((p - c) ** 2, axis=1) / (2 * 12.0 ** 2)))
    nose_x = mean[IBUG_TO_SFM[31], 0]
    tzone = np.maximum(np.exp(-((p[:, 0] - nose_x) / 12.0) ** 2) * _smoothstep((p[:, 1] - nose_base_y) / 10.0),
                       _smoothstep((p[:, 1] - 55.0) / 15.0))
    # face oval: the region a FaceMesh covers; the mesh border (ears, neck) is faded to avoid hard seams
    eyes_y = P(37, 46)[:, 1].mean()
    oval = np.sqrt((p[:, 0] / 70.0) ** 2 + ((p[:, 1] - (eyes_y - 20.0)) / 95.0) ** 2)
    face = 1 - _smoothstep((oval - 0.9) / 0.25)
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731
    return FaceRegions(f32(brows), f32(lips), f32(sclera), f32(iris), f32(beard), f32(cheeks), f32(eyelids),
                       f32(tzone), f32(lashes), f32(face))


_LIGHT = np.log(np.array([0.78, 0.55, 0.45]))  # linear RGB, very light skin
_DARK = np.log(np.array([0.085, 0.045, 0.028]))  # very dark skin


def _smooth_noise(rng: np.random.Generator, pos: np.ndarray, n: int, wavelength: tuple[float, float]) -> np.ndarray:
    """Sum of ``n`` random plane waves over 3D positions (V, 3), unit variance, shape (V,)."""
    dirs = rng.standard_normal((n, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    lam = rng.uniform(*wavelength, n)
    phase = rng.uniform(0, 2 * np.pi, n)
    f = np.cos(pos @ (dirs.T * (2 * np.pi / lam)) + phase)
    return (f.sum(axis=1) * np.sqrt(2.0 / n)).astype(np.float32)


#: a spot's reach in radii: beyond it ``exp(-(d / r)^2) < e^-100 = 3.7e-44``, which changes no bit of the albedo
#: it is added to (a log albedo would have to lie within 1e-28 of 0)
SPOT_REACH = 10.0


def _spots(rng: np.random.Generator, pos: np.ndarray, weight: np.ndarray, n: int, radius: tuple[float, float]) -> np.ndarray:
    """``n`` random round spots on vertices chosen with probability ``weight``; (V,) in [0, 1] (float32 zeros
    without spots, else float64): per vertex the largest ``amp * exp(-(d / r)^2)`` over the spots, taken over the
    vertices within :data:`SPOT_REACH` radii of a spot (a k-d tree; 0 farther away). The same values as every
    vertex against every spot, bit for bit where it matters (``tests/test_synth_modules.py``), at a fraction of
    the cost (40-200 spots x 13 700 vertices took 60-160 ms)."""
    out = np.zeros(len(pos), np.float32)
    w = np.clip(weight, 0, None).astype(np.float64)
    if n <= 0 or w.sum() <= 0:
        return out
    from scipy.spatial import cKDTree

    centres = pos[rng.choice(len(pos), size=n, p=w / w.sum())]
    radii = rng.uniform(*radius, n)
    amp = rng.uniform(0.4, 1.0, n)
    near = cKDTree(pos).query_ball_point(centres, SPOT_REACH * radii)
    out = out.astype(np.float64)
    for c, r, a, idx in zip(centres, radii, amp, near):
        if not idx:
            continue
        idx = np.asarray(idx)
        d = np.linalg.norm(pos[idx] - c[None], axis=1)
        out[idx] = np.maximum(out[idx], np.exp(-(d / r) ** 2) * a)
    return out


def sample_albedo(rng: np.random.Generator, mean: np.ndarray, regions: FaceRegions, cfg: SkinConfig) -> Albedo:
    """Draw one identity's albedo on the vertices of ``mean`` (V, 3) with ``regions`` from :func:`face_regions`.

    Returns:
        :class:`Albedo` with ``albedo`` (V, 3) float32 linear RGB in [0.005, 0.95], ``specular`` (V,) float32,
        ``roughness``, ``subsurface`` and ``mean`` (the mean face-oval luminance of the albedo).
    """
    pos = np.asarray(mean, np.float64)
    V = len(pos)
    tone = rng.uniform(*cfg.tone_range)
    log_a = (1 - tone) * _LIGHT + tone * _DARK
    log_a = log_a + np.array([1.0, 0.0, -0.6]) * rng.uniform(*cfg.redness_range)
    log_a = np.tile(log_a, (V, 1))
    # smooth blotches (mostly in red: blood) and a fine per-vertex texture
    blot = _smooth_noise(rng, pos, 24, (15.0, 70.0)) * cfg.variation
    log_a += blot[:, None] * np.array([1.0, 0.8, 0.7])
    red = _smooth_noise(rng, pos, 12, (20.0, 60.0)) * cfg.variation * 0.5
    log_a[:, 0] += red
    log_a += (rng.standard_normal(V) * cfg.pore_noise)[:, None]
    log_a[:, 0] += 0.10 * regions.cheeks * rng.uniform(0.0, 1.0)
    # darker brows (hair colour: a darker, less red version of the skin)
    hair_dark = rng.uniform(*cfg.brow_darkness_range)
    brow_tex = np.clip(0.75 + 0.5 * rng.random(V), 0, 1)
    log_a += (np.log(1 - hair_dark + 1e-3) * regions.brows * brow_tex)[:, None] * np.array([1.1, 1.0, 0.95])
    # lips: darker and redder
    lip = rng.uniform(*cfg.lip_darkness_range)
    log_a += regions.lips[:, None] * np.array([np.log(1 - lip * 0.5), np.log(1 - lip), np.log(1 - lip * 0.9)])
    if rng.random() < cfg.freckles_prob:
        sp = _spots(rng, pos, regions.face * (0.3 + regions.cheeks + 0.5 * regions.tzone), int(rng.integers(40, 200)),
                    (0.6, 1.8))
        log_a += sp[:, None] * np.log(np.array([0.7, 0.6, 0.6])) * rng.uniform(0.5, 1.0)
    if rng.random() < cfg.stubble_prob:
        dens = rng.uniform(0.3, 1.0)
        dots = (rng.random(V) < 0.6 * dens).astype(np.float32) * rng.uniform(0.5, 1.0, V)
        log_a += (regions.beard * dots * np.log(1 - rng.uniform(0.3, 0.7)))[:, None]
    makeup = rng.random() < cfg.makeup_prob
    a = np.exp(log_a)
    if makeup:
        lip_col = np.array([rng.uniform(0.25, 0.6), rng.uniform(0.02, 0.12), rng.uniform(0.03, 0.15)])
        k = rng.uniform(0.4, 0.9)
        a = a * (1 - k * regions.lips[:, None]) + k * regions.lips[:, None] * lip_col
        blush = rng.uniform(0.0, 0.25) * regions.cheeks
        a[:, 1] *= 1 - blush
        a[:, 2] *= 1 - 0.7 * blush
        shadow_col = rng.uniform(0.05, 0.4, 3)
        ks = rng.uniform(0.0, 0.6) * regions.eyelids
        a = a * (1 - ks[:, None]) + ks[:, None] * shadow_col
    # eyes: whitish sclera, dark iris (brown to blue-grey)
    sclera_col = np.array([0.42, 0.36, 0.34]) * rng.uniform(0.6, 1.1)
    a = a * (1 - regions.sclera[:, None]) + regions.sclera[:, None] * sclera_col
    iris_col = np.array([0.06, 0.035, 0.02]) if rng.random() < 0.7 else np.array([0.08, 0.11, 0.14])
    iris_col = iris_col * rng.uniform(0.6, 1.4)
    a = a * (1 - regions.iris[:, None]) + regions.iris[:, None] * iris_col
    a = a * (1 - rng.uniform(0.6, 0.9) * regions.lashes[:, None])
    a = np.clip(a, 0.005, 0.95).astype(np.float32)
    spec = (rng.uniform(*cfg.specular_range) * (0.7 + 0.6 * regions.tzone) * (1 - 0.6 * regions.brows)
            * (1 - 0.7 * regions.beard) + 1.5 * regions.sclera)
    spec = spec * np.exp(_smooth_noise(rng, pos, 8, (20.0, 60.0)) * 0.15)
    w = regions.face.astype(np.float64)
    mean_lum = float((luminance(a) * w).sum() / max(w.sum(), 1e-9))
    return Albedo(a, spec.astype(np.float32), float(rng.uniform(*cfg.roughness_range)),
                  float(rng.uniform(*cfg.subsurface_range)), mean_lum)
