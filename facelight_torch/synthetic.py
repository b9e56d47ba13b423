"""Synthetic training faces: the Surrey Face Model rendered offscreen (pyrender, EGL) under known light.

What is rendered (all ranges in :class:`SyntheticConfig`, see ``configs/synthetic.yaml``):

* geometry: random SFM identities (shape coefficients ~ N(0, sigma^2) on the rescaled basis), random blend of
  the 6 expression blendshapes, a small head rotation (yaw/pitch/roll) and a face placed like a Cropped Yale B
  image (eyes at a fixed pixel position and inter-ocular distance, small jitter);
* reflectance (:mod:`facelight_torch.skin`): skin tone, smooth variation, darker brows and lips, eyes, optional
  freckles, stubble and make-up; GGX specular with a per-identity roughness and an oiliness map; subsurface
  scattering approximated by blurring the irradiance over the surface (red more than green more than blue);
* light: one of the 64 Yale B directions, a random direction over the whole sphere (including behind the head) or
  two or three lights at once, plus a smooth environment given by degree-2 SH (a constant and broad lobes);
  optional coloured lights; cast shadows by ray casting (embree through ``trimesh.ray``), environment light
  attenuated by per-vertex ambient occlusion;
* camera: automatic exposure with jitter, gamma response, white balance (colour mode), shot + read noise,
  optional JPEG; 192 x 168 (H x W) by default, grey (like Yale B, stored as 3 equal channels) or colour.

Shading is computed per vertex of a once-subdivided SFM mesh in numpy (Lambert + GGX + SH environment, shadow
rays per vertex) and pyrender only rasterises the resulting vertex colours (``RenderFlags.FLAT``, which writes
the colours unchanged: no gamma, 4x MSAA). This is faster than pyrender's shadow-mapped PBR path and exact for
the ground truth: without specular, blur and occlusion a pixel is ``albedo / pi * E(n)``.

Dataset layout (``facelight render-faces --config C --out DIR``)::

    DIR/manifest.json      format, version, config, seed, num_images, shard_size, complete,
                           shards: [{file, index, first, count, sha256}]
    DIR/shard_00000.npz    one shard (np.load-able zip, fixed timestamps, so byte-identical for a seed)

Arrays of a shard (N images):

==================  ===================  ==========================================================================
``images``          uint8 (N, H, W, 3)   BGR; grey mode: 3 equal channels
``sh``              float32 (N, 3, 25)   RGB rows of the light's SH radiance, degree 4, camera frame, in linear
                                         camera units (exposure and white balance applied): a white Lambertian
                                         surface with normal n has linear value ``sum_lm A_l sh_lm Y_lm(n) / pi``
                                         before the response curve. Delta lights are ``intensity * Y(w)``, the
                                         environment's own SH (bands 0-2) is added.
``env_sh``          float32 (N, 3, 25)   the environment's part of ``sh``
``landmarks``       float32 (N, 468, 2)  FaceMesh landmarks detected on the image (x, y px; NaN when not found)
``landmarks_proj``  float32 (N, 468, 2)  the same 468 points projected from the mesh (correspondence in
                                         ``facelight_torch/data/sfm_facemesh.npz``)
``mask``            uint8 (N, H, W)      1 where the face mesh covers the pixel (coverage >= 0.5)
``identity``        int32 (N,)           identity index (``index // images_per_identity``)
``albedo``          float32 (N,)         the identity's mean face albedo (linear luminance, face oval)
``rotation``        float32 (N, 3, 3)    head -> camera rotation
``light_dirs``      float32 (N, 3, 3)    up to 3 unit directions towards the lights (zero rows unused)
``light_intensity`` float32 (N, 3)       their intensities (luminance, camera units; 0 unused)
``light_rgb``       float32 (N, 3, 3)    their RGB radiance factors (intensity x colour)
``exposure``        float32 (N,)         linear gain applied (scene units -> camera units)
``gamma``           float32 (N,)         the response ``display = linear ** (1 / gamma)``
``expression``      float32 (N, 6)       blendshape weights
``pose``            float32 (N, 3)       yaw, pitch, roll in degrees
``index``           int64 (N,)           global image index
==================  ===================  ==========================================================================

Pixel coordinates: x to the right, y down, (0, 0) is the top-left corner of the top-left pixel (as FaceMesh).
Camera frame: x = image right, y = up, z = toward the camera; light direction = direction toward the light.

Determinism: image ``i`` draws from ``SeedSequence(seed, spawn_key=(1, i))`` and identity ``j`` from
``(0, j)``, so a shard's bytes depend only on the config and seed, not on the worker count or order.

Example:
    $ facelight render-faces --config configs/synthetic-small.yaml --out /tmp/faces --workers 2
    >>> data = load_dataset("/tmp/faces")
    >>> data["images"].shape, data["sh"].shape            # (N, 192, 168, 3), (N, 3, 25)
"""
from __future__ import annotations

