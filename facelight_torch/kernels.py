"""Compiled (numba) kernels for the per-frame hot path: footprint sampling and the directional-light search.

numpy spends most of a few-hundred-microsecond estimate in call overhead of small array operations; these
loops do the same arithmetic in one compiled call each. They are the implementation the numpy estimator and
sampler call (there is no second code path to keep in step). Compiled code is cached on disk beside this file
(numba ``cache=True``), so only the very first call on a machine pays the compilation (a few seconds).

Example:
    >>> out = np.empty((J, 3), np.float32)
    >>> sample_u8(frame.reshape(H, W, -1), lut, xs, ys, radius, out)    # NaN rows where a tap is outside
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["sample_u8", "grid_single", "fine_single", "gamma_lut"]

# the footprint: centre and four taps at +-radius along x and y (same as sampling.FOOTPRINT)
_FX = np.array([0.0, 1.0, -1.0, 0.0, 0.0])
_FY = np.array([0.0, 0.0, 0.0, 1.0, -1.0])


def gamma_lut(gamma: float) -> np.ndarray:
    """(256,) float32 table ``(v / 255) ** gamma``."""
    return ((np.arange(256, dtype=np.float64) / 255.0) ** float(gamma)).astype(np.float32)


@njit(cache=True, nogil=True)
def sample_u8(img, lut, xs, ys, radius, out):
    """Footprint means of bilinear samples from a uint8 image through a value table.

    Args:
        img: (H, W, C) uint8 (C = 1 or 3).
        lut: (256,) float32 linearisation table.
        xs, ys: (J,) float64 pixel coordinates (x right, y down, pixel centres at integers).
        radius: footprint radius, pixels.
        out: (J, C) float32, written; a row is NaN when any tap is outside the image or non-finite.

    Returns:
        number of valid positions.
    """
    H, W, C = img.shape
    J = xs.shape[0]
    n_ok = 0
    for j in range(J):
        ok = True
        for t in range(5):
            x = xs[j] + radius * _FX[t]
            y = ys[j] + radius * _FY[t]
            if not (x >= 0.0 and y >= 0.0 and x <= W - 1 and y <= H - 1):  # also False for NaN
                ok = False
                break
        if not ok:
            for c in range(C):
                out[j, c] = np.nan
            continue
        n_ok += 1
        for c in range(C):
            out[j, c] = 0.0
        for t in range(5):
            x = xs[j] + radius * _FX[t]
            y = ys[j] + radius * _FY[t]
            x0 = min(int(x), W - 2) if W > 1 else 0
            y0 = min(int(y), H - 2) if H > 1 else 0
            fx = x - x0
            fy = y - y0
            x1 = min(x0 + 1, W - 1)
            y1 = min(y0 + 1, H - 1)
            w00 = (1 - fx) * (1 - fy)
            w01 = fx * (1 - fy)
            w10 = (1 - fx) * fy
            w11 = fx * fy
            for c in range(C):
                out[j, c] += 0.2 * (w00 * lut[img[y0, x0, c]] + w01 * lut[img[y0, x1, c]]
                                    + w10 * lut[img[y1, x0, c]] + w11 * lut[img[y1, x1, c]])
    return n_ok


@njit(cache=True, nogil=True)
def _solve2(g00, g0y, yy, b0, yb):
    """min over (a, s) >= 0 of the 2x2 quadratic; returns (objective, a, s) (see estimator._solve2)."""
    tiny = 1e-300
    det = max(g00 * yy - g0y * g0y, tiny)
    a = (yy * b0 - g0y * yb) / det
    s = (g00 * yb - g0y * b0) / det
    if a >= 0 and s >= 0:
        return -(a * b0 + s * yb), a, s
    s_only = max(yb, 0.0) / max(yy, tiny)
    a_only = max(b0, 0.0) / max(g00, tiny)
    f_s = -s_only * yb
    f_a = -a_only * b0
    if f_s <= f_a:
        return f_s, 0.0, s_only
    return f_a, a_only, 0.0


@njit(cache=True, nogil=True)
def grid_single(Y, YG0, yGy, b, g00):
    """Best (ambient, light) pair over grid directions.

    Args:
        Y: (D, K) SH of the grid directions; YG0: (D,) ``Y G e0``; yGy: (D,) ``diag(Y G Y^T)``.
        b: (K,) ``T^T W y``; g00: ``G[0, 0]``.

    Returns:
        (index, objective, a, s) of the best direction.
    """
    D, K = Y.shape
    best, fbest, abest, sbest = -1, np.inf, 0.0, 0.0
    b0 = b[0]
    for d in range(D):
        yb = 0.0
        for k in range(K):
            yb += Y[d, k] * b[k]
        f, a, s = _solve2(g00, YG0[d], yGy[d], b0, yb)
        if f < fbest:
            best, fbest, abest, sbest = d, f, a, s
    return best, fbest, abest, sbest


@njit(cache=True, nogil=True)
def fine_single(Yf, idx, G, b):
    """The same search over the fine-grid candidates ``idx`` with the full metric G: (index into Yf, f, a, s)."""
    K = Yf.shape[1]
    best, fbest, abest, sbest = -1, np.inf, 0.0, 0.0
    g00, b0 = G[0, 0], b[0]
    for i in range(idx.shape[0]):
        n = idx[i]
        yb = 0.0
        g0y = 0.0
        yy = 0.0
        for k in range(K):
            yk = Yf[n, k]
            yb += yk * b[k]
            g0y += G[0, k] * yk
            acc = 0.0
            for l in range(K):
                acc += G[k, l] * Yf[n, l]
            yy += yk * acc
        f, a, s = _solve2(g00, g0y, yy, b0, yb)
        if f < fbest:
            best, fbest, abest, sbest = n, f, a, s
    return best, fbest, abest, sbest
