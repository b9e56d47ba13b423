"""Per-vertex shading of the synthetic faces in numpy: SH irradiance, Lambert, GGX specular, SH environment.

The SH helpers are :mod:`facelight_torch.light.sh_numpy`'s evaluation with this package's default degree
(:data:`SH_DEGREE` = 4, the degree of the ground-truth ``sh`` arrays).
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np

__all__ = ["SH_DEGREE", "NUM_SH", "F0_SKIN", "sh_basis_np", "clamped_cosine_np", "irradiance_sh", "ggx_specular",
           "shade_vertices"]

SH_DEGREE = 4
NUM_SH = (SH_DEGREE + 1) ** 2
F0_SKIN = 0.028


def sh_basis_np(dirs: np.ndarray, degree: int = SH_DEGREE) -> np.ndarray:
    """Real orthonormal SH at unit directions (..., 3) -> (..., (L+1)^2): :func:`facelight_torch.light.sh_numpy.sh_basis_np`
    with this module's default degree (the numpy module, so a render worker does not import torch).

    Example:
        >>> sh_basis_np(np.array([0.0, 0.0, 1.0]), 1)     # [Y00, c*y, c*z, c*x]
        array([0.28209479, 0.        , 0.48860251, 0.        ])
    """
    from facelight_torch.light.sh_numpy import sh_basis_np as _basis

    return _basis(dirs, degree)


def clamped_cosine_np(degree: int) -> np.ndarray:
    """``A_l`` per coefficient (K,) for irradiance ``E_lm = A_l L_lm`` (pi, 2pi/3, pi/4, 0, -pi/24, ...).

    Example:
        >>> clamped_cosine_np(1)
        array([3.14159265, 2.0943951 , 2.0943951 , 2.0943951 ])
    """
    from facelight_torch.light.sh_numpy import band_index, clamped_cosine_values

    return np.asarray(clamped_cosine_values(degree), np.float64)[band_index(degree)]


def irradiance_sh(sh: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Irradiance ``E(n) = sum_lm A_l L_lm Y_lm(n)`` of radiance SH (C, K) at normals (V, 3) -> (V, C)."""
    sh = np.atleast_2d(np.asarray(sh, np.float64))
    L = int(round(math.sqrt(sh.shape[-1]))) - 1
    Y = sh_basis_np(normals, L)
    return Y @ (sh * clamped_cosine_np(L)[None]).T


def ggx_specular(normals: np.ndarray, view: np.ndarray, light: np.ndarray, roughness: float, f0: float,
                 nv: np.ndarray | None = None) -> np.ndarray:
    """Cook-Torrance GGX BRDF times the cosine, ``f_s(l, v) * max(n.l, 0)``, for unit vectors (V, 3) and one
    light direction (3,). ``nv``: ``clip(n.v, 1e-4)`` (V,) if the caller has it (the same for every light).
    Returns (V,)."""
    a = max(float(roughness), 0.02) ** 2
    h = view + light[None]
    h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-12)
    nl = np.clip(normals @ light, 0, None)
    if nv is None:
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
    view: np.ndarray | None = None,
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
        view: (V, 3) unit directions toward the camera, ``-points / |points|``, if the caller has them.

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
        if view is None:
            view = -P / np.maximum(np.linalg.norm(P, axis=1, keepdims=True), 1e-12)
        s = np.asarray(specular, np.float64) * F0_SKIN
        nv = np.clip(np.einsum("ij,ij->i", N, view), 1e-4, None)
        for i in range(len(Ldir)):
            f = ggx_specular(N, view, Ldir[i], roughness, 1.0, nv) * s
            if visibility is not None:
                f = f * visibility[:, i]
            out += f[:, None] * Lrgb[i][None]
    return out
