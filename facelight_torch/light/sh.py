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

import math
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor, nn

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
    "fibonacci_sphere",
    "latlong_directions",
    "latlong_image",
    "azel_to_direction",
    "direction_to_azel",
    "SHBasis",
    "MAX_DEGREE",
]

MAX_DEGREE = 8
_C1 = math.sqrt(3.0 / (4.0 * math.pi))


def num_coeffs(degree: int) -> int:
    """Number of SH coefficients ``(L + 1) ** 2`` up to degree ``L``."""
    _check_degree(degree)
    return (degree + 1) ** 2


def degree_of(k: int) -> int:
    """Degree L such that ``k == (L + 1) ** 2``; raises ValueError otherwise."""
    L = int(round(math.sqrt(k))) - 1
    if L < 0 or (L + 1) ** 2 != k:
        raise ValueError(f"{k} is not a number of SH coefficients (must be (L+1)^2: 1, 4, 9, 16, 25, ...)")
    return L


def band_of_index(degree: int) -> Tensor:
    """Band ``l`` of every coefficient index, shape (K,)."""
    return torch.tensor([l for l in range(degree + 1) for _ in range(2 * l + 1)], dtype=torch.long)


def _check_degree(degree: int) -> None:
    if not isinstance(degree, int) or isinstance(degree, bool):
        raise TypeError(f"SH degree must be an int, got {type(degree).__name__}")
    if degree < 0 or degree > MAX_DEGREE:
        raise ValueError(f"SH degree must be in 0..{MAX_DEGREE}, got {degree}")


def _check_dirs(dirs: Tensor) -> None:
    if not isinstance(dirs, Tensor):
        raise TypeError(f"directions must be a torch.Tensor, got {type(dirs).__name__}")
    if dirs.ndim < 1 or dirs.shape[-1] != 3:
        raise ValueError(f"directions must have shape (..., 3), got {tuple(dirs.shape)}")
    if not dirs.is_floating_point():
        raise TypeError(f"directions must be floating point, got {dirs.dtype}")


@lru_cache(maxsize=None)
def _norm_consts(degree: int) -> tuple[float, ...]:
    out = []
    for l in range(degree + 1):
        for m in range(-l, l + 1):
            am = abs(m)
            k = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - am) / math.factorial(l + am))
            out.append(k * (math.sqrt(2.0) if m != 0 else 1.0))
    return tuple(out)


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
    _check_degree(degree)
    _check_dirs(dirs)
    return torch.stack(_sh_columns(dirs[..., 0], dirs[..., 1], dirs[..., 2], degree), dim=-1)


def sh_basis_np(dirs: np.ndarray, degree: int) -> np.ndarray:
    """numpy version of :func:`sh_basis` (the per-frame path uses it): (..., 3) -> (..., K) float64."""
    _check_degree(degree)
    d = np.asarray(dirs, np.float64)
    if d.shape[-1] != 3:
        raise ValueError(f"directions must have shape (..., 3), got {d.shape}")
    return np.stack(_sh_columns(d[..., 0], d[..., 1], d[..., 2], degree), axis=-1)


def _sh_columns(x, y, z, degree: int) -> list:
    """The K basis columns as arrays (torch or numpy, by the inputs' type)."""
    # Associated Legendre polynomials divided by sin^m (a polynomial in z), no Condon-Shortley phase.
    P: dict = {}
    one = z * 0 + 1
    for m in range(degree + 1):
        pmm = one * float(np.prod(np.arange(1, 2 * m, 2))) if m > 0 else one
        P[(m, m)] = pmm
        if m + 1 <= degree:
            P[(m + 1, m)] = z * (2 * m + 1) * pmm
        for l in range(m + 2, degree + 1):
            P[(l, m)] = ((2 * l - 1) * z * P[(l - 1, m)] - (l + m - 1) * P[(l - 2, m)]) / (l - m)
    # Azimuthal parts: Re/Im of (x + i y)^m as polynomials.
    cs = [one]
    sn = [z * 0]
    for m in range(1, degree + 1):
        c_prev, s_prev = cs[-1], sn[-1]
        cs.append(c_prev * x - s_prev * y)
        sn.append(c_prev * y + s_prev * x)
    consts = _norm_consts(degree)
    cols = []
    i = 0
    for l in range(degree + 1):
        for m in range(-l, l + 1):
            if m < 0:
                v = P[(l, -m)] * sn[-m]
            elif m == 0:
                v = P[(l, 0)]
            else:
                v = P[(l, m)] * cs[m]
            cols.append(consts[i] * v)
            i += 1
    return cols