import argparse
import contextlib
import hashlib
import io
import json
import math
import os
import sys
import time
import zipfile
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from facelight_torch.atomic import atomic_path, ensure_writable_dir, write_json
from facelight_torch.config import ConfigError, from_dict, load_config, to_dict
from facelight_torch.errors import FacelightError, InputError
from facelight_torch.skin import IBUG_TO_SFM, LUMA, SkinConfig, face_regions, luminance, sample_albedo

__all__ = [
    "CameraConfig",
    "FaceConfig",
    "LightConfig",
    "RenderConfig",
    "SyntheticConfig",
    "YALE_AZEL",
    "FORMAT",
    "VERSION",
    "sh_basis_np",
    "irradiance_sh",
    "clamped_cosine_np",
    "shade_vertices",
    "Rasterizer",
    "PinholeCamera",
    "MeshTopology",
    "FaceRenderer",
    "render_dataset",
    "load_dataset",
    "configure_parser",
    "main",
]

FORMAT = "facelight-synthetic-faces"
VERSION = 1
SH_DEGREE = 4
NUM_SH = (SH_DEGREE + 1) ** 2
MAX_LIGHTS = 3
NUM_LANDMARKS = 468
F0_SKIN = 0.028

#: The 64 light directions of the Extended Yale B database (azimuth, elevation in degrees).
YALE_AZEL: tuple[tuple[int, int], ...] = (
    (0, 0), (0, 20), (0, 45), (0, 90), (0, -20), (0, -35), (5, 10), (5, -10), (10, 0), (10, -20), (15, 20),
    (20, 10), (20, -10), (20, -40), (25, 0), (35, 15), (35, 40), (35, 65), (35, -20), (50, 0), (50, -40),
    (60, 20), (60, -20), (70, 0), (70, 45), (70, -35), (85, 20), (85, -20), (95, 0), (110, 15), (110, 40),
    (110, 65), (110, -20), (120, 0), (130, 20), (-5, 10), (-5, -10), (-10, 0), (-10, -20), (-15, 20),
    (-20, 10), (-20, -10), (-20, -40), (-25, 0), (-35, 15), (-35, 40), (-35, 65), (-35, -20), (-50, 0),
    (-50, -40), (-60, 20), (-60, -20), (-70, 0), (-70, 45), (-70, -35), (-85, 20), (-85, -20), (-95, 0),
    (-110, 15), (-110, 40), (-110, 65), (-110, -20), (-120, 0), (-130, 20),
)

# SFM vertices of the eye corners (iBUG 37, 40, 43, 46): the eye centres anchor the Yale-like framing.
_EYE_VERTS = ((IBUG_TO_SFM[37], IBUG_TO_SFM[40]), (IBUG_TO_SFM[43], IBUG_TO_SFM[46]))


# ---------------------------------------------------------------------------------------------------------------
# configuration


def _check_range(name: str, r: tuple[float, float], lo: float = -math.inf, hi: float = math.inf) -> None:
    a, b = r
    if not (lo <= a <= b <= hi):
        raise ValueError(f"{name}: need {lo} <= low <= high <= {hi}, got {[a, b]}")


