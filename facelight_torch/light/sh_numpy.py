"""Real spherical harmonics in numpy (no torch): the basis, band constants, sample directions and rotation.

The torch functions of :mod:`facelight_torch.light.sh` are built on these (one recurrence, one set of constants),
and torch-free inference (an ONNX model in ``facelight run`` / ``facelight demo``: the estimator grids, the object
shading, the light inset) uses them directly. Conventions: CONVENTIONS.md (order ``k = l (l + 1) + m``,
orthonormal, no Condon-Shortley phase).

Example:
    >>> import numpy as np
    >>> sh_basis_np(np.array([0.0, 1.0, 0.0]), 1).round(4)     # Y00, Y1-1 = c*y, Y10 = c*z, Y11 = c*x
    array([0.2821, 0.4886, 0.    , 0.    ])
    >>> R = np.array([[0., 0., 1.], [0., 1., 0.], [-1., 0., 0.]])   # +z -> +x
    >>> e = sh_basis_np(np.array([0.0, 0.0, 1.0]), 2)
    >>> rotate_sh_np(e, R)[[3, 1, 2]].round(4) + 0.0              # band 1 of a light from +x
    array([0.4886, 0.    , 0.    ])
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import Any

import numpy as np

from facelight_torch.errors import InputError

__all__ = ["MAX_DEGREE", "MAX_RTF_DEGREE", "num_coeffs", "degree_of", "check_degree", "band_index", "sh_basis_np",
           "sh_columns", "sh_columns_scalar",
           "clamped_cosine_values", "fibonacci_sphere_np", "latlong_directions_np", "rotation_constants",
           "sh_rotation_np", "Degree2Rotation", "rotate_sh_np"]

MAX_DEGREE = 8
#: The largest degree of fitted RTFs (T's columns): what the exportable estimator evaluates
#: (:func:`facelight_torch.light.torch_estimator.monomials`, products of degree <= 6 fitted to the SH basis to
#: ~1e-14); ``fit.degree`` in the training config allows the same.
MAX_RTF_DEGREE = 6


def check_degree(degree: int) -> None:
    """Raise TypeError / :class:`~facelight_torch.errors.InputError` unless ``degree`` is an int in 0..:data:`MAX_DEGREE`.

    Example:
        >>> check_degree(2)
        >>> check_degree(9)
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: SH degree must be in 0..8, got 9
    """
    if not isinstance(degree, (int, np.integer)) or isinstance(degree, bool):
        raise TypeError(f"SH degree must be an int, got {type(degree).__name__}")
    if degree < 0 or degree > MAX_DEGREE:
        raise InputError(f"SH degree must be in 0..{MAX_DEGREE}, got {degree}")


def num_coeffs(degree: int) -> int:
    """Number of SH coefficients ``(L + 1) ** 2`` up to degree ``L``.

    Example:
        >>> num_coeffs(2)
        9
    """
    check_degree(degree)
    return (degree + 1) ** 2


def degree_of(k: int) -> int:
    """Degree L such that ``k == (L + 1) ** 2``; raises :class:`~facelight_torch.errors.InputError` otherwise.

    Example:
        >>> degree_of(9)
        2
        >>> degree_of(8)
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: 8 is not a number of SH coefficients (must be (L+1)^2: 1, 4, 9, 16, 25, ...)
    """
    L = int(round(math.sqrt(k))) - 1
    if L < 0 or (L + 1) ** 2 != k:
        raise InputError(f"{k} is not a number of SH coefficients (must be (L+1)^2: 1, 4, 9, 16, 25, ...)")
    return L


def band_index(degree: int) -> np.ndarray:
    """Band ``l`` of every coefficient index, (K,) int64.

    Example:
        >>> band_index(1)
        array([0, 1, 1, 1])
    """
    return np.array([l for l in range(degree + 1) for _ in range(2 * l + 1)], np.int64)


@lru_cache(maxsize=None)
def _norm_consts(degree: int) -> tuple[float, ...]:
    out = []
    for l in range(degree + 1):
        for m in range(-l, l + 1):
            am = abs(m)
            k = math.sqrt((2 * l + 1) / (4 * math.pi) * math.factorial(l - am) / math.factorial(l + am))
            out.append(k * (math.sqrt(2.0) if m != 0 else 1.0))
    return tuple(out)


def sh_columns(x: Any, y: Any, z: Any, degree: int) -> list:
    """The K basis columns, each of the inputs' shape (...), from direction components x, y, z (...) (torch or
    numpy arrays or floats, by the inputs' type); not checked (the callers :func:`sh_basis_np` and
    :func:`facelight_torch.light.sh.sh_basis` check the directions).

    Example:
        >>> [round(float(c), 4) for c in sh_columns(np.zeros(2), np.ones(2), np.zeros(2), 1)[1]]   # Y1-1 = c y
        [0.4886, 0.4886]
    """
    # Associated Legendre polynomials divided by sin^m (a polynomial in z), no Condon-Shortley phase.
    P: dict = {}
    one = z * 0 + 1
    for m in range(degree + 1):
        pmm = one * float(math.prod(range(1, 2 * m, 2))) if m > 0 else one  # (2m - 1)!!, an exact integer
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


def sh_columns_scalar(x: float, y: float, z: float, degree: int) -> list[float]:
    """:func:`sh_columns` of one direction given as Python floats, for degree 1 or 2 (the landmark pull's; others:
    :func:`sh_columns`): the same operations in the same order, unrolled (the same floats bit for bit, tested),
    without the general recurrence's dicts and loops (the per-frame path: about 1 us instead of 10, and 30 right
    after the estimator's graph has run).

    Example:
        >>> sh_columns_scalar(0.0, 0.0, 1.0, 1) == sh_columns(0.0, 0.0, 1.0, 1)
        True
    """
    if degree not in (1, 2):
        return sh_columns(x, y, z, degree)
    k = _norm_consts(degree)
    one = z * 0 + 1
    zero = z * 0
    p10 = z * 1 * one  # P_l^m / sin^m: P[(1, 0)] = z (2m + 1) P[(0, 0)]
    p11 = one * 1.0  # P[(1, 1)] = (2m - 1)!! at m = 1
    c1 = one * x - zero * y  # Re / Im of (x + i y)^m
    s1 = one * y + zero * x
    if degree == 1:
        return [k[0] * one, k[1] * (p11 * s1), k[2] * p10, k[3] * (p11 * c1)]
    p20 = (3 * z * p10 - 1 * one) / 2
    p21 = z * 3 * p11
    p22 = one * 3.0
    c2 = c1 * x - s1 * y
    s2 = c1 * y + s1 * x
    return [k[0] * one, k[1] * (p11 * s1), k[2] * p10, k[3] * (p11 * c1),
            k[4] * (p22 * s2), k[5] * (p21 * s1), k[6] * p20, k[7] * (p21 * c1), k[8] * (p22 * c2)]


def sh_basis_np(dirs: np.ndarray, degree: int) -> np.ndarray:
    """The real orthonormal SH basis at unit directions: (..., 3) -> (..., K) float64.

    Example:
        >>> sh_basis_np(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]), 1).round(4)   # +z, +x
        array([[0.2821, 0.    , 0.4886, 0.    ],
               [0.2821, 0.    , 0.    , 0.4886]])
    """
    check_degree(degree)
    d = np.asarray(dirs, np.float64)
    if d.shape[-1] != 3:
        raise InputError(f"directions must have shape (..., 3), got {d.shape}")
    return np.stack(sh_columns(d[..., 0], d[..., 1], d[..., 2], degree), axis=-1)


def clamped_cosine_values(degree: int) -> list[float]:
    """Zonal coefficients ``A_l`` of the clamped cosine (Ramamoorthi & Hanrahan 2001), l = 0..L.

    A_0 = pi, A_1 = 2 pi / 3, A_2 = pi / 4, A_3 = 0, A_4 = -pi / 24.

    Example:
        >>> [round(a / math.pi, 4) for a in clamped_cosine_values(4)]
        [1.0, 0.6667, 0.25, 0.0, -0.0417]
    """
    check_degree(degree)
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
    return out


def fibonacci_sphere_np(n: int, hemisphere: bool = False) -> np.ndarray:
    """``n`` near-uniform unit directions (Fibonacci lattice), (n, 3) float64. With ``hemisphere`` only z >= 0.

    Example:
        >>> d = fibonacci_sphere_np(10, hemisphere=True)
        >>> d.shape, bool((d[:, 2] >= 0).all())
        ((10, 3), True)
    """
    if n < 1:
        raise InputError(f"n must be positive, got {n}")
    i = np.arange(n, dtype=np.float64) + 0.5
    z = 1 - i / n if hemisphere else 1 - 2 * i / n
    r = np.sqrt(np.clip(1 - z * z, 0, None))
    phi = i * math.pi * (3 - math.sqrt(5))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=-1)


def latlong_directions_np(height: int) -> np.ndarray:
    """Directions of a latitude-longitude map (height, 2 height, 3) float64 (layout: CONVENTIONS.md).

    Example:
        >>> latlong_directions_np(4).shape
        (4, 8, 3)
    """
    if height < 2:
        raise InputError(f"height must be >= 2, got {height}")
    lat = (0.5 - (np.arange(height, dtype=np.float64) + 0.5) / height) * math.pi
    lon = ((np.arange(2 * height, dtype=np.float64) + 0.5) / (2 * height) - 0.5) * 2 * math.pi
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    return np.stack([np.sin(lo) * np.cos(la), np.sin(la), np.cos(lo) * np.cos(la)], axis=-1)


@lru_cache(maxsize=None)
def rotation_constants(degree: int) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Per band l = 2..L, the fixed factors ``(M_l, B_l)`` of the closed-form rotation (:func:`sh_rotation_np`).

    Band l of the basis is a homogeneous polynomial of degree l on the unit sphere, ``Y_l(w) = M_l w^(x)l``
    (``w^(x)l`` the l-fold Kronecker power, (3^l,)); ``M_l`` (2l+1, 3^l) is fitted once on sample directions
    (exact: residual ~1e-14) and ``B_l`` (3^l, 2l+1) = ``(pinv(Y_l(W)) W^(x)l)^T`` on the same samples, so that the
    band's rotation block is ``D_l = M_l (R^T)^(x)l B_l``.

    Example:
        >>> [(M.shape, B.shape) for M, B in rotation_constants(3)]
        [((5, 9), (9, 5)), ((7, 27), (27, 7))]
    """
    check_degree(degree)
    w = fibonacci_sphere_np(max(4 * (degree + 1) ** 2, 64))
    Y = sh_basis_np(w, degree)
    out = []
    for l in range(2, degree + 1):
        Yl = Y[:, l * l:(l + 1) ** 2]
        V = _kron_power_rows(w, l)  # (N, 3^l)
        M = np.linalg.lstsq(V, Yl, rcond=None)[0].T
        B = (np.linalg.pinv(Yl) @ V).T
        out.append((np.ascontiguousarray(M), np.ascontiguousarray(B)))
    return tuple(out)


