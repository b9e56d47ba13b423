"""Score a whole light, not only its direction: the irradiance it puts on surfaces, against the true light's.

A light estimate lights virtual objects with all its coefficients, so it is scored by what it renders: the
irradiance on a set of normals (a sphere, the camera-facing half by default) and on the vertices of objects
through their precomputed radiance transfer (PRT), compared with the irradiance of the true light.

- The true light is a set of distant directional lights (``dirs`` (M, 3), ``rgb`` (M, 3)); its irradiance on a
  normal n is ``sum_i rgb_i max(n . d_i, 0)`` exactly (:func:`directional_irradiance`), not an SH truncation;
  on a PRT object it is ``PRT . E_true`` with ``E_true = sum_i rgb_i Y(d_i)`` (the PRT already contains the
  clamped cosine and the visibility).
- The estimate's irradiance is ``sum_lm A_l E_lm Y_lm(n)`` (:func:`sh_irradiance`, CONVENTIONS.md).
- An estimate from a face is known only up to the face's albedo and the camera's exposure, so the errors are
  taken after the one scale factor that fits the estimate best to the truth on the sphere (least squares over
  normals and channels); the same factor is used for the objects.
- **Relative RMS irradiance error**: ``||s E_est - E_true|| / ||E_true||`` over points and channels.
- **Colour error**: the angle (deg) between the estimated and the true RGB irradiance at each point, averaged
  with the true luminance as weight (scale-free; 0 for a grey estimate of a grey light).

Example:
    >>> import numpy as np
    >>> from facelight_torch.light.sh import sh_basis_np
    >>> d = np.array([[0.0, 0.0, 1.0]]); rgb = np.ones((1, 3))
    >>> sh = np.repeat(sh_basis_np(d, 2), 3, 0)                 # the same light in SH, (3, 9)
    >>> sc = LightScorer()
    >>> r = sc.score(sh, d, rgb)
    >>> bool(r["sphere_rel_rms"] < 0.1), bool(r["colour_deg"] < 1e-6)   # only the degree-2 truncation remains
    (True, True)
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from facelight_torch.light.core import LUMA

from facelight_torch.errors import InputError
from facelight_torch.light.sh import degree_of, fibonacci_sphere, sh_basis_np
from facelight_torch.light.sh_numpy import band_index, clamped_cosine_values

__all__ = ["directional_irradiance", "sh_irradiance", "relative_rms", "best_scale", "colour_error_deg",
           "LightScorer", "sphere_normals", "summarise"]

_LUMA = np.asarray(LUMA, np.float64)


def _check(a, name: str, ndim: int, last: int | None = None) -> np.ndarray:
    a = np.asarray(a, np.float64)
    if a.ndim != ndim or (last is not None and a.shape[-1] != last):
        want = f"{ndim}-d" + (f" with last size {last}" if last is not None else "")
        raise InputError(f"{name} must be {want}, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise InputError(f"{name} must be finite")
    return a


def sphere_normals(n: int = 400, facing_camera: bool = True) -> np.ndarray:
    """(n', 3) unit normals on a Fibonacci sphere; ``facing_camera`` keeps the half with z > 0 (the visible
    half of a sphere in front of the camera).

    Example:
        >>> sphere_normals(400).shape
        (200, 3)
    """
    import torch

    p = fibonacci_sphere(n, torch.float64).numpy()
    return p[p[:, 2] > 0] if facing_camera else p


def directional_irradiance(normals: np.ndarray, dirs: np.ndarray, rgb: np.ndarray) -> np.ndarray:
    """Exact irradiance of distant directional lights: ``sum_i rgb_i max(n . d_i, 0)``.

    Args:
        normals: (N, 3) unit normals.
        dirs: (M, 3) unit directions toward the lights.
        rgb: (M, C) light intensities per channel.

    Returns:
        (N, C) irradiance.

    Example:
        >>> directional_irradiance(np.array([[0, 0, 1.0]]), np.array([[0, 0.6, 0.8]]), np.array([[1.0]]))
        array([[0.8]])
    """
    n = _check(normals, "normals", 2, 3)
    d = _check(dirs, "dirs", 2, 3)
    c = _check(rgb, "rgb", 2)
    if len(c) != len(d):
        raise InputError(f"rgb has {len(c)} rows, dirs {len(d)}")
    return np.maximum(n @ d.T, 0.0) @ c


def sh_irradiance(normals: np.ndarray, sh: np.ndarray) -> np.ndarray:
    """Irradiance of an SH radiance ``sh`` (C, K) on unit ``normals`` (N, 3): (N, C)
    (``sum_lm A_l E_lm Y_lm(n)``, the clamped-cosine convolution of CONVENTIONS.md).

    Example:
        >>> uniform = np.array([[math.sqrt(4 * math.pi), 0.0, 0.0, 0.0]])     # radiance 1 from everywhere
        >>> sh_irradiance(np.array([[0.0, 0.0, 1.0]]), uniform)              # irradiance pi
        array([[3.14159265]])
    """
    n = _check(normals, "normals", 2, 3)
    E = _check(sh, "sh", 2)
    L = degree_of(E.shape[1])
    A = np.asarray(clamped_cosine_values(L), np.float64)[band_index(L)]  # A_l of every coefficient's band
    return sh_basis_np(n, L) @ (E * A).T


def _same_shape(est: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``est`` and ``true`` as arrays (their own dtype), or InputError naming both shapes when they differ."""
    e, t = np.asarray(est), np.asarray(true)
    if e.shape != t.shape:
        raise InputError(f"est and true must have one shape, got {e.shape} and {t.shape}")
    return e, t