@dataclass
class CameraConfig:
    """Image size, framing and the camera's response.

    The head is placed so that its eye centres project to ``eye_center_px`` with ``interocular_px`` between them
    (the Cropped Yale B framing: eyes at about (84.7, 49.5) px, 97 px apart, measured with FaceMesh), unless
    ``distance_mm`` fixes the distance instead.
    """

    height: int = 192
    width: int = 168
    focal_px: float = 1500.0
    distance_mm: float | None = None
    interocular_px: float = 97.0
    eye_center_px: tuple[float, float] = (84.7, 49.5)
    shift_jitter_px: float = 2.0
    scale_jitter: float = 0.04
    colour: bool = False
    gamma_range: tuple[float, float] = (1.8, 2.4)
    exposure_target_range: tuple[float, float] = (0.55, 0.95)  # 95th percentile of the lit face, linear
    exposure_jitter: float = 0.25  # std of log gain after auto exposure
    max_gain: float = 5.0  # relative to the gain under the main light from the front
    white_balance_jitter: float = 0.04  # colour mode only
    shot_noise_range: tuple[float, float] = (0.0, 0.004)  # variance per unit linear signal
    read_noise_range: tuple[float, float] = (0.001, 0.008)  # std, linear
    jpeg_prob: float = 0.3
    jpeg_quality_range: tuple[int, int] = (60, 95)
    background_range: tuple[float, float] = (0.0, 0.35)  # linear background level

    def validate(self) -> None:
        """Range checks; raises ValueError naming the field."""
        if not (16 <= self.height <= 4096 and 16 <= self.width <= 4096):
            raise ValueError(f"camera.height/width must be in 16..4096, got {self.height}x{self.width}")
        if self.focal_px <= 0:
            raise ValueError(f"camera.focal_px must be > 0, got {self.focal_px}")
        if self.distance_mm is not None and self.distance_mm <= 200:
            raise ValueError(f"camera.distance_mm must be > 200 (the face model is ~200 mm deep), got {self.distance_mm}")
        if self.interocular_px <= 0:
            raise ValueError(f"camera.interocular_px must be > 0, got {self.interocular_px}")
        _check_range("camera.gamma_range", self.gamma_range, 0.5, 4.0)
        _check_range("camera.exposure_target_range", self.exposure_target_range, 0.01, 4.0)
        _check_range("camera.shot_noise_range", self.shot_noise_range, 0.0)
        _check_range("camera.read_noise_range", self.read_noise_range, 0.0)
        _check_range("camera.jpeg_quality_range", self.jpeg_quality_range, 1, 100)
        _check_range("camera.background_range", self.background_range, 0.0, 1.0)
        if not 0 <= self.jpeg_prob <= 1:
            raise ValueError(f"camera.jpeg_prob must be in [0, 1], got {self.jpeg_prob}")
        if self.max_gain <= 0 or self.exposure_jitter < 0 or self.scale_jitter < 0 or self.shift_jitter_px < 0:
            raise ValueError("camera.max_gain must be > 0 and the jitters >= 0")


@dataclass
class FaceConfig:
    """Identity, expression and head pose (angles in degrees, uniform in [-max, max])."""

    shape_sigma: float = 1.0
    num_shape_coeffs: int = 63
    expression_prob: float = 0.6
    expression_max: float = 1.0
    yaw_deg: float = 8.0
    pitch_deg: float = 6.0
    roll_deg: float = 4.0

    def validate(self) -> None:
        """Range checks; raises ValueError naming the field."""
        if self.shape_sigma < 0 or not 0 <= self.num_shape_coeffs <= 63:
            raise ValueError("face.shape_sigma must be >= 0 and face.num_shape_coeffs in 0..63")
        if not 0 <= self.expression_prob <= 1 or self.expression_max < 0:
            raise ValueError("face.expression_prob must be in [0, 1] and face.expression_max >= 0")
        for n in ("yaw_deg", "pitch_deg", "roll_deg"):
            if not 0 <= getattr(self, n) <= 60:
                raise ValueError(f"face.{n} must be in [0, 60], got {getattr(self, n)}")


@dataclass
class LightConfig:
    """Light set-ups: probabilities of the three modes (normalised), intensities and the environment.

    Intensities are in scene units where a white Lambertian surface facing a light of intensity 1 is 1 / pi.
    """

    yale_prob: float = 0.4
    sphere_prob: float = 0.3
    multi_prob: float = 0.3
    intensity_range: tuple[float, float] = (0.6, 1.0)
    secondary_range: tuple[float, float] = (0.2, 1.0)  # relative to the main light
    env_prob: float = 0.9
    ambient_range: tuple[float, float] = (0.02, 0.35)  # uniform part, irradiance relative to the main light
    env_lobes_max: int = 2
    lobe_range: tuple[float, float] = (0.0, 0.3)  # broad lobes, relative to the main light
    coloured: bool = False  # tinted lights and environment (colour mode only)
    tint: float = 0.15

    def validate(self) -> None:
        """Range checks; raises ValueError naming the field."""
        ps = (self.yale_prob, self.sphere_prob, self.multi_prob)
        if min(ps) < 0 or sum(ps) <= 0:
            raise ValueError(f"light: yale_prob, sphere_prob, multi_prob must be >= 0 with a positive sum, got {ps}")
        _check_range("light.intensity_range", self.intensity_range, 1e-6)
        _check_range("light.secondary_range", self.secondary_range, 0.0)
        _check_range("light.ambient_range", self.ambient_range, 0.0)
        _check_range("light.lobe_range", self.lobe_range, 0.0)
        if not 0 <= self.env_prob <= 1:
            raise ValueError(f"light.env_prob must be in [0, 1], got {self.env_prob}")
        if not 0 <= self.env_lobes_max <= 8:
            raise ValueError(f"light.env_lobes_max must be in 0..8, got {self.env_lobes_max}")