def _kron_power_rows(w: np.ndarray, l: int) -> np.ndarray:
    """Rows ``w_n^(x)l``: (N, 3) -> (N, 3^l)."""
    V = w
    for _ in range(l - 1):
        V = (V[:, :, None] * w[:, None, :]).reshape(len(w), -1)
    return V


def _times_kron_power(V: np.ndarray, A: np.ndarray, l: int, cache: dict) -> np.ndarray:
    """``V @ A^(x)l`` for (C, 3^l) rows V and a (3, 3) matrix A: the Kronecker power is built for l <= 4
    (81 x 81, kept in ``cache`` across bands), applied axis by axis above."""
    if l <= 4:
        if l not in cache:
            P = cache.get(l - 1, A) if l > 2 else A
            cache[l] = (P[:, None, :, None] * A[None, :, None, :]).reshape(3 ** l, 3 ** l)
        return V @ cache[l]
    C = V.shape[0]
    for _ in range(l):  # contract the leading tensor axis with A, put the result last: axes cycle back in l steps
        V = (V.reshape(C, 3, -1).transpose(0, 2, 1) @ A).reshape(C, -1)
    return V


_BAND1 = np.array([1, 2, 0])  # band 1 = c (y, z, x)


def sh_rotation_np(R: np.ndarray, degree: int) -> np.ndarray:
    """The (K, K) block-diagonal matrix D with ``rotate_sh_np(sh, R) == sh @ D`` (closed form, no sampling).

    Band 0 is unchanged, band 1 is R with its axes in the basis order (y, z, x), band l >= 2 is
    ``M_l (R^T)^(x)l B_l`` (:func:`rotation_constants`). Blocks of ``R^T`` are the transposes (``D(R^T) = D(R)^T``).

    Example:
        >>> R = np.array([[0., -1., 0.], [1., 0., 0.], [0., 0., 1.]])  # 90 deg about z
        >>> D = sh_rotation_np(R, 2)
        >>> bool(np.allclose(D @ D.T, np.eye(9)))
        True
    """
    R = np.asarray(R, np.float64)
    if R.shape != (3, 3):
        raise InputError(f"R must be (3, 3), got {R.shape}")
    K = num_coeffs(degree)
    D = np.zeros((K, K))
    D[0, 0] = 1.0
    if degree >= 1:
        D[1:4, 1:4] = R[np.ix_(_BAND1, _BAND1)].T
    Rt = R.T
    cache: dict = {}
    for l, (M, B) in enumerate(rotation_constants(degree), start=2):
        sl = slice(l * l, (l + 1) ** 2)
        D[sl, sl] = _times_kron_power(M, Rt, l, cache) @ B
    return D


