"""Synthetic training faces: the Surrey Face Model rendered offscreen (pyrender, EGL) under known light.

What is rendered (all ranges in :class:`SyntheticConfig`, see ``configs/synthetic.yaml``):

* geometry: random SFM identities (shape coefficients ~ N(0, sigma^2) on the rescaled basis), random blend of
  the 6 expression blendshapes, a small head rotation (yaw/pitch/roll) and a face placed like a Cropped Yale B
  image (eyes at a fixed pixel position and inter-ocular distance, small jitter);
* reflectance (:mod:`facelight_torch.synth.skin`): skin tone, smooth variation, darker brows and lips, eyes, optional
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

Measured (2 shared CPU cores, Mesa llvmpipe): ~54 ms per face in one process (rasterise 15, shadow rays 13,
identity albedo + AO 10 amortised, FaceMesh 8, shading 5); ``--workers 2`` on 512 grey faces: 24 faces/s
including 3 s start-up, 29 faces/s steady. Projected vs detected landmarks: median ~4 px, 95th ~11 px
(inner points ~3.5 / 10 px, face-oval points ~7 / 19 px) on 192 x 168 renders with a moderate light.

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
import json
import math
import os
import sys
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from facelight_torch.atomic import atomic_path, ensure_writable_dir, write_json
from facelight_torch.config import ConfigError, from_dict, load_config, to_dict
from facelight_torch.errors import FacelightError, InputError
from facelight_torch.camera import Camera, rotation_from_euler
from facelight_torch.synth.skin import IBUG_TO_SFM, LUMA, SkinConfig, face_regions, luminance, sample_albedo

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
    exposure_target_range: tuple[float, float] = (0.4, 0.9)  # 95th percentile of the lit face, linear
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
# spherical harmonics in numpy: facelight_torch.light.sh's own numpy evaluation


def sh_basis_np(dirs: np.ndarray, degree: int = SH_DEGREE) -> np.ndarray:
    """Real orthonormal SH at unit directions (..., 3) -> (..., (L+1)^2): :func:`facelight_torch.light.sh.sh_basis_np`
    with this module's default degree.

    Example:
        >>> sh_basis_np(np.array([0.0, 0.0, 1.0]), 1)     # [Y00, c*y, c*z, c*x]
        array([0.28209479, 0.        , 0.48860251, 0.        ])
    """
    from facelight_torch.light.sh import sh_basis_np as _basis

    return _basis(dirs, degree)


def clamped_cosine_np(degree: int) -> np.ndarray:
    """``A_l`` per coefficient (K,) for irradiance ``E_lm = A_l L_lm`` (pi, 2pi/3, pi/4, 0, -pi/24, ...)."""
    from facelight_torch.light.sh import band_of_index, clamped_cosine_bands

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
    """Head -> camera rotation (3, 3): :func:`facelight_torch.camera.rotation_from_euler` (the one convention)."""
    return rotation_from_euler(yaw_deg, pitch_deg, roll_deg)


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
    from facelight_torch.light.sh import fibonacci_sphere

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


# ---------------------------------------------------------------------------------------------------------------
# scenes: everything random about one image


@dataclass
class Scene:
    """All random choices of one image (drawn by :meth:`FaceRenderer.sample_scene`, editable before rendering)."""

    index: int
    identity: int
    expression: np.ndarray  # (6,)
    pose: np.ndarray  # (3,) yaw, pitch, roll degrees
    scale: float  # inter-ocular distance factor
    eye_px: np.ndarray  # (2,) target pixel of the eye centre
    light_dirs: np.ndarray  # (k, 3)
    light_rgb: np.ndarray  # (k, 3) scene units
    env_sh: np.ndarray  # (3, 25) scene units (bands 0-2 used)
    exposure_target: float
    exposure_jitter: float  # log gain
    white_balance: np.ndarray  # (3,)
    gamma: float
    shot_noise: float
    read_noise: float
    jpeg_quality: int  # 0 = no JPEG
    background: np.ndarray  # (3,) linear level
    background_seed: int
    noise_seed: int


def _unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _tint(rng: np.random.Generator, amount: float) -> np.ndarray:
    c = np.clip(1.0 + amount * rng.standard_normal(3), 0.2, None)
    return c / float(c @ LUMA)


def lobe_sh(direction: np.ndarray, degree: int = 2) -> np.ndarray:
    """Radiance SH (K,) of ``max(w . u, 0)`` truncated to ``degree`` (its coefficients are ``A_l Y_lm(u)``)."""
    return clamped_cosine_np(degree) * sh_basis_np(direction, degree)


@dataclass
class _Identity:
    coeffs: np.ndarray
    albedo: Any  # skin.Albedo
    ao: np.ndarray | None  # (Vs,)


class FaceRenderer:
    """Renders synthetic faces of a :class:`SyntheticConfig` image by image (one EGL context per instance).

    Args:
        cfg: the dataset config.
        model_dir: SFM folder (default ``shared_dir()/facemodels/sfm``).
        correspondence: SFM <-> FaceMesh correspondence for projected landmarks; ``"auto"`` loads the bundled
            ``facelight_torch/data/sfm_facemesh.npz`` (NaN projected landmarks if it is missing), None = none.

    Example:
        >>> r = FaceRenderer(SyntheticConfig())
        >>> out = r.render(0)           # dict of per-image arrays, see the module docstring
        >>> out["image"].shape           # (192, 168, 3) uint8 BGR
    """

    def __init__(self, cfg: SyntheticConfig, model_dir: str | os.PathLike | None = None,
                 correspondence: Any = "auto") -> None:
        from facelight_torch.synth.facemodel import FaceModel

        self.cfg = cfg
        self.fm = FaceModel.load(model_dir)
        if self.cfg.face.num_shape_coeffs > self.fm.num_shape_components:
            raise ConfigError(f"face.num_shape_coeffs: {cfg.face.num_shape_coeffs} > the model's "
                              f"{self.fm.num_shape_components} components")
        self.topo = MeshTopology(self.fm.triangles, self.fm.num_vertices, cfg.render.subdivide)
        self.mean_sub = self.topo.subdivide_vertices(self.fm.mean)
        self.regions = face_regions(self.mean_sub)
        c = cfg.camera
        self.camera = Camera.for_frame(c.width, c.height, c.focal_px)
        self.raster = Rasterizer(c.width, c.height)
        self.landmarker = None
        if cfg.detect_landmarks:
            from facelight_torch.face.landmarks import FaceLandmarker

            self.landmarker = FaceLandmarker(static_image_mode=True)
        if isinstance(correspondence, str) and correspondence == "auto":
            from facelight_torch.synth.correspondence import default_path, load_correspondence

            correspondence = load_correspondence() if default_path().is_file() else None
        self.correspondence = correspondence
        self._cache: dict[int, _Identity] = {}

    def close(self) -> None:
        """Release the GL context and MediaPipe."""
        self.raster.close()
        if self.landmarker is not None:
            self.landmarker.close()

    def __enter__(self) -> "FaceRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- randomness ------------------------------------------------------------------------------------------
    def _rng(self, kind: int, index: int) -> np.random.Generator:
        return np.random.default_rng(np.random.SeedSequence(self.cfg.seed, spawn_key=(kind, int(index))))

    def identity(self, j: int) -> _Identity:
        """Shape coefficients, albedo and ambient occlusion of identity ``j`` (cached, deterministic)."""
        if j in self._cache:
            return self._cache[j]
        rng = self._rng(0, j)
        f = self.cfg.face
        coeffs = np.zeros(self.fm.num_shape_components, np.float32)
        coeffs[: f.num_shape_coeffs] = rng.standard_normal(f.num_shape_coeffs) * f.shape_sigma
        alb = sample_albedo(rng, self.mean_sub, self.regions, self.cfg.skin)
        ao = None
        if self.cfg.render.ambient_occlusion:
            base = self.fm.shape(coeffs).astype(np.float64)
            ao_base = ambient_occlusion(base, self.fm.triangles, self.topo.base_normals(base),
                                        self.cfg.render.ao_directions)
            ao = np.asarray(self.topo.S @ ao_base)
        ident = _Identity(coeffs, alb, ao)
        self._cache = {j: ident}  # identities come in runs: keep only the last
        return ident

    def sample_scene(self, index: int) -> Scene:
        """Draw the random choices of image ``index`` (deterministic in seed and index)."""
        cfg = self.cfg
        rng = self._rng(1, index)
        f, lc, cc = cfg.face, cfg.light, cfg.camera
        expr = np.zeros(len(self.fm.blendshape_names))
        if rng.random() < f.expression_prob and len(expr):
            k = int(rng.integers(1, 3))
            idx = rng.choice(len(expr), size=min(k, len(expr)), replace=False)
            expr[idx] = rng.uniform(0, f.expression_max, len(idx))
        pose = rng.uniform(-1, 1, 3) * np.array([f.yaw_deg, f.pitch_deg, f.roll_deg])
        scale = float(np.exp(rng.normal(0, cc.scale_jitter)))
        eye_px = np.asarray(cc.eye_center_px, np.float64) + rng.normal(0, cc.shift_jitter_px, 2)
        probs = np.array([lc.yale_prob, lc.sphere_prob, lc.multi_prob], np.float64)
        mode = int(rng.choice(3, p=probs / probs.sum()))
        main = rng.uniform(*lc.intensity_range)
        if mode == 0:
            from facelight_torch.light.sh import azel_to_direction

            az, el = YALE_AZEL[int(rng.integers(len(YALE_AZEL)))]
            dirs = azel_to_direction(float(az), float(el)).numpy().reshape(1, 3)
            ints = np.array([main])
        elif mode == 1:
            dirs = _unit(rng, 1)
            ints = np.array([main])
        else:
            k = int(rng.integers(2, MAX_LIGHTS + 1))
            dirs = _unit(rng, k)
            ints = np.concatenate([[main], main * rng.uniform(*lc.secondary_range, k - 1)])
        coloured = lc.coloured and cc.colour
        cols = np.stack([_tint(rng, lc.tint) if coloured else np.ones(3) for _ in range(len(dirs))])
        env = np.zeros((3, NUM_SH))
        if rng.random() < lc.env_prob:
            amb = rng.uniform(*lc.ambient_range) * main
            c0 = amb / np.pi  # uniform radiance whose irradiance is amb
            n_lobes = int(rng.integers(0, lc.env_lobes_max + 1))
            for _ in range(n_lobes):
                b = rng.uniform(*lc.lobe_range) * main / np.pi
                col = _tint(rng, lc.tint) if coloured else np.ones(3)
                env[:, :9] += b * col[:, None] * lobe_sh(_unit(rng, 1)[0])[None]
                c0 += 0.04 * b  # keeps the truncated lobe's negative part (-0.04 b) covered
            env[:, 0] += c0 * math.sqrt(4 * math.pi) * (_tint(rng, lc.tint * 0.5) if coloured else np.ones(3))
        wb = np.ones(3)
        if cc.colour:
            wb = np.exp(rng.normal(0, cc.white_balance_jitter, 3))
            wb /= float(wb @ LUMA)
        jpeg = int(rng.integers(cc.jpeg_quality_range[0], cc.jpeg_quality_range[1] + 1)) if rng.random() < cc.jpeg_prob else 0
        bg = rng.uniform(*cc.background_range) * (_tint(rng, 0.2) if cc.colour else np.ones(3))
        return Scene(
            index=int(index), identity=int(index) // cfg.images_per_identity, expression=expr, pose=pose,
            scale=scale, eye_px=eye_px, light_dirs=dirs, light_rgb=ints[:, None] * cols, env_sh=env,
            exposure_target=float(rng.uniform(*cc.exposure_target_range)),
            exposure_jitter=float(rng.normal(0, cc.exposure_jitter)), white_balance=wb,
            gamma=float(rng.uniform(*cc.gamma_range)), shot_noise=float(rng.uniform(*cc.shot_noise_range)),
            read_noise=float(rng.uniform(*cc.read_noise_range)), jpeg_quality=jpeg, background=bg,
            background_seed=int(rng.integers(2 ** 31)), noise_seed=int(rng.integers(2 ** 31)),
        )

    # -- geometry --------------------------------------------------------------------------------------------
    def place(self, base: np.ndarray, scene: Scene) -> tuple[np.ndarray, np.ndarray]:
        """Head vertices (V, 3) -> camera frame (V, 3) and the rotation (3, 3), Yale-like framing."""
        R = rotation_matrix(*scene.pose)
        eyes = [base[list(e)].mean(axis=0) for e in _EYE_VERTS]
        centre = (eyes[0] + eyes[1]) / 2
        c = self.cfg.camera
        if c.distance_mm is not None:
            dist = c.distance_mm
        else:
            dist = self.camera.focal * float(np.linalg.norm(eyes[1] - eyes[0])) / (c.interocular_px * scene.scale)
        ray = self.camera.ray(scene.eye_px)
        anchor = ray * (dist / -ray[2])
        return (base - centre) @ R.T + anchor, R

    def _blur(self, strength: float) -> Callable[[np.ndarray], np.ndarray]:
        W = self.topo.smooth
        steps = (4 * self.cfg.render.subdivide + 2, 2 * self.cfg.render.subdivide + 1, self.cfg.render.subdivide)
        mix = np.array([1.0, 0.7, 0.4]) * strength

        def blur(E: np.ndarray) -> np.ndarray:
            out = E.copy()
            for ch in range(3):
                b = E[:, ch]
                for _ in range(steps[ch]):
                    b = W @ b
                out[:, ch] = (1 - mix[ch]) * E[:, ch] + mix[ch] * b
            return out

        return blur

    # -- rendering -------------------------------------------------------------------------------------------
    def render(self, index_or_scene: int | Scene) -> dict[str, Any]:
        """Render one image; returns the per-image arrays of the shard format (singular names, no batch axis):
        ``image, sh, env_sh, landmarks, landmarks_proj, mask, identity, albedo, rotation, light_dirs,
        light_intensity, light_rgb, exposure, gamma, expression, pose, index``."""
        scene = index_or_scene if isinstance(index_or_scene, Scene) else self.sample_scene(index_or_scene)
        cfg = self.cfg
        rc, cc = cfg.render, cfg.camera
        ident = self.identity(scene.identity)
        base = self.fm.shape(ident.coeffs, scene.expression.astype(np.float32)).astype(np.float64)
        verts, R = self.place(base, scene)
        P = self.topo.subdivide_vertices(verts)
        N = self.topo.normals(verts)
        dirs, rgb = scene.light_dirs, scene.light_rgb
        if rc.shadows and len(dirs):
            vis = ray_visibility(verts, self.fm.triangles, P, N, dirs)
        else:
            vis = None
        alb = ident.albedo
        lin = shade_vertices(
            P, N, alb.albedo, dirs, rgb, visibility=vis, env_sh=scene.env_sh[:, :9],
            ao=ident.ao, specular=alb.specular if rc.specular else None, roughness=alb.roughness,
            blur=self._blur(alb.subsurface) if rc.subsurface and alb.subsurface > 0 else None,
        )
        # automatic exposure on the visible face, bounded by the gain the main light alone would need
        view = -P / np.linalg.norm(P, axis=1, keepdims=True)
        front = (np.einsum("ij,ij->i", N, view) > 0.3) & (self.regions.face > 0.5)
        if not front.any():
            front = np.ones(len(P), bool)
        lum = lin @ LUMA.astype(np.float64)
        p95 = float(np.percentile(lum[front], 95))
        main = float(rgb[0] @ LUMA) if len(rgb) else 1.0
        ref = float(np.percentile(luminance(alb.albedo)[front], 95)) * main / np.pi
        gain = min(scene.exposure_target / max(p95, 1e-9), cc.max_gain * scene.exposure_target / max(ref, 1e-9))
        gain *= math.exp(scene.exposure_jitter)
        cam_lin = lin * gain * scene.white_balance[None]
        if cc.colour:
            vcol = apply_response(cam_lin, scene.gamma)
        else:
            vcol = np.repeat(apply_response(cam_lin @ LUMA.astype(np.float64), scene.gamma)[:, None], 3, axis=1)
        rgb_img, alpha = self.raster.render(self.camera, P, self.topo.faces, vcol)
        img = self._finish(rgb_img, alpha, scene)
        # ground truth
        k = len(dirs)
        sh = scene.env_sh.copy()
        if k:
            sh += rgb.T @ sh_basis_np(dirs, SH_DEGREE)
        sh = sh * (gain * scene.white_balance)[:, None]
        env = scene.env_sh * (gain * scene.white_balance)[:, None]
        light_dirs = np.zeros((MAX_LIGHTS, 3), np.float32)
        light_dirs[:k] = dirs
        light_rgb = np.zeros((MAX_LIGHTS, 3), np.float32)
        light_rgb[:k] = rgb * gain * scene.white_balance[None]
        light_int = np.zeros(MAX_LIGHTS, np.float32)
        light_int[:k] = light_rgb[:k] @ LUMA
        lm = np.full((NUM_LANDMARKS, 2), np.nan, np.float32)
        if self.landmarker is not None:
            det = self.landmarker.detect(img)
            if det is not None:
                lm = det[:, :2].astype(np.float32)
        lmp = np.full((NUM_LANDMARKS, 2), np.nan, np.float32)
        if self.correspondence is not None:
            lmp = self.camera.project(self.correspondence.points(verts, self.fm.triangles)).astype(np.float32)
        return {
            "image": img,
            "sh": sh.astype(np.float32),
            "env_sh": env.astype(np.float32),
            "landmarks": lm,
            "landmarks_proj": lmp,
            "mask": (alpha >= 0.5).astype(np.uint8),
            "identity": np.int32(scene.identity),
            "albedo": np.float32(alb.mean),
            "rotation": R.astype(np.float32),
            "light_dirs": light_dirs,
            "light_intensity": light_int,
            "light_rgb": light_rgb,
            "exposure": np.float32(gain),
            "gamma": np.float32(scene.gamma),
            "expression": scene.expression.astype(np.float32),
            "pose": scene.pose.astype(np.float32),
            "index": np.int64(scene.index),
        }

    def _finish(self, rgb: np.ndarray, alpha: np.ndarray, scene: Scene) -> np.ndarray:
        """Background, sensor noise, quantisation and JPEG: premultiplied display RGB -> uint8 BGR."""
        import cv2

        cc = self.cfg.camera
        H, W = alpha.shape
        brng = np.random.default_rng(scene.background_seed)
        grid = np.exp(0.35 * brng.standard_normal((4, 4, 1)))
        bg = cv2.resize(grid.astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)[..., None] * scene.background
        if not cc.colour:
            bg = np.repeat(bg @ LUMA[:, None], 3, axis=2)
        disp = rgb + (1 - alpha)[..., None] * apply_response(bg, scene.gamma)
        if not cc.colour:
            disp = disp[..., :1]
        lin = inverse_response(disp, scene.gamma)
        nrng = np.random.default_rng(scene.noise_seed)
        sigma = np.sqrt(scene.shot_noise * lin + scene.read_noise ** 2)
        lin = lin + sigma * nrng.standard_normal(lin.shape).astype(np.float32)
        out = np.clip(np.rint(apply_response(lin, scene.gamma) * 255.0), 0, 255).astype(np.uint8)
        out = np.ascontiguousarray(out[..., ::-1] if cc.colour else out[..., 0])
        if scene.jpeg_quality > 0:
            ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, scene.jpeg_quality])
            if not ok:
                raise FacelightError(f"JPEG encoding failed for image {scene.index}")
            out = cv2.imdecode(buf, cv2.IMREAD_COLOR if cc.colour else cv2.IMREAD_GRAYSCALE)
        if out.ndim == 2:
            out = np.repeat(out[..., None], 3, axis=2)
        return np.ascontiguousarray(out)


# ---------------------------------------------------------------------------------------------------------------
# dataset: shards, manifest, workers

SHARD_ARRAYS: dict[str, str] = {  # per-image key -> shard array name
    "image": "images", "sh": "sh", "env_sh": "env_sh", "landmarks": "landmarks", "landmarks_proj": "landmarks_proj",
    "mask": "mask", "identity": "identity", "albedo": "albedo", "rotation": "rotation", "light_dirs": "light_dirs",
    "light_intensity": "light_intensity", "light_rgb": "light_rgb", "exposure": "exposure", "gamma": "gamma",
    "expression": "expression", "pose": "pose", "index": "index",
}
REQUIRED_ARRAYS = ("images", "sh", "landmarks", "landmarks_proj", "mask", "identity", "albedo", "rotation",
                   "light_dirs", "light_intensity")


def shard_name(i: int) -> str:
    """File name of shard ``i``: ``shard_00000.npz``."""
    return f"shard_{i:05d}.npz"


def write_npz_deterministic(path: str | os.PathLike, arrays: dict[str, np.ndarray], compress: bool = True) -> None:
    """``np.savez`` with fixed zip timestamps and sorted members, so equal arrays give equal bytes."""
    method = zipfile.ZIP_DEFLATED if compress else zipfile.ZIP_STORED
    with zipfile.ZipFile(path, "w", compression=method, allowZip64=True) as zf:
        for name in sorted(arrays):
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = method
            info.external_attr = 0o644 << 16
            if compress:  # fast deflate level (the field is private: _compresslevel <= 3.12, compress_level 3.13)
                for attr in ("compress_level", "_compresslevel"):
                    with contextlib.suppress(AttributeError):
                        setattr(info, attr, 1)
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(arrays[name]), allow_pickle=False)


def sha256_file(path: str | os.PathLike) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def render_shard(renderer: FaceRenderer, shard: int, first: int, count: int, out_dir: str | os.PathLike,
                 progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Render images ``first .. first+count-1`` into ``out_dir/shard_XXXXX.npz`` (atomically).

    Returns the manifest entry ``{file, index, first, count, sha256, seconds}``.
    """
    t0 = time.perf_counter()
    items = []
    for i in range(first, first + count):
        items.append(renderer.render(i))
        if progress is not None:
            progress(1)
    arrays = {SHARD_ARRAYS[k]: np.stack([it[k] for it in items]) for k in SHARD_ARRAYS}
    target = Path(out_dir) / shard_name(shard)
    with atomic_path(target) as tmp:
        write_npz_deterministic(tmp, arrays, renderer.cfg.compress)
        tmp.chmod(0o644)
    return {"file": target.name, "index": shard, "first": first, "count": count, "sha256": sha256_file(target),
            "seconds": round(time.perf_counter() - t0, 3)}


