"""Real spherical harmonics (SH): evaluation, projection of lights, rotation, dominant direction, pictures.

Conventions (see CONVENTIONS.md): orthonormal real SH on the unit sphere, no Condon-Shortley phase,
coefficient index ``k = l * (l + 1) + m`` for ``l = 0..L`` and ``m = -l..l`` so that ``K = (L + 1) ** 2``.
Band 1 is ``Y_{1,-1} = c y``, ``Y_{1,0} = c z``, ``Y_{1,1} = c x`` with ``c = sqrt(3 / (4 pi))``.
Directions are unit 3-vectors in the camera frame: x = image right, y = up, z = toward the camera.

Example:
    >>> import torch
    >>> d = torch.tensor([[0.0, 0.0, 1.0]])
    >>> e = project_directional(d, degree=2)          # (1, 9) SH of a unit delta light from the camera
    >>> optimal_linear_direction(e)
    tensor([[0., 0., 1.]])
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from facelight_torch.errors import InputError
from facelight_torch.light.core import C1, LUMA
from facelight_torch.light.sh_numpy import (MAX_DEGREE, band_index, check_degree, clamped_cosine_values, degree_of,
                                            fibonacci_sphere_np, latlong_directions_np, num_coeffs, rotate_sh_np,
                                            rotation_constants, sh_basis_np, sh_columns)

__all__ = [
    "num_coeffs",
    "degree_of",
    "band_of_index",
    "sh_basis",
    "sh_basis_np",
    "project_directional",
    "optimal_linear_direction",
    "sh_intensity",
    "clamped_cosine_bands",
    "irradiance_from_radiance",
    "rotate_sh",
    "rotate_sh_np",
    "fibonacci_sphere",
    "latlong_directions",
    "latlong_image",
    "azel_to_direction",
    "direction_to_azel",
    "SHBasis",
    "MAX_DEGREE",
]

def band_of_index(degree: int) -> Tensor:
    """Band ``l`` of every coefficient index, shape (K,).

    Example:
        >>> band_of_index(2)
        tensor([0, 1, 1, 1, 2, 2, 2, 2, 2])
    """
    return torch.from_numpy(band_index(degree))


def _describe(x: object) -> str:
    """``tensor (2, 3) torch.int64`` / ``list``: what a wrong argument is, for an error message."""
    if isinstance(x, Tensor):
        return f"tensor {tuple(x.shape)} {x.dtype}"
    if isinstance(x, np.ndarray):
        return f"ndarray {x.shape} {x.dtype}"
    return type(x).__name__


def _check_dirs(dirs: Tensor) -> None:
    if not isinstance(dirs, Tensor):
        raise TypeError(f"directions must be a torch.Tensor, got {type(dirs).__name__}")
    if dirs.ndim < 1 or dirs.shape[-1] != 3:
        raise InputError(f"directions must have shape (..., 3), got {tuple(dirs.shape)}")
    if not dirs.is_floating_point():
        raise TypeError(f"directions must be floating point, got {dirs.dtype}")


def sh_basis(dirs: Tensor, degree: int) -> Tensor:
    """Evaluate the real orthonormal SH basis at directions.

    Args:
        dirs: (..., 3) unit directions (they are not re-normalised).
        degree: maximum degree L (0..8).

    Returns:
        (..., K) basis values, ``K = (L + 1) ** 2``, in the order of CONVENTIONS.md.

    Example:
        >>> sh_basis(torch.tensor([0.0, 1.0, 0.0]), 1)   # Y00, Y1-1 = c*y, Y10 = c*z, Y11 = c*x
        tensor([0.2821, 0.4886, 0.0000, 0.0000])
    """
    check_degree(degree)
    _check_dirs(dirs)
    return torch.stack(sh_columns(dirs[..., 0], dirs[..., 1], dirs[..., 2], degree), dim=-1)


def project_directional(dirs: Tensor, degree: int, intensity: Tensor | float = 1.0) -> Tensor:
    """SH coefficients of a distant delta (directional) light: ``intensity * Y(w)``.

    Args:
        dirs: (..., 3) unit light directions (towards the light).
        degree: maximum degree L.
        intensity: scalar or tensor broadcastable to (...,).

    Returns:
        (..., K) coefficients.

    Example:
        >>> project_directional(torch.tensor([0.0, 0.0, 1.0]), 1)      # [Y00, c y, c z, c x] at +z
        tensor([0.2821, 0.0000, 0.4886, 0.0000])
    """
    basis = sh_basis(dirs, degree)
    if isinstance(intensity, Tensor):
        return basis * intensity.unsqueeze(-1)
    return basis * float(intensity)


def optimal_linear_direction(sh: Tensor, eps: float = 1e-12) -> Tensor:
    """Dominant light direction: the normalised first-order part of the light (Sloan's optimal linear direction).

    Args:
        sh: (..., K) with K >= 4.

    Returns:
        (..., 3) unit direction (x, y, z) = normalise(c_{1,1}, c_{1,-1}, c_{1,0}); zero where band 1 is zero.

    Example:
        >>> optimal_linear_direction(project_directional(torch.tensor([0.6, 0.0, 0.8]), 2))
        tensor([0.6000, 0.0000, 0.8000])
    """
    if sh.shape[-1] < 4:
        raise InputError(f"need at least 4 SH coefficients for a direction, got {sh.shape[-1]}")
    v = torch.stack([sh[..., 3], sh[..., 1], sh[..., 2]], dim=-1)
    n = v.norm(dim=-1, keepdim=True)
    return torch.where(n > eps, v / n.clamp_min(eps), torch.zeros_like(v))


def sh_intensity(sh: Tensor) -> Tensor:
    """Intensity of the directional light that has the same band-1 energy: ``|c_1| / sqrt(3 / 4 pi)``.

    For ``project_directional(d, L, s)`` this returns ``s``. Shape (..., K) -> (...,).

    Example:
        >>> sh_intensity(project_directional(torch.tensor([0.0, 1.0, 0.0]), 2, 3.0))
        tensor(3.)
    """
    if sh.shape[-1] < 4:
        raise InputError(f"need at least 4 SH coefficients, got {sh.shape[-1]}")
    return sh[..., 1:4].norm(dim=-1) / C1


def clamped_cosine_bands(degree: int) -> Tensor:
    """Zonal coefficients ``A_l`` of the clamped cosine ``max(cos, 0)`` (Ramamoorthi & Hanrahan 2001), (L+1,).

    Irradiance is ``E_lm = A_l * L_lm``: A_0 = pi, A_1 = 2 pi / 3, A_2 = pi / 4, A_3 = 0, A_4 = -pi / 24.

    Example:
        >>> clamped_cosine_bands(2)                      # pi, 2 pi / 3, pi / 4
        tensor([3.1416, 2.0944, 0.7854], dtype=torch.float64)
    """
    return torch.tensor(clamped_cosine_values(degree), dtype=torch.float64)


def irradiance_from_radiance(sh: Tensor) -> Tensor:
    """Convolve radiance SH (..., K) with the clamped cosine: the irradiance SH (..., K).

    Raises :class:`~facelight_torch.errors.InputError` unless ``sh`` is a floating-point tensor.

    Example:
        >>> irradiance_from_radiance(torch.tensor([1.0, 0.0, 1.0, 0.0]))
        tensor([3.1416, 0.0000, 2.0944, 0.0000])
    """
    if not isinstance(sh, Tensor) or not sh.is_floating_point() or sh.ndim < 1:
        raise InputError(f"sh must be a floating-point tensor (..., K), got {_describe(sh)}")
    L = degree_of(sh.shape[-1])
    a = clamped_cosine_bands(L).to(sh)
    return sh * a[band_of_index(L)]


def rotate_sh(sh: Tensor, R: Tensor) -> Tensor:
    """Rotate a light: coefficients of ``E'(w) = E(R^T w)``, i.e. the light turned by R.

    Closed form, the same fact as :func:`~facelight_torch.light.sh_numpy.rotate_sh_np` (band 1 is a permutation
    of R, band l >= 2 the fixed factors of :func:`~facelight_torch.light.sh_numpy.rotation_constants` around the
    l-fold Kronecker power of R^T, applied axis by axis). Differentiable in both arguments.

    Args:
        sh: (..., K) coefficients.
        R: (3, 3) or (..., 3, 3) rotation matrices broadcastable with ``sh``'s batch shape.

    Returns:
        (..., K) rotated coefficients.

    Example:
        >>> R = torch.tensor([[0., 0., 1.], [0., 1., 0.], [-1., 0., 0.]])   # +z -> +x
        >>> e = project_directional(torch.tensor([0., 0., 1.]), 2)
        >>> optimal_linear_direction(rotate_sh(e, R)).round(decimals=6)
        tensor([1., 0., 0.])
    """
    if not isinstance(R, Tensor) or R.shape[-2:] != (3, 3):
        raise InputError(f"R must be a tensor of shape (..., 3, 3), got {getattr(R, 'shape', type(R))}")
    L = degree_of(sh.shape[-1])
    Rc = R.to(sh.dtype)
    batch = torch.broadcast_shapes(sh.shape[:-1], Rc.shape[:-2])
    s = sh.expand(*batch, sh.shape[-1])
    Rb = Rc.expand(*batch, 3, 3)
    out = [s[..., :1]]
    if L >= 1:
        perm = [1, 2, 0]  # band 1 = c (y, z, x)
        out.append(torch.einsum("...b,...ab->...a", s[..., 1:4], Rb[..., perm, :][..., :, perm]))
    for l, (M_np, B_np) in enumerate(rotation_constants(L), start=2):
        M = torch.as_tensor(M_np, dtype=sh.dtype, device=sh.device)
        B = torch.as_tensor(B_np, dtype=sh.dtype, device=sh.device)
        v = s[..., l * l:(l + 1) ** 2] @ M  # (..., 3^l)
        for _ in range(l):  # v @ (R^T)^(x)l: contract the leading axis with R^T, put the result last
            v = torch.einsum("...ir,...ai->...ra", v.reshape(*batch, 3, -1), Rb).reshape(*batch, -1)
        out.append(v @ B)
    return torch.cat(out, dim=-1)


def fibonacci_sphere(n: int, dtype: torch.dtype = torch.float32, hemisphere: bool = False) -> Tensor:
    """``n`` near-uniform unit directions (Fibonacci lattice), (n, 3). With ``hemisphere`` only z >= 0.

    Example:
        >>> fibonacci_sphere(100).shape
        torch.Size([100, 3])
    """
    return torch.from_numpy(fibonacci_sphere_np(n, hemisphere)).to(dtype)


def latlong_directions(height: int, dtype: torch.dtype = torch.float32) -> Tensor:
    """Directions of a latitude-longitude map of size (height, 2 * height), shape (H, 2H, 3).

    Column = longitude from -180 deg (left) to +180 deg (right), 0 = toward the camera (+z), -90 = image left
    (-x); row = latitude from +90 (top, +y) to -90 (bottom). Pixel centres.

    Example:
        >>> d = latlong_directions(4)
        >>> d.shape, d[2, 4]                  # lat -22.5 deg, lon +22.5 deg
        (torch.Size([4, 8, 3]), tensor([ 0.3536, -0.3827,  0.8536]))
    """
    return torch.from_numpy(latlong_directions_np(height)).to(dtype)


def latlong_image(sh: Tensor, height: int = 64, scale: float | None = None) -> np.ndarray:
    """A picture of a light as a latitude-longitude map, uint8 RGB (H, 2H, 3).

    Positive values are drawn in red-yellow, negative lobes in blue (as in the paper's figures).
    ``sh`` is (K,) grey or (3, K) RGB (the luminance is drawn). ``scale`` maps |value| to full colour
    (default: the maximum absolute value).

    Example:
        >>> img = latlong_image(project_directional(torch.tensor([0.0, 0.0, 1.0]), 2), height=8)
        >>> img.shape, img.dtype, img[4, 8].tolist()        # light from the camera: the centre is the brightest
        ((8, 16, 3), dtype('uint8'), [255, 217, 0])
    """
    sh = torch.as_tensor(sh, dtype=torch.float64)
    if sh.ndim == 2:
        if sh.shape[0] != 3:
            raise InputError(f"RGB SH must be (3, K), got {tuple(sh.shape)}")
        sh = torch.as_tensor(LUMA) @ sh
    if sh.ndim != 1:
        raise InputError(f"sh must be (K,) or (3, K), got {tuple(sh.shape)}")
    L = degree_of(sh.shape[0])
    f = (sh_basis(latlong_directions(height, torch.float64), L) @ sh).numpy()
    s = float(np.abs(f).max()) if scale is None else float(scale)
    v = np.clip(f / max(s, 1e-12), -1, 1)
    pos, neg = np.clip(v, 0, 1), np.clip(-v, 0, 1)
    img = np.zeros(f.shape + (3,), dtype=np.float64)
    img[..., 0] = pos
    img[..., 1] = pos ** 2 * 0.85
    img[..., 2] = neg
    img[..., 1] += neg * 0.35
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def azel_to_direction(azimuth_deg: Tensor | float, elevation_deg: Tensor | float) -> Tensor:
    """Yale B light azimuth/elevation (degrees) to a camera-frame unit direction, (..., 3).

    Positive azimuth = light on the subject's right = the image's left; positive elevation = above:
    ``d = (-sin A cos E, sin E, cos A cos E)``.

    Example:
        >>> azel_to_direction(90.0, 0.0).round(decimals=6) + 0.0            # from the subject's right: image left
        tensor([-1.,  0.,  0.], dtype=torch.float64)
    """
    a = torch.deg2rad(torch.as_tensor(azimuth_deg, dtype=torch.float64))
    e = torch.deg2rad(torch.as_tensor(elevation_deg, dtype=torch.float64))
    return torch.stack([-torch.sin(a) * torch.cos(e), torch.sin(e), torch.cos(a) * torch.cos(e)], dim=-1)


def direction_to_azel(d: Tensor) -> tuple[Tensor, Tensor]:
    """Inverse of :func:`azel_to_direction`: directions (..., 3) (tensor or array) -> (azimuth, elevation) in
    degrees, each (...,) float64. Raises :class:`~facelight_torch.errors.InputError` unless the last axis is 3.

    Example:
        >>> direction_to_azel(azel_to_direction(torch.tensor(30.0), torch.tensor(-20.0)))
        (tensor(30.0000, dtype=torch.float64), tensor(-20., dtype=torch.float64))
    """
    d = torch.as_tensor(d, dtype=torch.float64)
    if d.ndim < 1 or d.shape[-1] != 3:
        raise InputError(f"directions must have shape (..., 3), got {tuple(d.shape)}")
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    el = torch.rad2deg(torch.asin(d[..., 1].clamp(-1, 1)))
    az = torch.rad2deg(torch.atan2(-d[..., 0], d[..., 2]))
    return az, el


class SHBasis(nn.Module):
    """Module form of :func:`sh_basis`: (..., 3) directions -> (..., K).

    Example:
        >>> SHBasis(2)(torch.zeros(5, 3) + torch.tensor([0.0, 0.0, 1.0])).shape
        torch.Size([5, 9])
    """

    def __init__(self, degree: int = 2) -> None:
        super().__init__()
        check_degree(degree)
        self.degree = degree

    def forward(self, dirs: Tensor) -> Tensor:
        """:func:`sh_basis` of (..., 3) unit directions: (..., K)."""
        return sh_basis(dirs, self.degree)

    def extra_repr(self) -> str:
        """``degree=L`` in the module's repr."""
        return f"degree={self.degree}"