def project_directional(dirs: Tensor, degree: int, intensity: Tensor | float = 1.0) -> Tensor:
    """SH coefficients of a distant delta (directional) light: ``intensity * Y(w)``.

    Args:
        dirs: (..., 3) unit light directions (towards the light).
        degree: maximum degree L.
        intensity: scalar or tensor broadcastable to (...,).

    Returns:
        (..., K) coefficients.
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
    """
    if sh.shape[-1] < 4:
        raise ValueError(f"need at least 4 SH coefficients for a direction, got {sh.shape[-1]}")
    v = torch.stack([sh[..., 3], sh[..., 1], sh[..., 2]], dim=-1)
    n = v.norm(dim=-1, keepdim=True)
    return torch.where(n > eps, v / n.clamp_min(eps), torch.zeros_like(v))


def sh_intensity(sh: Tensor) -> Tensor:
    """Intensity of the directional light that has the same band-1 energy: ``|c_1| / sqrt(3 / 4 pi)``.

    For ``project_directional(d, L, s)`` this returns ``s``. Shape (..., K) -> (...,).
    """
    if sh.shape[-1] < 4:
        raise ValueError(f"need at least 4 SH coefficients, got {sh.shape[-1]}")
    return sh[..., 1:4].norm(dim=-1) / _C1