class Degree2Rotation:
    """:func:`sh_rotation_np` for degree 2 (the (9, 9) block matrix) in a few numpy calls: the per-frame rotation
    of the video loop, whose outputs (``lighting.jsonl``'s ``sh``, the compositor's light) are the degree-2 part.

    The same closed form re-associated once: band 2 is ``M_2 (R^T)^(x)2 B_2`` (:func:`rotation_constants`),
    linear in the 81 products ``a_p a_q`` of ``a = R^T`` flattened, so its 25 entries are one (25, 81) matrix
    times ``a (x) a``; band 1 is R with its axes in the basis order (y, z, x). Each call writes a reused
    (9, 9) array (about 5 numpy calls instead of ~15: cheaper when the caches are cold, as in the video loop).

    Example:
        >>> R = np.array([[0., -1., 0.], [1., 0., 0.], [0., 0., 1.]])  # 90 deg about z
        >>> bool(np.allclose(Degree2Rotation()(R), sh_rotation_np(R, 2)))
        True
    """

    def __init__(self) -> None:
        (M, B), = rotation_constants(2)  # (5, 9), (9, 5)
        # D2[r, c] = sum_{i1 i2 j1 j2} M[r, 3 i1 + i2] B[3 j1 + j2, c] a[3 i1 + j1] a[3 i2 + j2]
        W = np.einsum("rik,jlc->rcijkl", M.reshape(5, 3, 3), B.reshape(3, 3, 5))  # (r, c, i1, j1, i2, j2)
        self._W = np.ascontiguousarray(W.reshape(25, 81))
        self._aa = np.empty((9, 9))
        self._aa4 = self._aa.reshape(3, 3, 3, 3)  # [i1, j1, i2, j2] = a[3 i1 + j1] a[3 i2 + j2]
        self._aa_flat = self._aa.reshape(81)
        self._b1 = np.empty(9)
        self._b2 = np.empty(25)
        self._D = np.zeros((9, 9))
        self._D_flat = self._D.reshape(81)
        self._D[0, 0] = 1.0
        rows = np.arange(4, 9)
        self._band2 = (rows[:, None] * 9 + rows[None, :]).ravel()  # flat indices of the (5, 5) block
        b = _BAND1
        self._band1 = ((1 + np.arange(3))[:, None] * 9 + 1 + np.arange(3)[None, :]).ravel()
        self._band1_src = (b[None, :] * 3 + b[:, None]).ravel()  # D[1 + i, 1 + j] = R[b[j], b[i]]

    def __call__(self, R: np.ndarray) -> np.ndarray:
        """The (9, 9) matrix D with ``sh @ D == rotate_sh_np(sh, R)`` for (..., 9) lights; a reused array
        (overwritten by the next call)."""
        R = np.asarray(R, np.float64)
        if R.shape != (3, 3):
            raise InputError(f"R must be (3, 3), got {R.shape}")
        Rt = R.T  # a = R^T flattened; its products a_p a_q, written into the reused (9, 9) array
        np.multiply.outer(Rt, Rt, out=self._aa4)
        Df = self._D_flat
        Df[self._band1] = np.take(R, self._band1_src, out=self._b1)  # R flattened in C order
        Df[self._band2] = np.matmul(self._W, self._aa_flat, out=self._b2)
        return self._D