@dataclass
class RenderConfig:
    """Renderer quality switches."""

    subdivide: int = 1  # midpoint subdivisions of the SFM mesh for shading (0..2)
    shadows: bool = True
    specular: bool = True
    subsurface: bool = True
    ambient_occlusion: bool = True
    ao_directions: int = 32

    def validate(self) -> None:
        """Range checks; raises ValueError naming the field."""
        if not 0 <= self.subdivide <= 2:
            raise ValueError(f"render.subdivide must be 0, 1 or 2, got {self.subdivide}")
        if not 4 <= self.ao_directions <= 256:
            raise ValueError(f"render.ao_directions must be in 4..256, got {self.ao_directions}")


@dataclass
class SyntheticConfig:
    """The whole dataset: counts, seed and the sections above (YAML: ``configs/synthetic.yaml``)."""

    seed: int = 0
    num_images: int = 20000
    images_per_identity: int = 8
    shard_size: int = 256
    detect_landmarks: bool = True
    compress: bool = True
    camera: CameraConfig = field(default_factory=CameraConfig)
    face: FaceConfig = field(default_factory=FaceConfig)
    skin: SkinConfig = field(default_factory=SkinConfig)
    light: LightConfig = field(default_factory=LightConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    def validate(self) -> None:
        """Range checks; raises ValueError naming the field."""
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if self.num_images < 1 or self.images_per_identity < 1 or self.shard_size < 1:
            raise ValueError("num_images, images_per_identity and shard_size must be >= 1")


# ---------------------------------------------------------------------------------------------------------------
# spherical harmonics in numpy (same convention as facelight_torch.sh, checked against it in the tests)


@lru_cache(maxsize=None)
def _sh_consts(degree: int) -> tuple[float, ...]:
    out = []
    for l in range(degree + 1):
        for m in range(-l, l + 1):
            am = abs(m)
            k = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - am) / math.factorial(l + am))
            out.append(k * (math.sqrt(2.0) if m != 0 else 1.0))
    return tuple(out)


def sh_basis_np(dirs: np.ndarray, degree: int = SH_DEGREE) -> np.ndarray:
    """Real orthonormal SH (index ``l(l+1)+m``) at unit directions (..., 3) -> (..., (L+1)^2) float64.

    Numpy twin of :func:`facelight_torch.sh.sh_basis` (faster for per-vertex shading).

    Example:
        >>> sh_basis_np(np.array([0.0, 0.0, 1.0]), 1)     # [Y00, c*y, c*z, c*x]
        array([0.28209479, 0.        , 0.48860251, 0.        ])
    """
    d = np.asarray(dirs, np.float64)
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    one = np.ones_like(z)
    P: dict[tuple[int, int], np.ndarray] = {}
    for m in range(degree + 1):
        pmm = one * float(np.prod(np.arange(1, 2 * m, 2))) if m > 0 else one
        P[(m, m)] = pmm
        if m + 1 <= degree:
            P[(m + 1, m)] = z * (2 * m + 1) * pmm
        for l in range(m + 2, degree + 1):
            P[(l, m)] = ((2 * l - 1) * z * P[(l - 1, m)] - (l + m - 1) * P[(l - 2, m)]) / (l - m)
    cs, sn = [one], [np.zeros_like(z)]
    for m in range(1, degree + 1):
        cs.append(cs[-1] * x - sn[-1] * y)
        sn.append(cs[-2] * y + sn[-1] * x)
    consts = _sh_consts(degree)
    cols, i = [], 0
    for l in range(degree + 1):
        for m in range(-l, l + 1):
            v = P[(l, -m)] * sn[-m] if m < 0 else (P[(l, 0)] if m == 0 else P[(l, m)] * cs[m])
            cols.append(consts[i] * v)
            i += 1
    return np.stack(cols, axis=-1)