def best_scale(est: np.ndarray, true: np.ndarray) -> float:
    """The scale s >= 0 minimising ``||s est - true||`` over arrays of one shape (...) (0 when ``est`` is all
    zero); :class:`~facelight_torch.errors.InputError` when the shapes differ.

    Example:
        >>> best_scale(np.array([1.0, 2.0]), np.array([2.0, 4.0]))
        2.0
    """
    est, true = _same_shape(est, true)
    den = float(np.sum(est * est))
    return max(float(np.sum(est * true)) / den, 0.0) if den > 0 else 0.0


def relative_rms(est: np.ndarray, true: np.ndarray) -> float:
    """``||est - true|| / ||true||`` over all entries of two arrays of one shape (...) (nan when the truth is all
    zero); :class:`~facelight_torch.errors.InputError` when the shapes differ.

    Example:
        >>> relative_rms(np.array([3.0, 0.0]), np.array([0.0, 4.0]))
        1.25
    """
    est, true = _same_shape(est, true)
    den = float(np.sqrt(np.sum(true * true)))
    return float(np.sqrt(np.sum((est - true) ** 2)) / den) if den > 0 else float("nan")


def colour_error_deg(est: np.ndarray, true: np.ndarray) -> float:
    """Mean angle (deg) between RGB rows of ``est`` and ``true`` (N, 3), weighted by the true luminance.

    Example:
        >>> round(colour_error_deg(np.array([[1.0, 1, 1]]), np.array([[1.0, 1, 0]])), 2)
        35.26
    """
    e = _check(est, "est", 2, 3)
    t = _check(true, "true", 2, 3)
    ne, nt = np.linalg.norm(e, axis=1), np.linalg.norm(t, axis=1)
    w = np.maximum(t @ _LUMA, 0.0)
    ok = (nt > 0) & (w > 0)
    if not ok.any():
        return float("nan")
    cos = np.einsum("nc,nc->n", e[ok], t[ok]) / np.maximum(ne[ok] * nt[ok], 1e-300)
    ang = np.degrees(np.arccos(np.clip(np.where(ne[ok] > 0, cos, 0.0), -1.0, 1.0)))
    return float(np.sum(w[ok] * ang) / np.sum(w[ok]))


