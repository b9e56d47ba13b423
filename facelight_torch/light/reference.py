"""The default solver ("single": ambient plus one directional light) written for clarity, as the definition the
fast paths are checked against.

Plain numpy, no numba, no precomputed metric, no coarse-to-fine search: every direction of a dense sphere is
tried, each with the exact non-negative least-squares fit of its two amplitudes, and the residual is computed
from the J rows themselves. Slow (tens of milliseconds per frame); tests compare the compiled path
(:mod:`facelight_torch.light.kernels`, through :class:`~facelight_torch.light.estimator.LightEstimator`) and the
exported path (:mod:`facelight_torch.light.torch_estimator`, the ONNX graph) with it.

The method, step by step (:func:`reference_single`):

1. A position is valid when every channel is finite, below ``saturation`` and above -0.01 (and ``valid`` says so).
   Luminance is ``LUMA @ RGB`` (C = 3) or the grey value (C = 1).
2. Unusable when fewer than ``max(K + 2, min_valid_fraction J)`` positions are valid ("too few valid positions"),
   or when the 98th percentile (lower) of the luminance, non-finite values as 0, is below ``black_level``, or
   the median valid luminance (else their mean) is not above 1e-4 ("face too dark").
3. Rows are whitened by ``sqrt(p / mean(p))`` (p the position weights) and the luminance divided by its median.
4. For every direction d, the amplitudes ``a, s >= 0`` minimise ``|| T_v (a e0 + s Y(d)) - y_v ||^2`` over the
   valid rows v (the interior least-squares solution if both are >= 0, else the better of ambient only and light
   only); the direction with the smallest residual wins (ambient only: no direction).
5. Colour channels keep that direction and get their own non-negative amplitudes the same way.
6. Confidence ``= (n_valid / J) sqrt(min(1, lam / lam_full)) / (1 + (rms / (2 noise_sigma))^2)`` with lam the
   smallest eigenvalue of the band-1 block of ``T_v^T T_v`` (lam_full: all rows), 0 without a direction.

Example:
    >>> import numpy as np
    >>> from facelight_torch.light.sh import sh_basis_np
    >>> n = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [-0.6, 0.0, 0.8], [0.0, 0.6, 0.8], [0.0, -0.6, 0.8],
    ...               [0.4, 0.4, 0.82], [-0.4, 0.4, 0.82], [0.4, -0.4, 0.82], [-0.4, -0.4, 0.82], [0.8, 0.2, 0.56],
    ...               [-0.8, 0.2, 0.56], [0.2, 0.8, 0.56]])
    >>> n = n / np.linalg.norm(n, axis=1, keepdims=True)
    >>> T = sh_basis_np(n, 1) * [np.pi, 2 * np.pi / 3, 2 * np.pi / 3, 2 * np.pi / 3]   # Lambertian RTFs (12, 4)
    >>> light = 0.3 * np.eye(4)[0] + 1.0 * sh_basis_np(np.array([0.0, 0.0, 1.0]), 1)
    >>> r = reference_single(T, T @ light, directions=2000)
    >>> bool(r.usable), bool(r.direction[2] > 0.999)       # the light from the camera (+z), within 2.6 deg
    (True, True)
"""
from __future__ import annotations

import numpy as np

from facelight_torch.errors import InputError
from facelight_torch.light.core import (LUMA, STATUS, STATUS_TOO_DARK, STATUS_TOO_FEW, Estimate, dominant_direction,
                                        dominant_intensity)
from facelight_torch.light.sh import degree_of, sh_basis_np

__all__ = ["reference_single", "nonneg_pair", "dense_sphere"]