# worker process state (one renderer per process)
_W: dict[str, Any] = {}


def _worker_init(cfg_dict: dict, model_dir: str | None, out_dir: str, queue: Any, single_thread: bool) -> None:
    if single_thread:
        for k in ("LP_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            os.environ[k] = "1"
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    with contextlib.suppress(Exception):
        import cv2

        cv2.setNumThreads(1)
    _W["cfg"] = from_dict(SyntheticConfig, cfg_dict)
    _W["model_dir"] = model_dir
    _W["out"] = out_dir
    _W["queue"] = queue
    _W["renderer"] = None


def _worker_task(task: tuple[int, int, int]) -> dict[str, Any]:
    if _W["renderer"] is None:
        _W["renderer"] = FaceRenderer(_W["cfg"], _W["model_dir"])
    q = _W["queue"]
    return render_shard(_W["renderer"], *task, _W["out"], progress=(lambda n: q.put(n)) if q is not None else None)


def _plan(total: int, shard_size: int) -> list[tuple[int, int, int]]:
    return [(s, f, min(shard_size, total - f)) for s, f in enumerate(range(0, total, shard_size))]


def _manifest_base(cfg: SyntheticConfig, total: int) -> dict[str, Any]:
    return {"format": FORMAT, "version": VERSION, "seed": cfg.seed, "num_images": total,
            "shard_size": cfg.shard_size, "config": json.loads(json.dumps(to_dict(cfg))), "complete": False,
            "shards": []}


def _read_manifest(path: Path) -> dict[str, Any]:
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: unreadable manifest ({e}); delete the folder's manifest.json to start over") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise InputError(f"{path}: not a render-faces manifest (format {m.get('format') if isinstance(m, dict) else None!r})")
    if m.get("version") != VERSION:
        raise InputError(f"{path}: dataset version {m.get('version')} but this code writes version {VERSION}")
    return m


def _diff_keys(a: Any, b: Any, where: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff_keys(a.get(k), b.get(k), f"{where}.{k}" if where else str(k))
        return out
    return [] if a == b else [where]


def render_dataset(cfg: SyntheticConfig, out_dir: str | os.PathLike, workers: int = 1, limit: int | None = None,
                   model_dir: str | os.PathLike | None = None, progress: bool = True) -> dict[str, Any]:
    """Render (or resume) a dataset into ``out_dir``; returns the final manifest plus timing fields.

    Shards already listed in ``manifest.json`` whose file exists with the recorded sha256 and count are kept;
    every other shard is (re-)rendered. A manifest written by a different config or seed is an error naming
    the differing keys. Stale temporary files of an interrupted run are removed.
    """
    out = ensure_writable_dir(out_dir)
    total = cfg.num_images if limit is None else max(0, min(cfg.num_images, int(limit)))
    if total < 1:
        raise ConfigError(f"nothing to render: num_images={cfg.num_images}, limit={limit}")
    plan = _plan(total, cfg.shard_size)
    mpath = out / "manifest.json"
    manifest = _manifest_base(cfg, total)
    done: dict[int, dict] = {}
    if mpath.exists():
        old = _read_manifest(mpath)
        diff = _diff_keys(old.get("config"), manifest["config"])
        if diff or old.get("shard_size") != cfg.shard_size or old.get("seed") != cfg.seed:
            raise FacelightError(f"{mpath}: the folder holds a dataset rendered with a different config "
                                 f"(differs in {', '.join(diff) or 'seed/shard_size'}); use another --out folder")
        by_index = {int(s["index"]): s for s in old.get("shards", []) if isinstance(s, dict) and "index" in s}
        for s, f, c in plan:
            e = by_index.get(s)
            p = out / shard_name(s)
            if e and e.get("first") == f and e.get("count") == c and p.is_file() and sha256_file(p) == e.get("sha256"):
                done[s] = e
    for stale in list(out.glob(".shard_*.npz.*.tmp.npz")) + list(out.glob(".manifest.json.*.tmp.json")):
        with contextlib.suppress(OSError):
            stale.unlink()

    def save(complete: bool) -> None:
        manifest["shards"] = [done[s] for s in sorted(done)]
        manifest["complete"] = complete
        write_json(mpath, manifest)

    todo = [t for t in plan if t[0] not in done]
    save(not todo)
    n_todo = sum(c for _, _, c in todo)
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_todo, unit="face", desc="render-faces", file=sys.stderr, dynamic_ncols=True)
    first_tick: list[float] = []

    def tick(n: int) -> None:
        if not first_tick:
            first_tick.append(time.perf_counter())
        if bar is not None:
            bar.update(n)

    try:
        if todo and workers <= 1:
            with FaceRenderer(cfg, model_dir) as r:
                for task in todo:
                    done[task[0]] = render_shard(r, *task, out, progress=tick)
                    save(len(done) == len(plan))
        elif todo:
            import multiprocessing as mp
            import queue as queue_mod

            ctx = mp.get_context("spawn")
            q = ctx.Queue()
            args = (to_dict(cfg), None if model_dir is None else str(model_dir), str(out), q, True)
            with ctx.Pool(min(workers, len(todo)), initializer=_worker_init, initargs=args) as pool:
                pending = pool.imap_unordered(_worker_task, todo)
                remaining = len(todo)
                while remaining:
                    try:
                        entry = pending.next(timeout=0.2)
                    except mp.TimeoutError:
                        entry = None
                    while True:
                        try:
                            tick(q.get_nowait())
                        except queue_mod.Empty:
                            break
                    if entry is not None:
                        done[int(entry["index"])] = entry
                        remaining -= 1
                        save(len(done) == len(plan))
                while True:  # late progress messages
                    try:
                        tick(q.get(timeout=0.05))
                    except queue_mod.Empty:
                        break
    finally:
        if bar is not None:
            bar.close()
    t1 = time.perf_counter()
    save(len(done) == len(plan))
    result = dict(manifest)
    result["rendered"] = n_todo
    result["seconds"] = t1 - t0
    result["startup_seconds"] = (first_tick[0] - t0) if first_tick else 0.0
    return result


def load_dataset(path: str | os.PathLike, verify: bool = True, allow_incomplete: bool = False) -> dict[str, np.ndarray]:
    """Load a rendered dataset: every shard's arrays concatenated in index order.

    Args:
        path: the folder written by ``facelight render-faces``.
        verify: check every shard's sha256 against the manifest.
        allow_incomplete: load the finished shards of an unfinished render instead of raising.

    Raises:
        InputError: missing/unreadable manifest, a missing, corrupt or mismatching shard (named), or an
            unfinished dataset.

    Example:
        >>> d = load_dataset("/tmp/faces"); d["images"].shape
        (512, 192, 168, 3)
    """
    folder = Path(path)
    mpath = folder / "manifest.json"
    if not mpath.is_file():
        raise InputError(f"{mpath}: not found; {folder} is not a render-faces output folder")
    m = _read_manifest(mpath)
    if not m.get("complete") and not allow_incomplete:
        raise InputError(f"{mpath}: the dataset is incomplete ({len(m.get('shards', []))} shards done); "
                         f"resume with: facelight render-faces --config ... --out {folder}")
    parts: dict[str, list[np.ndarray]] = {}
    shards = sorted(m.get("shards", []), key=lambda s: int(s["index"]))
    if not shards:
        raise InputError(f"{mpath}: no finished shards")
    for s in shards:
        p = folder / str(s["file"])
        if not p.is_file():
            raise InputError(f"{p}: shard listed in the manifest is missing; re-run render-faces with --out {folder}")
        if verify and sha256_file(p) != s.get("sha256"):
            raise InputError(f"{p}: corrupt shard (sha256 differs from the manifest); delete it and re-run "
                             f"render-faces with --out {folder} to re-render it")
        try:
            with np.load(p, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except Exception as e:
            raise InputError(f"{p}: unreadable shard ({e}); delete it and re-run render-faces") from None
        missing = [k for k in REQUIRED_ARRAYS if k not in arrays]
        if missing:
            raise InputError(f"{p}: shard lacks arrays {missing}")
        for k, a in arrays.items():
            if len(a) != int(s["count"]):
                raise InputError(f"{p}: array {k} has {len(a)} rows, the manifest says {s['count']}")
            parts.setdefault(k, []).append(a)
    return {k: np.concatenate(v) for k, v in parts.items()}


# ---------------------------------------------------------------------------------------------------------------
# command line


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Options of ``facelight render-faces``."""
    parser.add_argument("--config", required=True, help="YAML config (see configs/synthetic.yaml)")
    parser.add_argument("--out", required=True, help="output folder (resumed if it holds a partial render)")
    parser.add_argument("--workers", type=int, default=1, help="worker processes, each with its own EGL renderer")
    parser.add_argument("--limit", type=int, default=None, help="render only the first N images")
    parser.add_argument("--seed", type=int, default=None, help="override the config's seed")
    parser.add_argument("--model-dir", default=None, help="SFM folder (default: shared_dir()/facemodels/sfm)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    """Run ``facelight render-faces``; prints one summary line with the throughput."""
    cfg = load_config(SyntheticConfig, args.config)
    if args.seed is not None:
        if args.seed < 0:
            raise ConfigError(f"--seed must be >= 0, got {args.seed}")
        cfg.seed = int(args.seed)
    if args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    if args.limit is not None and args.limit < 1:
        raise ConfigError(f"--limit must be >= 1, got {args.limit}")
    res = render_dataset(cfg, args.out, workers=args.workers, limit=args.limit, model_dir=args.model_dir,
                         progress=not args.no_progress)
    n, secs, start = res["rendered"], res["seconds"], res["startup_seconds"]
    if n == 0:
        print(f"render-faces: nothing to render, all {len(res['shards'])} shards of {res['num_images']} images are "
              f"finished and verified: {Path(args.out) / 'manifest.json'}")
        return 0
    kept = len(res["shards"])
    rate = n / secs if secs > 0 else float("nan")
    steady = n / (secs - start) if secs - start > 0 else float("nan")
    state = "complete" if res["complete"] else "incomplete"
    print(f"render-faces: {n} faces rendered in {secs:.1f} s = {rate:.1f} faces/s "
          f"({steady:.1f} faces/s after {start:.1f} s start-up, {args.workers} worker(s)); "
          f"{res['num_images']} images in {kept} shards, {state}: {Path(args.out) / 'manifest.json'}")
    return 0