def rotate_sh_np(sh: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Coefficients of ``E'(w) = E(R^T w)`` (the light turned by the rotation R): (..., K), (3, 3) -> (..., K).

    Closed form per band (:func:`sh_rotation_np`: band 1 is a permutation of R, band l >= 2 a fixed linear map
    of the l-fold Kronecker power of R^T); the same fact as :func:`facelight_torch.light.sh.rotate_sh`. The
    per-frame path uses it (head -> camera frame of the estimate, head -> SFM frame of the object's light).

    Example:
        >>> R = np.array([[0., 0., 1.], [0., 1., 0.], [-1., 0., 0.]])   # +z -> +x
        >>> e = sh_basis_np(np.array([0., 0., 1.]), 1)
        >>> np.round(rotate_sh_np(e, R)[[3, 1, 2]] / e[2], 6) + 0.0      # (x, y, z) part of band 1
        array([1., 0., 0.])
    """
    sh = np.asarray(sh, np.float64)
    R = np.asarray(R, np.float64)
    if R.shape != (3, 3):
        raise InputError(f"R must be (3, 3), got {R.shape}")
    L = degree_of(sh.shape[-1])
    lead = sh.shape[:-1]
    s = sh.reshape(-1, sh.shape[-1])
    out = np.empty_like(s)
    out[:, 0] = s[:, 0]
    if L >= 1:
        out[:, 1:4] = s[:, 1:4] @ R[np.ix_(_BAND1, _BAND1)].T
    Rt = R.T
    cache: dict = {}
    for l, (M, B) in enumerate(rotation_constants(L), start=2):
        sl = slice(l * l, (l + 1) ** 2)
        out[:, sl] = _times_kron_power(s[:, sl] @ M, Rt, l, cache) @ B
    return out.reshape(*lead, sh.shape[-1])


def _bench(rounds: int = 5, n: int = 2000) -> None:
    """Print the per-frame cost of turning a light (``python -m facelight_torch.light.sh_numpy --bench``):
    ``sh_rotation_np`` for L = 2 and 4, :class:`Degree2Rotation` and the video loop's use (one 9 x 9 matrix, the
    estimate's degree-2 part turned by it and the (3, 9) light turned back by its transpose; before: the 25 x 25
    matrix); median over rounds, wall and thread CPU us (hot: the same call again and again)."""
    import os
    import time

    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    R = Q * np.sign(np.linalg.det(Q))
    e25, e9 = rng.standard_normal((3, 25)), rng.standard_normal((3, 9))

    def previous_loop_use():
        D = sh_rotation_np(R, 4)
        return e25 @ D, e9 @ D[:9, :9].T

    rot2 = Degree2Rotation()

    def loop_use():  # apps.video.LightPath: the degree-2 part only (what leaves the loop)
        D = rot2(R)
        return e25[:, :9] @ D, e9 @ D.T

    cases = {"sh_rotation_np L=2": lambda: sh_rotation_np(R, 2), "sh_rotation_np L=4": lambda: sh_rotation_np(R, 4),
             "Degree2Rotation": lambda: rot2(R), "rotate_sh_np (3, 25)": lambda: rotate_sh_np(e25, R),
             "video loop, L=4 (before)": previous_loop_use, "video loop per frame": loop_use}
    res: dict[str, list[tuple[float, float]]] = {k: [] for k in cases}
    for _ in range(rounds):
        for k, f in cases.items():
            f()
            t, c = time.perf_counter(), time.thread_time()
            for _ in range(n):
                f()
            res[k].append((1e6 * (time.perf_counter() - t) / n, 1e6 * (time.thread_time() - c) / n))
    for k, v in res.items():
        w, c = np.median(np.array(v), axis=0)
        print(f"  {k:24s} {w:7.1f} us wall {c:7.1f} us CPU (median of {rounds} x {n})")
    print(f"  (machine load average {os.getloadavg()[0]:.2f})")


if __name__ == "__main__":
    import sys

    if "--bench" in sys.argv[1:]:
        _bench()