def dense_sphere(n: int) -> np.ndarray:
    """``n`` near-uniform unit directions (golden-angle spiral), (n, 3) float64.

    Example:
        >>> np.allclose(np.linalg.norm(dense_sphere(10), axis=1), 1.0)
        True
    """
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(1.0 - z * z)
    phi = np.pi * (1.0 + 5.0 ** 0.5) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def nonneg_pair(A0: np.ndarray, A1: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``min_{a, s >= 0} || a A0 + s A1 - y ||^2`` for many second columns at once.

    Args:
        A0: (n,) first column (shared); A1: (n, D) one second column per candidate; y: (n,) target.

    Returns:
        (a (D,), s (D,), residual (D,)): the best feasible pair of each candidate and its squared residual.

    Example:
        >>> a, s, r = nonneg_pair(np.ones(3), np.array([[0.0], [1.0], [2.0]]), np.array([1.0, 2.0, 3.0]))
        >>> float(a[0]), float(s[0]), float(r[0]) < 1e-20
        (1.0, 1.0, True)
    """
    if A0.ndim != 1 or y.shape != A0.shape or A1.ndim != 2 or len(A1) != len(A0):
        raise InputError(f"nonneg_pair needs A0 (n,), A1 (n, D), y (n,), got {A0.shape}, {A1.shape}, {y.shape}")
    p00 = float(A0 @ A0)
    p01 = A0 @ A1
    p11 = np.einsum("nd,nd->d", A1, A1)
    q0 = float(A0 @ y)
    q1 = y @ A1
    candidates = []
    # both amplitudes free (Cramer's rule), kept only where both are >= 0
    det = p00 * p11 - p01 * p01
    with np.errstate(divide="ignore", invalid="ignore"):
        a_free = (p11 * q0 - p01 * q1) / det
        s_free = (p00 * q1 - p01 * q0) / det
    free_ok = (det > 0) & (a_free >= 0) & (s_free >= 0)
    candidates.append((np.where(free_ok, a_free, 0.0), np.where(free_ok, s_free, 0.0), free_ok))
    # light only
    with np.errstate(divide="ignore", invalid="ignore"):
        s_only = np.where(p11 > 0, np.maximum(q1 / p11, 0.0), 0.0)
    candidates.append((np.zeros_like(p11), s_only, np.ones(p11.shape, bool)))
    # ambient only (the same for every candidate)
    a_only = max(q0 / p00, 0.0) if p00 > 0 else 0.0
    best_a = np.full_like(p11, a_only)
    best_s = np.zeros_like(p11)
    best_r = np.full_like(p11, float(np.sum((a_only * A0 - y) ** 2)))
    for a, s, ok in candidates:
        residual = A1 * s + (A0[:, None] * a - y[:, None])  # (n, D): the rows' misfit of this candidate
        r = np.einsum("nd,nd->d", residual, residual)
        better = ok & (r < best_r)
        best_a = np.where(better, a, best_a)
        best_s = np.where(better, s, best_s)
        best_r = np.where(better, r, best_r)
    return best_a, best_s, best_r


def reference_single(T: np.ndarray, intensities: np.ndarray, directions: int | np.ndarray = 20000,
                     valid: np.ndarray | None = None, position_weights: np.ndarray | None = None,
                     saturation: float = 0.985, black_level: float = 0.035, min_valid_fraction: float = 0.25,
                     noise_sigma: float = 0.05, chunk: int = 1024) -> Estimate:
    """The "single" estimate of one face by brute force (see the module docstring for the method).

    Args:
        T: (J, K) RTF matrix, K = (L + 1)^2 with L >= 1.
        intensities: (J,) grey or (J, 3) RGB intensities (NaN = missing).
        directions: the candidate directions, (D, 3) unit vectors, or how many of a dense sphere.
        valid: optional (J,) bool mask; position_weights: optional (J,) prior weights >= 0.
        saturation, black_level, min_valid_fraction, noise_sigma: as in
            :class:`~facelight_torch.light.estimator.EstimatorSettings`.
        chunk: directions per batch (memory only).

    Returns:
        :class:`~facelight_torch.light.core.Estimate` (``sh`` (C, K), ``weights`` (J,) 1 = used, 0 = missing).

    Raises:
        InputError: ``T``, ``intensities``, ``directions``, ``valid`` or ``position_weights`` of the wrong shape.

    Example:
        >>> T = np.random.default_rng(0).normal(size=(40, 9))
        >>> reference_single(T, np.full(40, np.nan)).reason                  # nothing observed
        'too few valid positions (0 of 40)'
        >>> reference_single(T, np.ones((40, 2)))
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: intensities must be (J,) or (J, C) with J = 40 and C = 1 or 3, got (40, 2)
    """
    T = np.asarray(T, np.float64)
    if T.ndim != 2 or T.shape[1] < 4:
        raise InputError(f"T must be (J, K) with K >= 4, got {T.shape}")
    J, K = T.shape
    L = degree_of(K)
    I = np.asarray(intensities, np.float64)
    if I.ndim == 1:
        I = I[:, None]
    if I.ndim != 2 or I.shape[0] != J or I.shape[1] not in (1, 3):
        raise InputError(f"intensities must be (J,) or (J, C) with J = {J} and C = 1 or 3, "
                         f"got {np.shape(intensities)}")
    C = I.shape[1]
    dirs = dense_sphere(directions) if np.isscalar(directions) else np.asarray(directions, np.float64)
    if dirs.ndim != 2 or dirs.shape[1] != 3:
        raise InputError(f"directions must be a count or (D, 3), got {dirs.shape}")
    for name, v in (("valid", valid), ("position_weights", position_weights)):
        if v is not None and np.shape(v) != (J,):
            raise InputError(f"{name} must be (J,) = ({J},), got {np.shape(v)}")

    # 1. validity and luminance
    with np.errstate(invalid="ignore"):
        ok = np.all(np.isfinite(I) & (I < saturation) & (I > -0.01), axis=1)
    if valid is not None:
        ok &= np.asarray(valid, bool)
    lum = I @ LUMA if C == 3 else I[:, 0]

    # 2. unusable frames
    n_valid = int(ok.sum())
    if n_valid < max(K + 2, min_valid_fraction * J):
        return Estimate.unusable(C, K, f"{STATUS[STATUS_TOO_FEW]} ({n_valid} of {J})")
    if np.percentile(np.where(np.isfinite(lum), lum, 0.0), 98, method="lower") < black_level:
        return Estimate.unusable(C, K, STATUS[STATUS_TOO_DARK])
    scale = float(np.median(lum[ok]))
    if not scale > 1e-4:
        scale = float(np.mean(lum[ok]))
        if not scale > 1e-4:
            return Estimate.unusable(C, K, STATUS[STATUS_TOO_DARK])

    # 3. whitening and normalisation
    p = np.ones(J) if position_weights is None else np.asarray(position_weights, np.float64)
    sqrt_p = np.sqrt(p / p.mean())
    Tw = T * sqrt_p[:, None]
    Tv = Tw[ok]
    y = lum[ok] * sqrt_p[ok] / scale

    # 4. every direction, exact non-negative amplitudes, residual from the rows
    best = (np.inf, 0.0, 0.0, None)
    for start in range(0, len(dirs), chunk):
        Y = sh_basis_np(dirs[start:start + chunk], L)  # (D, K)
        a, s, r = nonneg_pair(Tv[:, 0], Tv @ Y.T, y)
        i = int(np.argmin(r))
        if r[i] < best[0]:
            best = (float(r[i]), float(a[i]), float(s[i]), Y[i])
    rss, a, s, Yd = best
    e0 = np.eye(K)[0]
    E = a * e0 + s * Yd

    # 5. colour channels: the same direction, their own amplitudes
    sh = np.zeros((C, K))
    if C == 1:
        sh[0] = E * scale
    else:
        for c in range(C):
            yc = I[ok, c] * sqrt_p[ok] / scale
            if s > 0:
                ac, sc, _ = nonneg_pair(Tv[:, 0], (Tv @ Yd)[:, None], yc)
                sh[c] = (ac[0] * e0 + sc[0] * Yd) * scale
            else:
                sh[c] = max(float(Tv[:, 0] @ yc) / float(Tv[:, 0] @ Tv[:, 0]), 0.0) * e0 * scale

    # 6. direction, intensity, confidence
    direction = dominant_direction(E)
    rms = float(np.sqrt(rss / n_valid))

    def band1_information(M: np.ndarray) -> float:
        return float(max(np.linalg.eigvalsh((M.T @ M)[1:4, 1:4])[0], 0.0))

    lam, lam_full = band1_information(Tv), band1_information(Tw)
    conf = (n_valid / J) * np.sqrt(min(1.0, lam / lam_full)) / (1.0 + (rms / (2 * noise_sigma)) ** 2)
    if not direction.any():
        conf = 0.0
    return Estimate(sh, direction, float(dominant_intensity(E) * scale), float(E[0] * scale),
                    float(np.clip(conf, 0.0, 1.0)), True, "", "single", rms, ok.astype(np.float64))