def clamped_cosine_bands(degree: int) -> Tensor:
    """Zonal coefficients ``A_l`` of the clamped cosine ``max(cos, 0)`` (Ramamoorthi & Hanrahan 2001), (L+1,).

    Irradiance is ``E_lm = A_l * L_lm``: A_0 = pi, A_1 = 2 pi / 3, A_2 = pi / 4, A_3 = 0, A_4 = -pi / 24.
    """
    _check_degree(degree)
    out = []
    for l in range(degree + 1):
        if l == 0:
            a = math.pi
        elif l == 1:
            a = 2 * math.pi / 3
        elif l % 2 == 1:
            a = 0.0
        else:
            a = (2 * math.pi * (-1) ** (l // 2 - 1) / ((l + 2) * (l - 1))
                 * math.factorial(l) / (2 ** l * math.factorial(l // 2) ** 2))
        out.append(a)
    return torch.tensor(out, dtype=torch.float64)


def irradiance_from_radiance(sh: Tensor) -> Tensor:
    """Convolve radiance SH (..., K) with the clamped cosine: the irradiance SH (..., K)."""
    L = degree_of(sh.shape[-1])
    a = clamped_cosine_bands(L).to(sh)
    return sh * a[band_of_index(L)]


@lru_cache(maxsize=None)
def _rotation_samples(degree: int) -> tuple[np.ndarray, list[np.ndarray]]:
    # Fixed well-spread sample directions and the pseudo-inverse of each band's basis matrix.
    n = max(2 * (2 * degree + 1), 64)
    w = fibonacci_sphere(n, dtype=torch.float64)
    Y = sh_basis(w, degree).numpy()
    pinvs = []
    for l in range(degree + 1):
        sl = slice(l * l, (l + 1) ** 2)
        pinvs.append(np.linalg.pinv(Y[:, sl]))
    return w.numpy(), pinvs


def rotate_sh(sh: Tensor, R: Tensor) -> Tensor:
    """Rotate a light: coefficients of ``E'(w) = E(R^T w)``, i.e. the light turned by R.

    Exact for band-limited functions (each band is rotated by its own (2l+1)^2 block, fitted on fixed samples).
    Differentiable in both arguments.

    Args:
        sh: (..., K) coefficients.
        R: (3, 3) or (..., 3, 3) rotation matrices broadcastable with ``sh``'s batch shape.

    Returns:
        (..., K) rotated coefficients.

    Example:
        >>> R = torch.tensor([[0., 0., 1.], [0., 1., 0.], [-1., 0., 0.]])   # +z -> +x
        >>> e = project_directional(torch.tensor([0., 0., 1.]), 2)
        >>> optimal_linear_direction(rotate_sh(e, R))
        tensor([1., 0., 0.])
    """
    if not isinstance(R, Tensor) or R.shape[-2:] != (3, 3):
        raise ValueError(f"R must be a tensor of shape (..., 3, 3), got {getattr(R, 'shape', type(R))}")
    L = degree_of(sh.shape[-1])
    w_np, pinvs = _rotation_samples(L)
    w = torch.as_tensor(w_np, dtype=sh.dtype, device=sh.device)  # (N, 3)
    Rt = R.to(sh.dtype)
    # rotated sample directions R^T w, shape (..., N, 3)
    wr = torch.einsum("...ji,nj->...ni", Rt, w)
    Yr = sh_basis(wr, L)  # (..., N, K)
    out = []
    for l in range(L + 1):
        sl = slice(l * l, (l + 1) ** 2)
        pinv = torch.as_tensor(pinvs[l], dtype=sh.dtype, device=sh.device)  # (2l+1, N)
        D = torch.einsum("an,...nb->...ab", pinv, Yr[..., sl])  # (..., 2l+1, 2l+1)
        out.append(torch.einsum("...ab,...b->...a", D, sh[..., sl]))
    return torch.cat(out, dim=-1)


def rotate_sh_np(sh: np.ndarray, R: np.ndarray) -> np.ndarray:
    """numpy version of :func:`rotate_sh` for one rotation (the per-frame path of the compositor uses it):
    sh (..., K), R (3, 3) -> (..., K) float64, the same fit on the same samples, without torch's per-call cost.

    Example:
        >>> rotate_sh_np(np.eye(9)[3], np.eye(3))[3]
        1.0
    """
    s = np.asarray(sh, np.float64)
    R = np.asarray(R, np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"R must have shape (3, 3), got {R.shape}")
    L = degree_of(s.shape[-1])
    w, pinvs = _rotation_samples(L)
    Yr = sh_basis_np(w @ R, L)  # rows: Y(R^T w_n)
    out = np.empty_like(s)
    for l in range(L + 1):
        sl = slice(l * l, (l + 1) ** 2)
        out[..., sl] = s[..., sl] @ (pinvs[l] @ Yr[:, sl]).T
    return out


def fibonacci_sphere(n: int, dtype: torch.dtype = torch.float32, hemisphere: bool = False) -> Tensor:
    """``n`` near-uniform unit directions (Fibonacci lattice), (n, 3). With ``hemisphere`` only z >= 0."""
    if n < 1:
        raise ValueError(f"n must be positive, got {n}")
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1 - i / n if hemisphere else 1 - 2 * i / n
    r = torch.sqrt((1 - z * z).clamp_min(0))
    phi = i * math.pi * (3 - math.sqrt(5))
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], dim=-1).to(dtype)


def latlong_directions(height: int, dtype: torch.dtype = torch.float32) -> Tensor:
    """Directions of a latitude-longitude map of size (height, 2 * height), shape (H, 2H, 3).

    Column = longitude from -180 deg (left) to +180 deg (right), 0 = toward the camera (+z), -90 = image left
    (-x); row = latitude from +90 (top, +y) to -90 (bottom). Pixel centres.
    """
    if height < 2:
        raise ValueError(f"height must be >= 2, got {height}")
    lat = (0.5 - (torch.arange(height, dtype=torch.float64) + 0.5) / height) * math.pi
    lon = ((torch.arange(2 * height, dtype=torch.float64) + 0.5) / (2 * height) - 0.5) * 2 * math.pi
    la, lo = torch.meshgrid(lat, lon, indexing="ij")
    d = torch.stack([torch.sin(lo) * torch.cos(la), torch.sin(la), torch.cos(lo) * torch.cos(la)], dim=-1)
    return d.to(dtype)


def latlong_image(sh: Tensor, height: int = 64, scale: float | None = None) -> np.ndarray:
    """A picture of a light as a latitude-longitude map, uint8 RGB (H, 2H, 3).

    Positive values are drawn in red-yellow, negative lobes in blue (as in the paper's figures).
    ``sh`` is (K,) grey or (3, K) RGB (the luminance is drawn). ``scale`` maps |value| to full colour
    (default: the maximum absolute value).
    """
    sh = torch.as_tensor(sh, dtype=torch.float64)
    if sh.ndim == 2:
        if sh.shape[0] != 3:
            raise ValueError(f"RGB SH must be (3, K), got {tuple(sh.shape)}")
        sh = 0.2126 * sh[0] + 0.7152 * sh[1] + 0.0722 * sh[2]
    if sh.ndim != 1:
        raise ValueError(f"sh must be (K,) or (3, K), got {tuple(sh.shape)}")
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
    """
    a = torch.deg2rad(torch.as_tensor(azimuth_deg, dtype=torch.float64))
    e = torch.deg2rad(torch.as_tensor(elevation_deg, dtype=torch.float64))
    return torch.stack([-torch.sin(a) * torch.cos(e), torch.sin(e), torch.cos(a) * torch.cos(e)], dim=-1)


def direction_to_azel(d: Tensor) -> tuple[Tensor, Tensor]:
    """Inverse of :func:`azel_to_direction`: (azimuth, elevation) in degrees, each (...,)."""
    d = torch.as_tensor(d, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    el = torch.rad2deg(torch.asin(d[..., 1].clamp(-1, 1)))
    az = torch.rad2deg(torch.atan2(-d[..., 0], d[..., 2]))
    return az, el


class SHBasis(nn.Module):
    """Module form of :func:`sh_basis`: (..., 3) directions -> (..., K)."""

    def __init__(self, degree: int = 2) -> None:
        super().__init__()
        _check_degree(degree)
        self.degree = degree

    def forward(self, dirs: Tensor) -> Tensor:  # noqa: D102
        return sh_basis(dirs, self.degree)

    def extra_repr(self) -> str:
        return f"degree={self.degree}"