class LightScorer:
    """Irradiance and colour error of an estimated SH light against a true set of directional lights.

    Args:
        normals: (N, 3) unit normals to score on (default: the camera-facing half of a 400-point sphere).
        objects: optional ``{name: (PRT (V, K'), normals (V, 3))}``: objects in the camera frame; only vertices
            whose normal faces the camera (z > 0) are scored.

    ``score(sh, dirs, rgb)`` returns a dict with ``sphere_rel_rms``, ``colour_deg``, ``scale`` and
    ``{name}_rel_rms`` per object.

    Example:
        >>> d, rgb = np.array([[0.0, 0.0, 1.0]]), np.ones((1, 3))
        >>> prt = sh_basis_np(sphere_normals(50), 2) * [math.pi] + [[0.0] * 9]     # (25, 9) any PRT
        >>> sc = LightScorer(objects={"ball": (prt, sphere_normals(50))})
        >>> sorted(sc.score(2.0 * sh_basis_np(d, 2), d, rgb))                  # grey estimate (1, 9)
        ['ball_rel_rms', 'colour_deg', 'scale', 'sphere_rel_rms']
    """

    def __init__(self, normals: np.ndarray | None = None,
                 objects: dict[str, tuple[np.ndarray, np.ndarray]] | None = None) -> None:
        self.normals = sphere_normals() if normals is None else _check(normals, "normals", 2, 3)
        self.objects = {}
        for name, (prt, nrm) in (objects or {}).items():
            prt = _check(prt, f"{name} PRT", 2)
            nrm = _check(nrm, f"{name} normals", 2, 3)
            if len(prt) != len(nrm):
                raise InputError(f"{name}: PRT has {len(prt)} rows, normals {len(nrm)}")
            keep = nrm[:, 2] > 0
            self.objects[name] = prt[keep]

    def score(self, sh: np.ndarray, dirs: np.ndarray, rgb: np.ndarray) -> dict[str, float]:
        """Errors of the estimate ``sh`` (C, K), C = 1 (grey) or 3 (RGB), against lights ``dirs`` (M, 3),
        ``rgb`` (M, 3); :class:`~facelight_torch.errors.InputError` for other shapes.

        Example:
            >>> d = np.array([[0.0, 0.6, 0.8]])
            >>> r = LightScorer().score(0.5 * sh_basis_np(d, 2), d, np.ones((1, 3)))  # right light, half as bright
            >>> round(r["scale"], 2), bool(r["sphere_rel_rms"] < 0.1)
            (2.0, True)
        """
        sh = _check(sh, "sh", 2)
        if sh.shape[0] == 1:
            sh = np.repeat(sh, 3, 0)
        if sh.shape[0] != 3:
            raise InputError(f"sh must be (1, K) or (3, K), got {sh.shape}")
        true = directional_irradiance(self.normals, dirs, rgb)
        est = sh_irradiance(self.normals, sh)
        s = best_scale(est, true)
        out = {"scale": s, "sphere_rel_rms": relative_rms(s * est, true), "colour_deg": colour_error_deg(est, true)}
        for name, prt in self.objects.items():
            K = prt.shape[1]
            L = degree_of(K)
            Etrue = np.asarray(rgb, np.float64).T @ sh_basis_np(np.asarray(dirs, np.float64), L)  # (3, K)
            Eest = sh[:, :K] if sh.shape[1] >= K else np.pad(sh, ((0, 0), (0, K - sh.shape[1])))
            out[f"{name}_rel_rms"] = relative_rms(s * (prt @ Eest.T), prt @ Etrue.T)
        return out


def summarise(rows: Sequence[dict[str, float]]) -> dict[str, float]:
    """Mean of every field over scored scenes (nan-aware).

    Example:
        >>> summarise([{"colour_deg": 1.0}, {"colour_deg": float("nan")}, {"colour_deg": 3.0}])
        {'colour_deg': 2.0}
    """
    if not rows:
        return {}
    keys = rows[0].keys()
    return {k: float(np.nanmean([r[k] for r in rows])) for k in keys}