def clamped_cosine_np(degree: int) -> np.ndarray:
    """``A_l`` per coefficient (K,) for irradiance ``E_lm = A_l L_lm`` (pi, 2pi/3, pi/4, 0, -pi/24, ...)."""
    from facelight_torch.sh import band_of_index, clamped_cosine_bands

    return clamped_cosine_bands(degree).numpy()[band_of_index(degree).numpy()]


def irradiance_sh(sh: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Irradiance ``E(n) = sum_lm A_l L_lm Y_lm(n)`` of radiance SH (C, K) at normals (V, 3) -> (V, C)."""
    sh = np.atleast_2d(np.asarray(sh, np.float64))
    L = int(round(math.sqrt(sh.shape[-1]))) - 1
    Y = sh_basis_np(normals, L)
    return Y @ (sh * clamped_cosine_np(L)[None]).T


# ---------------------------------------------------------------------------------------------------------------
# geometry helpers


class MeshTopology:
    """A triangle mesh's fixed connectivity: midpoint subdivision matrix, per-vertex normals, a smoothing operator.

    Args:
        triangles: (F, 3) int triangles of the base mesh with V vertices.
        num_vertices: V.
        subdivide: number of midpoint subdivisions (0..2); the subdivided surface is the same surface.

    Attributes:
        S: scipy CSR (Vs, V) so that ``S @ base_vertices`` gives the subdivided vertices.
        faces: (Fs, 3) int32 subdivided triangles.

    Example:
        >>> topo = MeshTopology(fm.triangles, 3448, subdivide=1)
        >>> vs = topo.S @ fm.mean                              # (13632, 3)
    """

    def __init__(self, triangles: np.ndarray, num_vertices: int, subdivide: int = 1) -> None:
        import scipy.sparse as sp
        import trimesh

        tri = np.asarray(triangles, np.int64)
        self.base_faces = tri.astype(np.int32)
        self.num_base = int(num_vertices)
        S = sp.identity(self.num_base, format="csr", dtype=np.float64)
        faces = tri
        for _ in range(subdivide):
            n = S.shape[0]
            # subdivide a probe "mesh" whose coordinates are (id, id^2, 0): a new vertex is the midpoint of an
            # edge (a, b), so its coordinates (a+b)/2 and (a^2+b^2)/2 give a and b back (exact in float64)
            probe = np.zeros((n, 3))
            probe[:, 0] = np.arange(n)
            probe[:, 1] = np.arange(n, dtype=np.float64) ** 2
            pv, new_faces = trimesh.remesh.subdivide(probe, faces)
            mids = np.asarray(pv[n:], np.float64)
            s, q = 2 * mids[:, 0], 2 * mids[:, 1]
            disc = np.sqrt(np.maximum(2 * q - s * s, 0))
            a = np.rint((s - disc) / 2).astype(np.int64)
            b = np.rint((s + disc) / 2).astype(np.int64)
            rows = np.concatenate([np.arange(n), n + np.arange(len(mids)), n + np.arange(len(mids))])
            cols = np.concatenate([np.arange(n), a, b])
            vals = np.concatenate([np.ones(n), np.full(len(mids), 0.5), np.full(len(mids), 0.5)])
            M = sp.csr_matrix((vals, (rows, cols)), shape=(n + len(mids), n))
            S = M @ S
            faces = np.asarray(new_faces, np.int64)
        self.S = S.tocsr()
        self.faces = faces.astype(np.int32)
        nv = self.S.shape[0]
        self.num_vertices = nv
        self._inc_base = sp.csr_matrix(
            (np.ones(3 * len(tri)), (tri.reshape(-1), np.repeat(np.arange(len(tri)), 3))), shape=(self.num_base, len(tri)))
        # smoothing operator: average over the 1-ring including the vertex itself
        e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        A = sp.csr_matrix((np.ones(2 * len(e)), (np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]]))),
                          shape=(nv, nv))
        A.data[:] = 1.0
        A = A + sp.identity(nv, format="csr")
        self.smooth = sp.diags(1.0 / np.asarray(A.sum(axis=1)).ravel()) @ A
        self.smooth = self.smooth.tocsr()

    def subdivide_vertices(self, base: np.ndarray) -> np.ndarray:
        """(V, 3) base vertices -> (Vs, 3) subdivided vertices."""
        return np.asarray(self.S @ np.asarray(base, np.float64))

    def base_normals(self, base: np.ndarray) -> np.ndarray:
        """Area-weighted unit vertex normals of the base mesh, (V, 3) float64."""
        v = np.asarray(base, np.float64)
        t = self.base_faces
        fn = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
        n = self._inc_base @ fn
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)

    def normals(self, base: np.ndarray) -> np.ndarray:
        """Smooth unit normals on the subdivided vertices (interpolated base normals), (Vs, 3) float64."""
        n = self.S @ self.base_normals(base)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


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


# ---------------------------------------------------------------------------------------------------------------
# shading


def ggx_specular(normals: np.ndarray, view: np.ndarray, light: np.ndarray, roughness: float, f0: float) -> np.ndarray:
    """Cook-Torrance GGX BRDF times the cosine, ``f_s(l, v) * max(n.l, 0)``, for unit vectors (V, 3) and one
    light direction (3,). Returns (V,)."""
    a = max(float(roughness), 0.02) ** 2
    h = view + light[None]
    h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
    nl = np.clip(normals @ light, 0, None)
    nv = np.clip(np.einsum("ij,ij->i", normals, view), 1e-4, None)
    nh = np.clip(np.einsum("ij,ij->i", normals, h), 0, None)
    vh = np.clip(np.einsum("ij,ij->i", view, h), 0, None)
    D = a * a / (np.pi * (nh * nh * (a * a - 1) + 1) ** 2)
    k = a / 2
    G = (nl / (nl * (1 - k) + k)) * (nv / (nv * (1 - k) + k))
    F = f0 + (1 - f0) * (1 - vh) ** 5
    return D * G * F / (4 * nv) * (nl > 0)


def shade_vertices(
    points: np.ndarray,
    normals: np.ndarray,
    albedo: np.ndarray,
    light_dirs: np.ndarray,
    light_rgb: np.ndarray,
    visibility: np.ndarray | None = None,
    env_sh: np.ndarray | None = None,
    ao: np.ndarray | None = None,
    specular: np.ndarray | None = None,
    roughness: float = 0.4,
    blur: Callable[[np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """Outgoing radiance toward a camera at the origin, per vertex: Lambert + GGX + SH environment.

    ``L = albedo / pi * blur(sum_i I_i V_i max(n.l_i, 0) + ao * E_env(n)) + sum_i I_i V_i F0 s f_ggx(l_i, v) n.l_i``

    Args:
        points: (V, 3) camera-frame positions (the view direction is ``-points``).
        normals: (V, 3) unit normals.
        albedo: (V, 3) linear RGB.
        light_dirs: (k, 3) unit directions toward the lights (k may be 0).
        light_rgb: (k, 3) RGB intensities.
        visibility: (V, k) in [0, 1] (cast shadows) or None (all lit).
        env_sh: (3, K) RGB radiance SH of the environment or None.
        ao: (V,) ambient occlusion of the environment or None.
        specular: (V,) multiplier of F0 = 0.028 or None (no specular).
        roughness: GGX roughness.
        blur: maps (V, 3) irradiance to blurred irradiance (subsurface), or None.

    Returns:
        (V, 3) float64 linear radiance.

    Example:
        >>> n = np.array([[0.0, 0.0, 1.0]]); p = np.array([[0.0, 0.0, -10.0]])
        >>> shade_vertices(p, n, np.ones((1, 3)), np.array([[0.0, 0.0, 1.0]]), np.full((1, 3), np.pi))
        array([[1., 1., 1.]])
    """
    P = np.asarray(points, np.float64)
    N = np.asarray(normals, np.float64)
    Ldir = np.asarray(light_dirs, np.float64).reshape(-1, 3)
    Lrgb = np.asarray(light_rgb, np.float64).reshape(-1, 3)
    cos = np.clip(N @ Ldir.T, 0, None)  # (V, k)
    if visibility is not None:
        cos = cos * visibility
    E = cos @ Lrgb  # (V, 3)
    if env_sh is not None:
        Ee = np.clip(irradiance_sh(env_sh, N), 0, None)
        E = E + (Ee if ao is None else Ee * np.asarray(ao, np.float64)[:, None])
    if blur is not None:
        E = blur(E)
    out = np.asarray(albedo, np.float64) / np.pi * E
    if specular is not None and len(Ldir):
        view = -P / np.maximum(np.linalg.norm(P, axis=1, keepdims=True), 1e-12)
        s = np.asarray(specular, np.float64) * F0_SKIN
        for i in range(len(Ldir)):
            f = ggx_specular(N, view, Ldir[i], roughness, 1.0) * s
            if visibility is not None:
                f = f * visibility[:, i]
            out += f[:, None] * Lrgb[i][None]
    return out


def ray_visibility(mesh_vertices: np.ndarray, mesh_faces: np.ndarray, points: np.ndarray, normals: np.ndarray,
                   dirs: np.ndarray, offset: float = 0.4, min_cos: float = 0.0) -> np.ndarray:
    """Shadow-ray visibility of directions ``dirs`` (k, 3) from ``points`` (V, 3) against a mesh, (V, k) float.

    Rays start ``offset`` (mesh units) off the surface along the normal and the ray; points whose normal faces
    away (``n.l <= min_cos``) get visibility 0 without a ray. Uses embree through ``trimesh.ray``.
    """
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    mesh = trimesh.Trimesh(np.asarray(mesh_vertices, np.float64), np.asarray(mesh_faces), process=False)
    inter = RayMeshIntersector(mesh)
    P = np.asarray(points, np.float64)
    N = np.asarray(normals, np.float64)
    D = np.asarray(dirs, np.float64).reshape(-1, 3)
    vis = np.zeros((len(P), len(D)))
    for i, d in enumerate(D):
        front = (N @ d) > min_cos
        if not front.any():
            continue
        o = P[front] + offset * (N[front] + d[None])
        hit = inter.intersects_any(o, np.repeat(d[None], len(o), axis=0))
        vis[front, i] = 1.0 - hit
    return vis


def ambient_occlusion(mesh_vertices: np.ndarray, mesh_faces: np.ndarray, normals: np.ndarray, n_dirs: int = 32,
                      offset: float = 0.4) -> np.ndarray:
    """Cosine-weighted ambient occlusion per vertex of a mesh, (V,) in [0, 1] (1 = fully open).

    ``n_dirs`` fixed well-spread directions; each vertex uses those in its upper hemisphere.
    """
    from facelight_torch.sh import fibonacci_sphere

    dirs = fibonacci_sphere(n_dirs, dtype=__import__("torch").float64).numpy()
    vis = ray_visibility(mesh_vertices, mesh_faces, mesh_vertices, normals, dirs, offset=offset)
    w = np.clip(normals @ dirs.T, 0, None)
    return (vis * w).sum(1) / np.maximum(w.sum(1), 1e-9)


def apply_response(linear: np.ndarray, gamma: float) -> np.ndarray:
    """Camera response ``clip(x, 0, 1) ** (1 / gamma)``."""
    return np.clip(linear, 0.0, 1.0) ** (1.0 / gamma)


def inverse_response(display: np.ndarray, gamma: float) -> np.ndarray:
    """Inverse of :func:`apply_response` on [0, 1]."""
    return np.clip(display, 0.0, 1.0) ** gamma


# ---------------------------------------------------------------------------------------------------------------
# rasteriser


class Rasterizer:
    """pyrender (EGL) rasteriser of per-vertex colours: no lighting, no gamma, 4x MSAA.

    Args:
        width, height: image size.

    Example:
        >>> r = Rasterizer(168, 192)
        >>> rgb, alpha = r.render(cam, verts, faces, colours)      # (H, W, 3) premultiplied, (H, W) coverage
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
            self._r.delete()
            self._r = None

    def __enter__(self) -> "Rasterizer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _set_camera(self, cam: PinholeCamera, znear: float, zfar: float) -> None:
        key = (cam.fx, cam.fy, cam.cx, cam.cy, znear, zfar)
        if key == self._cam_key:
            return
        if self._cam_node is not None:
            self._scene.remove_node(self._cam_node)
        c = self._pr.IntrinsicsCamera(cam.fx, cam.fy, cam.cx, cam.cy, znear=znear, zfar=zfar)
        self._cam_node = self._scene.add(c, pose=np.eye(4))
        self._cam_key = key

    def render(self, cam: PinholeCamera, vertices: np.ndarray, faces: np.ndarray,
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
