"""Compiled (numba) kernels for the per-frame hot path: footprint sampling and the directional-light search.

numpy spends most of a few-hundred-microsecond estimate in call overhead of small array operations; these
loops do the same arithmetic in one compiled call each. They are the implementation the numpy estimator and
sampler call (there is no second code path to keep in step). Compiled code is cached on disk beside this file
(numba ``cache=True``), so only the very first call on a machine pays the compilation (a few seconds).

Example:
    >>> pts = model.points(landmarks)                                          # (J, 2) pixel x, y
    >>> out = np.empty((J, 3), np.float32)
    >>> n = sample_u8(frame, gamma_lut(2.2), pts[:, 0].copy(), pts[:, 1].copy(), 3.0, out)   # NaN where outside
    >>> n == np.isfinite(out[:, 0]).sum()
    True
"""
from __future__ import annotations


import numpy as np
from llvmlite import ir
from numba import njit, types
from numba.core import cgutils
from numba.core.imputils import impl_ret_borrowed
from numba.extending import intrinsic, overload
from numba.np.arrayobj import populate_array
from numba.np.arraymath import _median_inner  # np.median's own selection, callable in place

from facelight_torch.camera import PIXEL_CENTRE
from facelight_torch.light.core import (C1, DIRECTIONLESS_SHARE, LUMA, NO_FACE, STATUS, STATUS_NUMERICAL, STATUS_OK,
                                       STATUS_TOO_DARK, STATUS_TOO_FEW, Estimate, ambient_share,
                                       with_directionless_prior)

__all__ = ["sample_u8", "sample_landmarks", "grid_single", "grid_single_pre", "search_single", "fine_single",
           "estimate_single", "gamma_lut"]

# the footprint: centre and four taps at +-radius along x and y (same as sampling.FOOTPRINT)
_FX = np.array([0.0, 1.0, -1.0, 0.0, 0.0])
_FY = np.array([0.0, 0.0, 0.0, 1.0, -1.0])


def gamma_lut(gamma: float) -> np.ndarray:
    """(256,) float32 table ``(v / 255) ** gamma``.

    Example:
        >>> t = gamma_lut(2.0)
        >>> t.shape, float(t[255])
        ((256,), 1.0)
    """
    return ((np.arange(256, dtype=np.float64) / 255.0) ** float(gamma)).astype(np.float32)


@njit(cache=True, nogil=True)
def _is_linear(lut):
    """True when the table is exactly ``v / 255`` (gamma 1: the bundled models)."""
    for v in range(256):
        if lut[v] != np.float32(v / 255.0):
            return False
    return True


@njit(cache=True, nogil=True)
def _sample_bgr_linear(img, xs, ys, radius, out):
    """:func:`sample_u8` for 3-channel images of at least 2 x 2 pixels and a linear table: the channels in one
    pass, float32 weights, the bounds tested once per position (the taps lie at +-radius)."""
    H, W, _ = img.shape
    J = xs.shape[0]
    sc = np.float32(0.2 / 255.0)
    n_ok = 0
    for j in range(J):
        xj = xs[j]
        yj = ys[j]
        # the extreme taps, written as the taps below (pixel-index coordinates: centres at integers)
        if not (xj + radius * -1.0 - PIXEL_CENTRE >= 0.0 and yj + radius * -1.0 - PIXEL_CENTRE >= 0.0
                and xj + radius - PIXEL_CENTRE <= W - 1 and yj + radius - PIXEL_CENTRE <= H - 1):
            out[j, 0] = np.nan
            out[j, 1] = np.nan
            out[j, 2] = np.nan
            continue
        n_ok += 1
        a0 = np.float32(0.0)
        a1 = np.float32(0.0)
        a2 = np.float32(0.0)
        for t in range(5):
            x = xj + radius * _FX[t] - PIXEL_CENTRE
            y = yj + radius * _FY[t] - PIXEL_CENTRE
            x0 = min(int(x), W - 2)
            y0 = min(int(y), H - 2)
            fx = np.float32(x - x0)
            fy = np.float32(y - y0)
            w00 = (1 - fx) * (1 - fy)
            w01 = fx * (1 - fy)
            w10 = (1 - fx) * fy
            w11 = fx * fy
            a0 += (w00 * img[y0, x0, 0] + w01 * img[y0, x0 + 1, 0] + w10 * img[y0 + 1, x0, 0]
                   + w11 * img[y0 + 1, x0 + 1, 0])
            a1 += (w00 * img[y0, x0, 1] + w01 * img[y0, x0 + 1, 1] + w10 * img[y0 + 1, x0, 1]
                   + w11 * img[y0 + 1, x0 + 1, 1])
            a2 += (w00 * img[y0, x0, 2] + w01 * img[y0, x0 + 1, 2] + w10 * img[y0 + 1, x0, 2]
                   + w11 * img[y0 + 1, x0 + 1, 2])
        out[j, 0] = a0 * sc
        out[j, 1] = a1 * sc
        out[j, 2] = a2 * sc
    return n_ok


@njit(cache=True, nogil=True)
def sample_u8(img, lut, xs, ys, radius, out):
    """Footprint means of bilinear samples from a uint8 image through a value table.

    Args:
        img: (H, W, C) uint8 (C = 1 or 3).
        lut: (256,) float32 linearisation table.
        xs, ys: (J,) float64 pixel coordinates (x right, y down, origin at the image's corner: pixel (i, j)'s
            centre at (i + 0.5, j + 0.5)).
        radius: footprint radius, pixels.
        out: (J, C) float32, written; a row is NaN when any tap is outside the image or non-finite.

    Returns:
        number of valid positions.
    """
    H, W, C = img.shape
    if C == 3 and H >= 2 and W >= 2 and _is_linear(lut):
        return _sample_bgr_linear(img, xs, ys, radius, out)
    J = xs.shape[0]
    n_ok = 0
    for j in range(J):
        ok = True
        for t in range(5):
            x = xs[j] + radius * _FX[t] - PIXEL_CENTRE
            y = ys[j] + radius * _FY[t] - PIXEL_CENTRE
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
            x = xs[j] + radius * _FX[t] - PIXEL_CENTRE
            y = ys[j] + radius * _FY[t] - PIXEL_CENTRE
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


@njit(cache=True, nogil=True)
def search_single(Yf, idx, YG0f, yGyf, b, g00):
    """Best (ambient, light) pair over the directions ``idx`` of ``Yf`` with precomputed metric terms.

    Args:
        Yf: (D, K) SH of the directions; idx: (n,) which of them to try; YG0f: (D,) ``Y G e0``;
        yGyf: (D,) ``diag(Y G Y^T)``; b: (K,) ``T^T W y``; g00: ``G[0, 0]``.

    Returns:
        (index into Yf, objective, a, s) of the best direction.
    """
    K = Yf.shape[1]
    best, fbest, abest, sbest = -1, np.inf, 0.0, 0.0
    b0 = b[0]
    for i in range(idx.shape[0]):
        n = idx[i]
        yb = 0.0
        for k in range(K):
            yb += Yf[n, k] * b[k]
        f, a, s = _solve2(g00, YG0f[n], yGyf[n], b0, yb)
        if f < fbest:
            best, fbest, abest, sbest = n, f, a, s
    return best, fbest, abest, sbest


@njit(cache=True, nogil=True)
def grid_single(Y, YG0, yGy, b, g00):
    """:func:`search_single` over every direction of the grid ``Y`` (the products ``Y b`` in one BLAS call)."""
    yb_all = Y @ b
    best, fbest, abest, sbest = -1, np.inf, 0.0, 0.0
    b0 = b[0]
    for n in range(Y.shape[0]):
        f, a, s = _solve2(g00, YG0[n], yGy[n], b0, yb_all[n])
        if f < fbest:
            best, fbest, abest, sbest = n, f, a, s
    return best, fbest, abest, sbest


@njit(cache=True, nogil=True, inline="always")
def _pair_pre(yb, g0y, q, idet, iyy, g00, b0, a_only, f_a):
    """One direction's 2 x 2 non-negative solve with its all-valid terms precomputed (``g0y`` = G e0 . y, ``q`` =
    y G y, ``idet`` = 1 / (g00 q - g0y^2), ``iyy`` = 1 / q; ``a_only``, ``f_a`` the ambient-only solve): (f, a, s),
    :func:`_solve2`'s case analysis and tie rule without a division."""
    a = (q * b0 - g0y * yb) * idet
    s = (g00 * yb - g0y * b0) * idet
    if a >= 0 and s >= 0:
        return -(a * b0 + s * yb), a, s
    s_only = max(yb, 0.0) * iyy
    f_s = -s_only * yb
    if f_s <= f_a:
        return f_s, 0.0, s_only
    return f_a, a_only, 0.0


@njit(cache=True, nogil=True)
def grid_single_pre(Y, b, g00, YG0, yGy, inv_det, inv_yy):
    """:func:`grid_single` for the all-valid metric with its per-direction 2x2 terms precomputed
    (``inv_det = 1 / max(g00 yGy - YG0^2, tiny)``, ``inv_yy = 1 / max(yGy, tiny)``): no division per direction.
    The same case analysis and tie rule as :func:`_solve2`."""
    yb_all = Y @ b
    b0 = b[0]
    a_only = max(b0, 0.0) / max(g00, 1e-300)
    f_a = -a_only * b0
    best, fbest, abest, sbest = -1, np.inf, 0.0, 0.0
    for n in range(Y.shape[0]):
        f, a, s = _pair_pre(yb_all[n], YG0[n], yGy[n], inv_det[n], inv_yy[n], g00, b0, a_only, f_a)
        if f < fbest:
            best, fbest, abest, sbest = n, f, a, s
    return best, fbest, abest, sbest


@njit(cache=True, nogil=True)
def _kth_largest(a, k):
    """The k-th largest value of ``a`` (k small: an insertion list of the k largest; no full sort)."""
    top = np.full(k, -np.inf)  # ascending: top[0] is the k-th largest so far
    for v in a:
        if v > top[0]:
            i = 0
            while i + 1 < k and top[i + 1] < v:
                top[i] = top[i + 1]
                i += 1
            top[i] = v
    return top[0]


@njit(cache=True, nogil=True)
def estimate_single(I, valid, T, Tt, sqrt_p, G_full, Ydirs, YG0_full, yGy_full, Yfine, fine_nb, ridge_diag,
                    lam_ref, saturation, black_level, min_valid_fraction, noise_sigma, luma, out_sh, out_w,
                    YG0_fine, yGy_fine, inv_det_full, inv_yy_full):
    """The whole ``single`` solve (ambient + one directional light) for one face, in one compiled call.

    Mirrors :meth:`facelight_torch.light.estimator.LightEstimator.estimate` for ``solver="single"`` without robust
    weights, step for step (tests check they agree).

    Args:
        I: (J, C) float64 intensities (C = 1 grey, 3 RGB); valid: (J,) bool extra mask.
        T, Tt: (J, K) whitened RTFs and their contiguous transpose; sqrt_p: (J,) whitening.
        G_full, Ydirs, YG0_full, yGy_full, Yfine, fine_nb, ridge_diag, lam_ref: the estimator's caches.
        out_sh: (C, K) written; out_w: (J,) written (1 = used, 0 = missing).
        YG0_fine, yGy_fine: (F,) the full metric's terms on the fine grid (used when every position is valid).
        inv_det_full, inv_yy_full: (D,) the coarse grid's 2x2 terms for the full metric (:func:`grid_single_pre`).

    Returns:
        (status, d_x, d_y, d_z, intensity, ambient, confidence, rms): status one of
        :data:`facelight_torch.light.core.STATUS` (0 = ok).
    """
    J, C = I.shape
    K = T.shape[1]
    lum = np.empty(J)
    ok = np.empty(J, np.bool_)
    n_valid = 0
    for j in range(J):
        good = valid[j]
        if C == 3:
            v = luma[0] * I[j, 0] + luma[1] * I[j, 1] + luma[2] * I[j, 2]
        else:
            v = I[j, 0]
        for c in range(C):
            x = I[j, c]
            if not (x < saturation and x > -0.01):  # False for NaN
                good = False
        lum[j] = v
        ok[j] = good
        out_w[j] = 1.0 if good else 0.0
        n_valid += 1 if good else 0
    out_sh[:, :] = 0.0
    if n_valid < max(K + 2, min_valid_fraction * J):
        return STATUS_TOO_FEW, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, np.nan
    lum0 = np.empty(J)
    lv = np.empty(n_valid)
    i = 0
    for j in range(J):
        lum0[j] = lum[j] if np.isfinite(lum[j]) else 0.0
        if ok[j]:
            lv[i] = lum[j]
            i += 1
    k98 = int(0.98 * (J - 1))
    if _kth_largest(lum0, J - k98) < black_level:  # = np.sort(lum0)[k98]
        return STATUS_TOO_DARK, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, np.nan
    scale = np.median(lv)
    if not scale > 1e-4:
        scale = lv.mean()
        if not scale > 1e-4:
            return STATUS_TOO_DARK, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, np.nan
    y = np.zeros(J)
    Yc = np.zeros((J, C))
    for j in range(J):
        if ok[j]:
            wj = sqrt_p[j] / scale
            y[j] = lum[j] * wj
            for ch in range(C):
                Yc[j, ch] = I[j, ch] * wj
    b = Tt @ y
    c0 = y @ y
    n_bad = J - n_valid
    exact_coarse = True
    if n_bad == 0:
        G = G_full
        best, f, a, s = grid_single_pre(Ydirs, b, G[0, 0], YG0_full, yGy_full, inv_det_full, inv_yy_full)
    elif n_bad <= J // 8:
        G = G_full.copy()
        for j in range(J):
            if not ok[j]:
                for k in range(K):
                    for l in range(K):
                        G[k, l] -= T[j, k] * T[j, l]
        tr = 0.0
        for k in range(K):
            tr += G[k, k]
        A = G.copy()
        for k in range(K):
            A[k, k] += 1e-3 * tr / K * ridge_diag[k]
        E0 = np.linalg.solve(A, b)
        bc = b.copy()
        for j in range(J):
            if not ok[j]:
                p = 0.0
                for k in range(K):
                    p += T[j, k] * E0[k]
                for k in range(K):
                    bc[k] += T[j, k] * p
        best, f, a, s = grid_single_pre(Ydirs, bc, G_full[0, 0], YG0_full, yGy_full, inv_det_full, inv_yy_full)
        exact_coarse = False
    else:
        G = np.zeros((K, K))
        for j in range(J):
            if ok[j]:
                for k in range(K):
                    tk = T[j, k]
                    for l in range(K):
                        G[k, l] += tk * T[j, l]
        YG = Ydirs @ G
        D = Ydirs.shape[0]
        YG0 = np.empty(D)
        yGy = np.empty(D)
        for d in range(D):
            YG0[d] = YG[d, 0]
            q = 0.0
            for k in range(K):
                q += YG[d, k] * Ydirs[d, k]
            yGy[d] = q
        best, f, a, s = grid_single(Ydirs, YG0, yGy, b, G[0, 0])
    ybest = Ydirs[best].copy()
    if not exact_coarse:
        one = np.empty(1, fine_nb.dtype)
        one[0] = best
        _, f, a, s = fine_single(Ydirs, one, G, b)
    if s > 0 or not exact_coarse:
        if n_bad == 0:
            n, fc, ac, sc = search_single(Yfine, fine_nb[best], YG0_fine, yGy_fine, b, G[0, 0])
        else:
            n, fc, ac, sc = fine_single(Yfine, fine_nb[best], G, b)
        if fc < f:
            f, a, s = fc, ac, sc
            ybest = Yfine[n].copy()
    E = s * ybest
    E[0] += a
    rss = max(f + c0, 0.0)
    rms = np.sqrt(rss / max(float(n_valid), 1e-12))
    if C == 1:
        for k in range(K):
            out_sh[0, k] = E[k] * scale
    else:
        Gy = G @ ybest
        yGy1 = ybest @ Gy
        Ball = Tt @ Yc  # (K, C): the colour rows' right-hand sides in one product
        for ch in range(C):
            Bc = np.ascontiguousarray(Ball[:, ch])
            if s > 0:
                yb = ybest @ Bc
                _, ac, sc = _solve2(G[0, 0], Gy[0], yGy1, Bc[0], yb)
            else:
                ac, sc = max(Bc[0] / max(G[0, 0], 1e-300), 0.0), 0.0
            for k in range(K):
                out_sh[ch, k] = (sc * ybest[k] + (ac if k == 0 else 0.0)) * scale
    vx, vy, vz = E[3], E[1], E[2]
    nrm = np.sqrt(vx * vx + vy * vy + vz * vz)
    intensity = nrm / C1 * scale
    if n_bad == 0:
        info = lam_ref
    else:
        info = max(np.linalg.eigvalsh(G[1:4, 1:4].copy())[0], 0.0)
    frac = n_valid / J
    conf = frac * min(1.0, info / max(lam_ref, 1e-300)) ** 0.5 / (1.0 + (rms / (2 * noise_sigma)) ** 2)
    if not (nrm > 1e-12 and np.isfinite(nrm)):
        conf = 0.0
        dx, dy, dz = 0.0, 0.0, 0.0
    else:
        dx, dy, dz = vx / nrm, vy / nrm, vz / nrm
    conf = min(max(conf, 0.0), 1.0)
    for ch in range(C):
        for k in range(K):
            if not np.isfinite(out_sh[ch, k]):
                out_sh[:, :] = 0.0
                return STATUS_NUMERICAL, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, np.nan
    return STATUS_OK, dx, dy, dz, intensity, E[0] * scale, conf, rms


@njit(cache=True, nogil=True)
def _points_spread(lm, tri, bary, pts) -> float:
    """Write the J sample points ``pts`` (J, 2) from landmarks (468, >=2), triangles (J, 3) and barycentric
    weights (J, 3); return the RMS spread of the finite ones (0 when fewer than 2)."""
    J = tri.shape[0]
    sx = 0.0
    sy = 0.0
    sxx = 0.0
    n = 0
    for j in range(J):
        x = bary[j, 0] * lm[tri[j, 0], 0] + bary[j, 1] * lm[tri[j, 1], 0] + bary[j, 2] * lm[tri[j, 2], 0]
        y = bary[j, 0] * lm[tri[j, 0], 1] + bary[j, 1] * lm[tri[j, 1], 1] + bary[j, 2] * lm[tri[j, 2], 1]
        pts[j, 0] = x
        pts[j, 1] = y
        if np.isfinite(x) and np.isfinite(y):
            sx += x
            sy += y
            sxx += x * x + y * y
            n += 1
    spread = 0.0
    if n >= 2:
        mx = sx / n
        my = sy / n
        spread = np.sqrt(max(sxx / n - mx * mx - my * my, 0.0))
    return spread


@njit(cache=True, nogil=True)
def sample_landmarks(img, lut, lm, tri, bary, radius_per_spread, out, pts):
    """Points from landmarks, their spread, and footprint sampling, in one call.

    Args:
        img: (H, W, C) uint8; lut: (256,) float32; lm: (468, >=2) landmarks (float32 or float64).
        tri: (J, 3) int64 landmark indices; bary: (J, 3) float64 weights.
        radius_per_spread: footprint radius in units of the points' RMS spread (footprint x eye_per_spread).
        out: (J, C) float32 written (see :func:`sample_u8`); pts: (J, 2) float64 written (the pixel points).

    Returns:
        number of valid positions.
    """
    spread = _points_spread(lm, tri, bary, pts)
    return sample_u8(img, lut, pts[:, 0], pts[:, 1], radius_per_spread * spread, out)


# ---------------------------------------------------------------------------------------------------------------
# The fused per-frame kernel: landmarks -> points -> footprint samples -> the ``single`` estimate, in one call.
#
# It computes what :func:`sample_landmarks` followed by :func:`estimate_single` compute (the same case analysis,
# grids and tie rules; the samples' bilinear sums in float32, so a sample differs from the two-call path's by
# float32 rounding: ``sh`` within 1e-7 relative, weights and statuses identical), written for speed: the sampling
# in passes that vectorise (the bounds test; each tap's fractions and byte offset; the 2 x 2 pixels' 12 bytes
# as three 4-byte words, loaded without a branch; the sums over five taps in float32 from those words, 8 lanes;
# the validity test with the black count), the valid luminances and the missing positions' list in one
# branch-free pass, the right-hand sides of the luminance and the colour rows in one pass over T per five of
# its rows, the coarse grid's Y b five rows per pass, the fine candidates without their padding repeats (the
# fine grid's rows ordered by their nearest coarse direction, so a candidate list reads a few contiguous runs),
# the missing rows' Gram matrix from one gathered copy, no allocation (all buffers are slices of preallocated
# work arrays), every constant packed into one flat buffer and the work arrays into another (a compiled call
# costs about 0.06 us per array argument: the kernel takes 5), their views built in place (:func:`_view`: no
# reshape helper per view). :class:`FusedSingle` owns the packing and the buffers.
#
# Where the time goes (issue 12 round 8, h19c; a copy of the kernel returning after each part, A/B interleaved
# against the previous kernel, the 10th percentile of 600 calls, load 3.5; demo frame: 66 of 800 positions
# missing, so the downdated metric; the studio frame has all valid), hot us, before -> after: call and landmark
# test 2.0 -> 1.9; points 3.6 -> 2.5; sampling 17.8 -> 12.9 (bounds 1.7, fractions and offsets 2.9, pixel words
# 4.4, sums 2.9, validity 1.0); black count and lists 0.8 -> 0.7; median 1.8; T^T X 7.5 -> 4.2; downdate (gather,
# Gram by BLAS, Cholesky, imputation) 7.4 -> 6.0; coarse 3.6 -> 2.7; fine 4.6 -> 3.9 (BLAS Y G 2.0); colour and
# confidence 0.6. Whole call: demo 50.2 -> 37.3, studio 38.6 -> 28.3. At fine_factor 64 the fine search of the
# demo frame is 18 us (310 candidates: the gather 4.2, Y G 10.7 (BLAS, at its float64 peak), the 2x2 solves 3.1).
#
# The direction searches that cannot use the all-valid precomputed terms (the fine search of a frame with missing
# positions, the coarse search with many missing) and the y . b of the others (the all-valid fine search, the
# all-valid and imputed coarse search) are screened in float32 first (issue 12, h20b: :func:`_screened_best`,
# :func:`_screened_best_full`, :func:`_screened_coarse`): rigorous bounds of the float32
# sums' rounding give every candidate a lower bound of its exact objective and the screen's best an upper bound
# of the minimum; only the candidates whose lower bound reaches it (1-4 of ~310 on the demo recording's frames at
# fine_factor 64) are scored exactly, with the exact search's arithmetic, in list order: the same winner by
# construction. Each coarse direction's fine candidates are stored as float32 columns (their SH rows less the
# coarse row: smaller values, tighter bounds), contiguous in list order (16 MB at fine_factor 64, 5 MB at 16;
# above 40 MB they are gathered from the fine grid's columns instead). Fine search of the demo frame at
# fine_factor 64: 18 -> 8 us (the float32 sums 5, the bounds 1.4, the re-scores 0.3); studio frame 4.1 -> 1.7,
# its coarse search 3.0 -> 2.5.
#
# Issue 12, h21c (the studio frame, all positions valid; CPU cycles of each part, medians of 3000 calls of a copy
# of this kernel with a cycle-counter mark between the parts, main's kernel -> now): the views 2234 -> ~800
# (:func:`_view` instead of numba's reshape helper), the landmark test 944 -> ~360 (one flat pass), the tap
# fractions and offsets 7200 -> 4500 (each position's three x and three y once), the pixel words 13000 -> 7700
# (:func:`_tap_words8`: two gathers per eight taps), T^T X ~11000 -> ~10000 (T^T in float64, no widening), the
# coarse screen ~-500 (its 1 / det precomputed); the demo frame's fine search 21800 -> 18100 (:func:`_screen_setup`).
# Left (studio): T^T X ~4.3 us, the bilinear sums 3, the words 3.2, the points 2.4 (three gathered landmarks per
# point, scalar), the coarse search 2.6, the median 1.8, the fine search 1.8, the fractions 1.9. The kernel takes 5
# array arguments (was 9: ~0.25 us less dispatch). Every output bit is the same as main's kernel's (440 cases).
#
# Issue 12, h22a (CPU cycles by rdtsc marks between the parts, 10th percentile of 4200 calls interleaved with the
# previous kernel, load ~1; demo frame / studio frame): the first minimum of the screens' bounds as four interleaved
# chains (coarse search 6.1k -> 5.1k); the colour rows' weights in loops of one stored array (the four-store loop
# ran scalar; W^(1/2) / scale by a Markstein-corrected product, the same bits: 3.3k -> 2.3k); :func:`_dot` inlined
# by LLVM (:func:`_llvm_inline`: numba called it, ~20 cycles a call; the imputation's 66 dots 3.3k -> 1.4k); the
# lists of valid luminances and missing positions by compress-stores (:func:`_split8`, 1.8k -> 0.6k); 512-bit
# vectors where lanes are independent (:func:`_vector_512`: tap fractions 4.7k -> 3.3k, bilinear sums 7.0k -> 5.5k,
# bounds 1.7k -> 1.4k); whole call 91.7k -> 81.9k / 59.7k -> 54.2k. The missing-position fine screen
# (:func:`_screened_best`) keeps its arithmetic exactly: its survivors' Y G is one BLAS product whose rows' last
# bits depend on the number of rows (OpenBLAS), so a screen that lets through a different number of candidates
# changes the result in the last bit (seen: 3 of 17850 cases with its sums regrouped, 1e-15 relative).

_NO_FACE_CODE = -1  # the status the fused kernel returns for non-finite landmarks (the caller says "no face")

# dims[]: sizes, then offsets into the float64 constants cf, the int64 constants ci and the float64 work wf; the
# _b* entries: where cf, cs start in the one constants buffer and wq in the one work buffer (float64 units)
(_J, _K, _D, _F, _NB, _KTOP, _oT, _oTt, _oSP, _oG, _oY, _oYT, _oCO, _oYF, _oFI, _oRD, _oBA, _oPA, _oTRI, _oNB,
 _oCNT, _wSH, _wW, _wRES, _wPTS, _wLUM, _wLV, _wL0, _wI, _wB4, _wG, _wA, _wE, _wYB, _wV1, _wV2,
 _wV3, _wACC, _wFLO, _wWTS, _oYF32, _oYD32, _oFB, _NBP, _oDM, _oZ, _oFQ, _K0, _oIF, _bCF, _bCS, _bWQ,
 _NDIMS) = range(53)
_BLOCK_BYTES = 40 << 20  # the per-coarse-direction float32 candidate blocks up to this size (else gathered)
# params (cf[_oPA:]): saturation, black level, min valid fraction, noise sigma, lam_ref, radius per spread, luma,
# the largest norm of a grid direction's SH row (the float32 screen's bound)
_PAR = 10
_SCREEN_CAP = 24  # the most exact re-scores after a float32 screen (more: the exact search)


@intrinsic
def _load_u64(typingctx, arr, idx):
    """The 8 bytes of a 1-D uint8 array from byte ``idx`` on, as one little-endian uint64 (an unaligned load;
    the caller keeps ``idx + 8 <= len(arr)``)."""
    sig = types.uint64(arr, idx)

    def codegen(context, builder, signature, args):
        ary = context.make_array(signature.args[0])(context, builder, args[0])
        ptr = builder.gep(ary.data, [args[1]])
        return builder.load(builder.bitcast(ptr, ir.IntType(64).as_pointer()), align=1)

    return sig, codegen


@intrinsic
def _view(typingctx, arr, off, shape):
    """``arr.reshape(-1)[off:off + prod(shape)].reshape(shape)`` of a C-contiguous array, as a C-contiguous view
    built in place: numba's reshape calls a helper per view (about 60 cycles; the fused kernel makes ~30 per
    frame). No bounds test: the caller's offsets and sizes lie in the array (:class:`FusedSingle` packs them)."""
    if not (isinstance(arr, types.Array) and arr.layout == "C"
            and isinstance(shape, types.BaseTuple) and all(isinstance(t, types.Integer) for t in shape)):
        return None
    rt = arr.copy(ndim=len(shape), layout="C")
    sig = rt(arr, off, shape)

    def codegen(context, builder, signature, args):
        aty, oty, sty = signature.args
        a = context.make_array(aty)(context, builder, args[0])
        out = context.make_array(rt)(context, builder)
        intp = context.get_value_type(types.intp)
        dims = [context.cast(builder, builder.extract_value(args[2], i), sty[i], types.intp) for i in range(len(sty))]
        item = ir.Constant(intp, context.get_abi_sizeof(context.get_data_type(aty.dtype)))
        strides = [item]
        for d in dims[:0:-1]:
            strides.insert(0, builder.mul(strides[0], d))
        data = builder.gep(a.data, [context.cast(builder, args[1], oty, types.intp)])
        populate_array(out, data=data, shape=dims, strides=strides, itemsize=a.itemsize, meminfo=a.meminfo,
                       parent=a.parent)
        return impl_ret_borrowed(context, builder, rt, out._getvalue())

    return sig, codegen


@intrinsic
def _tap_words8(typingctx, flat, wq, o0, o1, o2, d):
    """Eight taps' pixel words at once: ``wq[o0 + i]`` (i < 8) holds tap i's byte offset ``p`` into the uint8
    image ``flat``; the 8 bytes from ``p`` (u) and from ``p + d`` (v, ``d = 3 W - 2``) are gathered and the three
    words of the fused kernel's scalar loop written to ``wq[o0 + i]``, ``wq[o1 + i]``, ``wq[o2 + i]``: ``u``'s low
    4 bytes, ``u``'s bytes 4-5 with ``v``'s bytes 2-3, ``v``'s bytes 4-7. The loads are the scalar loop's (the
    caller keeps them in the image); as one ``llvm.masked.gather`` each (numba's loop over them is not vectorised:
    LLVM cannot rule out that the image and the work array overlap), 2.4 us less for 4000 taps here."""
    if not (isinstance(flat, types.Array) and flat.dtype == types.uint8 and flat.layout == "C"
            and isinstance(wq, types.Array) and wq.dtype == types.uint32 and wq.layout == "C"):
        return None
    sig = types.void(flat, wq, o0, o1, o2, d)

    def codegen(context, builder, signature, args):
        fa = context.make_array(signature.args[0])(context, builder, args[0])
        wa = context.make_array(signature.args[1])(context, builder, args[1])
        i1, i32, i64 = ir.IntType(1), ir.IntType(32), ir.IntType(64)
        v8i32, v8i64 = ir.VectorType(i32, 8), ir.VectorType(i64, 8)
        try:  # an opaque pointer (llvmlite >= 0.44), else a typed one (the intrinsic's name follows)
            pt = ir.PointerType()
            opaque = getattr(pt, "is_opaque", False)
        except TypeError:
            opaque = False
        if not opaque:
            pt = i64.as_pointer()
        vpt = ir.VectorType(pt, 8)
        o0v, o1v, o2v, dv = [context.cast(builder, a, t, types.intp) for a, t in zip(args[2:], signature.args[2:])]
        wbase = wa.data

        def splat(x):
            u = builder.insert_element(ir.Constant(v8i64, ir.Undefined), x, ir.Constant(i32, 0))
            return builder.shuffle_vector(u, ir.Constant(v8i64, ir.Undefined), ir.Constant(v8i32, [0] * 8))

        def c(x):
            return ir.Constant(v8i64, [x] * 8)

        p = builder.zext(builder.load(builder.bitcast(builder.gep(wbase, [o0v]), v8i32.as_pointer()), align=4), v8i64)
        addr_u = builder.add(splat(builder.ptrtoint(fa.data, i64)), p)
        addr_v = builder.add(addr_u, splat(dv))
        name = "llvm.masked.gather.v8i64.v8p0" if opaque else "llvm.masked.gather.v8i64.v8p0i64"
        gather = cgutils.get_or_insert_function(builder.module, ir.FunctionType(v8i64, [vpt, i32, ir.VectorType(i1, 8),
                                                                                        v8i64]), name)
        mask = ir.Constant(ir.VectorType(i1, 8), [1] * 8)
        undef = ir.Constant(v8i64, ir.Undefined)
        u = builder.call(gather, [builder.inttoptr(addr_u, vpt), ir.Constant(i32, 1), mask, undef])
        v = builder.lshr(builder.call(gather, [builder.inttoptr(addr_v, vpt), ir.Constant(i32, 1), mask, undef]), c(16))
        w0 = builder.trunc(u, v8i32)  # B0 G0 R0 B1 (top)
        w1 = builder.trunc(builder.or_(builder.and_(builder.lshr(u, c(32)), c(0xFFFF)),
                                       builder.shl(builder.and_(v, c(0xFFFF)), c(16))), v8i32)  # G1 R1, B0 G0
        w2 = builder.trunc(builder.lshr(v, c(16)), v8i32)  # R0 B1 G1 R1 (bottom)
        for o, w in ((o0v, w0), (o1v, w1), (o2v, w2)):
            builder.store(w, builder.bitcast(builder.gep(wbase, [o]), v8i32.as_pointer()), align=4)
        return context.get_dummy_value()

    return sig, codegen


@intrinsic
def _split8(typingctx, lum, w, j0, lv, i, bad, nb):
    """Eight positions of the valid luminances' and the missing positions' lists at once: for j = j0 .. j0 + 7 in
    order, ``lum[j]`` appended to ``lv`` at ``i`` where ``w[j] > 0``, else ``j`` appended to ``bad`` (uint32) at
    ``nb``; returns how many were valid. Two ``llvm.masked.compressstore`` (numba's branch-free loop stays scalar:
    a compaction); the same lists as that loop. The caller keeps ``i + 8``, ``nb + 8`` within the lists."""
    if not (isinstance(lum, types.Array) and lum.dtype == types.float64 and isinstance(w, types.Array)
            and w.dtype == types.float64 and isinstance(lv, types.Array) and lv.dtype == types.float64
            and isinstance(bad, types.Array) and bad.dtype == types.uint32):
        return None
    sig = types.int64(lum, w, j0, lv, i, bad, nb)

    def codegen(context, builder, signature, args):
        la, wa, va, ba = [context.make_array(signature.args[k])(context, builder, args[k]) for k in (0, 1, 3, 5)]
        j0v, iv, nbv = [context.cast(builder, args[k], signature.args[k], types.intp) for k in (2, 4, 6)]
        i1, i8, i32, i64, f64 = ir.IntType(1), ir.IntType(8), ir.IntType(32), ir.IntType(64), ir.DoubleType()
        v8f64, v8i32, v8i1 = ir.VectorType(f64, 8), ir.VectorType(i32, 8), ir.VectorType(i1, 8)
        lumv = builder.load(builder.bitcast(builder.gep(la.data, [j0v]), v8f64.as_pointer()), align=8)
        wv = builder.load(builder.bitcast(builder.gep(wa.data, [j0v]), v8f64.as_pointer()), align=8)
        m = builder.fcmp_ordered(">", wv, ir.Constant(v8f64, [0.0] * 8))
        pv = builder.gep(va.data, [iv])
        pb = builder.gep(ba.data, [nbv])
        cs_f = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [v8f64, pv.type, v8i1]),
                                              "llvm.masked.compressstore.v8f64")
        cs_i = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [v8i32, pb.type, v8i1]),
                                              "llvm.masked.compressstore.v8i32")
        builder.call(cs_f, [lumv, pv, m])
        u = builder.insert_element(ir.Constant(v8i32, ir.Undefined), builder.trunc(j0v, i32), ir.Constant(i32, 0))
        jv = builder.add(builder.shuffle_vector(u, ir.Constant(v8i32, ir.Undefined), ir.Constant(v8i32, [0] * 8)),
                         ir.Constant(v8i32, list(range(8))))
        builder.call(cs_i, [jv, pb, builder.not_(m)])
        pop = cgutils.get_or_insert_function(builder.module, ir.FunctionType(i8, [i8]), "llvm.ctpop.i8")
        return builder.zext(builder.call(pop, [builder.bitcast(m, i8)]), i64)

    return sig, codegen


@intrinsic
def _fma(typingctx, a, b, c):
    """a b + c rounded once (``llvm.fma``; vectorises)."""
    sig = types.float64(types.float64, types.float64, types.float64)

    def codegen(context, builder, signature, args):
        d = ir.DoubleType()
        fn = builder.module.declare_intrinsic("llvm.fma", [d], ir.FunctionType(d, [d, d, d]))
        return builder.call(fn, args)
    return sig, codegen


@njit(cache=True, nogil=True, inline="always")
def _div_rn(a, b, r):
    """a / b correctly rounded, from ``r`` = 1 / b (correctly rounded): q = a r, then one FMA correction of its
    residual (Markstein's theorem: r within half an ulp of 1 / b and q within one ulp of a / b give RN(q + (a - b q)
    r) = RN(a / b), the residual being exact; no overflow or underflow for the caller's a >= 0 and b >= 1e-4). Two
    FMAs and a product instead of a division, which does not pipeline (tests/test_fused_kernel.py checks it against
    ``/`` on adversarial operands)."""
    q = a * r
    return _fma(_fma(-b, q, a), r, q)


@njit(cache=True, nogil=True, inline="always")
def _byte(w, k):
    """Byte ``k`` (0 = lowest) of the uint32 word ``w`` as a float32 value."""
    return np.float32(np.int32((w >> np.uint32(8 * k)) & np.uint32(255)))


@njit(cache=True, nogil=True, inline="always")
def _tap32(w0, w1, w2, fx, fy, a0, a1, a2):
    """One footprint tap in float32: the bilinear weights from the fractions (fx, fy), applied to the tap's
    2 x 2 pixels' 12 bytes in three uint32 words (``w0`` = B0 G0 R0 B1 of the top row, ``w1`` = G1 R1 of the top
    row then B0 G0 of the bottom, ``w2`` = R0 B1 G1 R1 of the bottom); returns the sums (a0, a1, a2) (B, G, R)
    plus the tap's values."""
    one = np.float32(1.0)
    gx = one - fx
    gy = one - fy
    w00 = gx * gy
    w01 = fx * gy
    w10 = gx * fy
    w11 = fx * fy
    a0 += w00 * _byte(w0, 0) + w01 * _byte(w0, 3) + w10 * _byte(w1, 2) + w11 * _byte(w2, 1)
    a1 += w00 * _byte(w0, 1) + w01 * _byte(w1, 0) + w10 * _byte(w1, 3) + w11 * _byte(w2, 2)
    a2 += w00 * _byte(w0, 2) + w01 * _byte(w1, 1) + w10 * _byte(w2, 0) + w11 * _byte(w2, 3)
    return a0, a1, a2


@intrinsic
def _vector_512(typingctx):
    """Marks the calling function ``"prefer-vector-width"="512"``: LLVM vectorises its loops with 512-bit vectors on
    a CPU that has them (it prefers 256 bits on this one). Only for functions whose vectorised loops have
    independent lanes (no reassociated reduction): their results are the same at any vector width. (Their callees
    are compiled and vectorised on their own first: :func:`_dot`, inlined into :func:`estimate_frame`, keeps its
    256-bit partial sums; every output bit was checked against the previous kernel's.)"""
    sig = types.void()

    def codegen(context, builder, signature, args):
        # (a string attribute, which llvmlite's attribute set does not list)
        set.add(builder.function.attributes, '"prefer-vector-width"="512"')
        return context.get_dummy_value()
    return sig, codegen


@intrinsic
def _llvm_inline(typingctx):
    """Marks the calling function ``alwaysinline`` for LLVM: its callers get its compiled body (its instructions
    with their own fast-math flags: the same arithmetic) instead of a call. numba keeps calls between compiled
    functions otherwise (about 20 cycles each, arrays passed as structs), which dominated a small dot product's
    cost in a loop (numba's own ``inline="always"`` inlines at its IR level instead, where the callee's code takes
    the caller's fast-math flags: not the same arithmetic)."""
    sig = types.void()

    def codegen(context, builder, signature, args):
        builder.function.attributes.add("alwaysinline")
        return context.get_dummy_value()
    return sig, codegen


@njit(cache=True, nogil=True, fastmath={"reassoc", "nsz", "contract"})
def _dot(a, b, n):
    """sum_i a[i] b[i] for i < n, reassociated (vectorised partial sums, as a BLAS dot product orders them)."""
    _llvm_inline()
    acc = 0.0
    for i in range(n):
        acc += a[i] * b[i]
    return acc


@njit(cache=True, nogil=True, fastmath={"reassoc", "nsz", "contract"})
def _dot3(a, X, n, out, k):
    """out[1 + c, k] = sum_i a[i] X[c, i] for c < 3, i < n: three dot products in one pass over ``a``
    (reassociated, as :func:`_dot`)."""
    s0 = 0.0
    s1 = 0.0
    s2 = 0.0
    for i in range(n):
        t = a[i]
        s0 += t * X[0, i]
        s1 += t * X[1, i]
        s2 += t * X[2, i]
    out[1, k] = s0
    out[2, k] = s1
    out[3, k] = s2


@njit(cache=True, nogil=True, fastmath={"reassoc", "nsz", "contract"})
def _dot3x5(A, k0, X, n, out):
    """:func:`_dot3` for the five rows ``A[k0:k0 + 5]`` in one pass over ``X``: out[1 + c, k0 + r] =
    sum_i A[k0 + r, i] X[c, i]."""
    s00 = s01 = s02 = s10 = s11 = s12 = s20 = s21 = s22 = s30 = s31 = s32 = s40 = s41 = s42 = 0.0
    for i in range(n):
        x0 = X[0, i]
        x1 = X[1, i]
        x2 = X[2, i]
        t = A[k0, i]
        s00 += t * x0
        s01 += t * x1
        s02 += t * x2
        t = A[k0 + 1, i]
        s10 += t * x0
        s11 += t * x1
        s12 += t * x2
        t = A[k0 + 2, i]
        s20 += t * x0
        s21 += t * x1
        s22 += t * x2
        t = A[k0 + 3, i]
        s30 += t * x0
        s31 += t * x1
        s32 += t * x2
        t = A[k0 + 4, i]
        s40 += t * x0
        s41 += t * x1
        s42 += t * x2
    out[1, k0], out[2, k0], out[3, k0] = s00, s01, s02
    out[1, k0 + 1], out[2, k0 + 1], out[3, k0 + 1] = s10, s11, s12
    out[1, k0 + 2], out[2, k0 + 2], out[3, k0 + 2] = s20, s21, s22
    out[1, k0 + 3], out[2, k0 + 3], out[3, k0 + 3] = s30, s31, s32
    out[1, k0 + 4], out[2, k0 + 4], out[3, k0 + 4] = s40, s41, s42


def _finite_xy(lm):
    """True when the first two columns of (N, >= 2) landmarks ``lm`` are finite (compiled: :func:`_all_finite2`;
    C-contiguous (N, 2) ones as one flat pass, which vectorises)."""
    return bool(np.isfinite(lm[:, :2]).all())


@overload(_finite_xy, jit_options={"nogil": True})
def _finite_xy_impl(lm):
    if isinstance(lm, types.Array) and lm.ndim == 2 and lm.layout == "C":
        def impl(lm):
            n2 = 2 * lm.shape[0]
            if lm.shape[1] != 2:
                return _all_finite2(lm)
            flat = _view(lm, 0, (n2,))
            n = 0
            for i in range(n2):
                n += abs(flat[i]) < np.inf
            return n == n2
    else:
        def impl(lm):
            return _all_finite2(lm)
    return impl


@njit(cache=True, nogil=True)
def _all_finite2(lm):
    """True when the first two columns of ``lm`` are finite (a count of comparisons, False for NaN: an integer
    sum that vectorises, no branch)."""
    n = 0
    for i in range(lm.shape[0]):
        n += (abs(lm[i, 0]) < np.inf) & (abs(lm[i, 1]) < np.inf)
    return n == lm.shape[0]


@njit(cache=True, nogil=True, fastmath={"reassoc", "nsz", "contract"})
def _points_spread_finite(lm, tri, bary, pts) -> float:
    """:func:`_points_spread` for finite landmarks (so finite points: no test per point; the sums
    reassociated)."""
    J = tri.shape[0]
    sx = 0.0
    sy = 0.0
    sxx = 0.0
    for j in range(J):
        i0, i1, i2 = tri[j, 0], tri[j, 1], tri[j, 2]
        x = bary[j, 0] * np.float64(lm[i0, 0]) + bary[j, 1] * np.float64(lm[i1, 0]) + bary[j, 2] * np.float64(lm[i2, 0])
        y = bary[j, 0] * np.float64(lm[i0, 1]) + bary[j, 1] * np.float64(lm[i1, 1]) + bary[j, 2] * np.float64(lm[i2, 1])
        pts[j, 0] = x
        pts[j, 1] = y
        sx += x
        sy += y
        sxx += x * x + y * y
    spread = 0.0
    if J >= 2:
        mx = sx / J
        my = sy / J
        spread = np.sqrt(max(sxx / J - mx * mx - my * my, 0.0))
    return spread


@njit(cache=True, nogil=True)
def _jacobi_rotation(app, aqq, apq):
    """(t, c, s) of the Jacobi rotation that zeroes the off-diagonal ``apq`` (apq != 0) of a symmetric matrix with
    diagonal entries ``app``, ``aqq``: t = tan, c = cos, s = sin of the angle."""
    th = (aqq - app) / (2.0 * apq)
    t = (1.0 if th >= 0 else -1.0) / (abs(th) + np.sqrt(th * th + 1.0))
    c = 1.0 / np.sqrt(t * t + 1.0)
    return t, c, t * c


@njit(cache=True, nogil=True)
def _sym3_min_eig(A):
    """Smallest eigenvalue of a symmetric 3x3 matrix (cyclic Jacobi rotations, to rounding; A is not changed)."""
    a00, a01, a02, a11, a12, a22 = A[0, 0], A[0, 1], A[0, 2], A[1, 1], A[1, 2], A[2, 2]
    for _ in range(60):
        off = a01 * a01 + a02 * a02 + a12 * a12
        if off <= 1e-34 * (a00 * a00 + a11 * a11 + a22 * a22) or off == 0.0:
            break
        # rotation in the (0, 1) plane
        if a01 != 0.0:
            t, c, s = _jacobi_rotation(a00, a11, a01)
            a00, a11 = a00 - t * a01, a11 + t * a01
            a02, a12 = c * a02 - s * a12, s * a02 + c * a12
            a01 = 0.0
        if a02 != 0.0:  # (0, 2)
            t, c, s = _jacobi_rotation(a00, a22, a02)
            a00, a22 = a00 - t * a02, a22 + t * a02
            a01, a12 = c * a01 - s * a12, s * a01 + c * a12
            a02 = 0.0
        if a12 != 0.0:  # (1, 2)
            t, c, s = _jacobi_rotation(a11, a22, a12)
            a11, a22 = a11 - t * a12, a22 + t * a12
            a01, a02 = c * a01 - s * a02, s * a01 + c * a02
            a12 = 0.0
    return min(a00, min(a11, a22))


@njit(cache=True, nogil=True)
def _solve_spd(A, b, x):
    """x = A^-1 b for a small symmetric positive definite A (Cholesky, in place on A's lower triangle; b is not
    changed). Returns False (x undefined) if A is not numerically positive definite."""
    n = A.shape[0]
    for k in range(n):
        d = A[k, k] - _dot(A[k], A[k], k)
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        A[k, k] = d
        for i in range(k + 1, n):
            A[i, k] = (A[i, k] - _dot(A[i], A[k], k)) / d
    for i in range(n):  # L z = b
        v = b[i]
        for l in range(i):
            v -= A[i, l] * x[l]
        x[i] = v / A[i, i]
    for i in range(n - 1, -1, -1):  # L^T x = z
        v = x[i]
        for l in range(i + 1, n):
            v -= A[l, i] * x[l]
        x[i] = v / A[i, i]
    return True


@njit(cache=True, nogil=True)
def _solve_lu(A, b, x):
    """x = A^-1 b (LU with partial pivoting, in place on A; b is not changed)."""
    n = A.shape[0]
    for i in range(n):
        x[i] = b[i]
    for k in range(n):
        p = k
        big = abs(A[k, k])
        for i in range(k + 1, n):
            if abs(A[i, k]) > big:
                big = abs(A[i, k])
                p = i
        if p != k:
            for l in range(n):
                A[k, l], A[p, l] = A[p, l], A[k, l]
            x[k], x[p] = x[p], x[k]
        piv = A[k, k]
        for i in range(k + 1, n):
            m = A[i, k] / piv
            if m != 0.0:
                for l in range(k + 1, n):
                    A[i, l] -= m * A[k, l]
                x[i] -= m * x[k]
    for k in range(n - 1, -1, -1):
        acc = x[k]
        for l in range(k + 1, n):
            acc -= A[k, l] * x[l]
        x[k] = acc / A[k, k]


@njit(cache=True, nogil=True, fastmath={"reassoc", "nsz", "contract"})
def _score_exact(Y, n, G, b, gy):
    """(f, a, s) of direction row ``n`` of ``Y`` in the metric G (:func:`fine_single`'s terms; ``Y G`` as a row
    product into the scratch ``gy`` (K,))."""
    K = Y.shape[1]
    for l in range(K):
        gy[l] = 0.0
    yb = 0.0
    for k in range(K):
        yk = Y[n, k]
        yb += yk * b[k]
        for l in range(K):
            gy[l] += yk * G[k, l]
    yy = 0.0
    for l in range(K):
        yy += gy[l] * Y[n, l]
    return _solve2(G[0, 0], gy[0], yy, b[0], yb)


@njit(cache=True, nogil=True)
def _fine_exact(Yf, nb, cnt, G, b, gy):
    """:func:`fine_single` over the first ``cnt`` entries of ``nb`` (the rest repeat them)."""
    best, fbest, abest, sbest = -1, np.inf, 0.0, 0.0
    for i in range(cnt):
        n = nb[i]
        f, a, s = _score_exact(Yf, n, G, b, gy)
        if f < fbest:
            best, fbest, abest, sbest = n, f, a, s
    return best, fbest, abest, sbest


@njit(cache=True, nogil=True, fastmath={"reassoc", "nsz", "contract"})
def _best_of_rows(Y, GY, n, b, g00):
    """The best of the first ``n`` candidate rows of ``Y`` (n, K) in the metric G, given ``GY = Y G``: the exact
    non-negative 2 x 2 solve (:func:`_solve2`) per row; returns (row, f, a, s), row -1 when none is finite."""
    K = Y.shape[1]
    b0 = b[0]
    best, f, a, s = -1, np.inf, 0.0, 0.0
    for i in range(n):
        yb = 0.0
        q = 0.0
        for k in range(K):
            yb += Y[i, k] * b[k]
            q += GY[i, k] * Y[i, k]
        fi, ai, si = _solve2(g00, GY[i, 0], q, b0, yb)
        if fi < f:
            best, f, a, s = i, fi, ai, si
    return best, f, a, s


@njit(cache=True, nogil=True)
def _coarse_pre(YT, b, g00, YG0, yGy, inv_det, inv_yy, yb_all, obj):
    """:func:`grid_single_pre` with ``Y b`` as K row updates into ``yb_all`` (D,) and the objectives in ``obj``
    (D,)."""
    K, D = YT.shape
    for d in range(D):
        yb_all[d] = 0.0
    k = 0
    while k + 5 <= K:  # five rows per pass (the same sums in the same order, fewer passes over yb_all)
        b0, b1, b2, b3, b4 = b[k], b[k + 1], b[k + 2], b[k + 3], b[k + 4]
        for d in range(D):
            yb_all[d] = (yb_all[d] + YT[k, d] * b0 + YT[k + 1, d] * b1 + YT[k + 2, d] * b2 + YT[k + 3, d] * b3
                         + YT[k + 4, d] * b4)
        k += 5
    while k < K:
        bk = b[k]
        for d in range(D):
            yb_all[d] += YT[k, d] * bk
        k += 1
    b0 = b[0]
    a_only = max(b0, 0.0) / max(g00, 1e-300)
    f_a = -a_only * b0
    for n in range(D):  # the objective of every direction (no branches: the loop vectorises)
        yb = yb_all[n]
        g0y = YG0[n]
        a = (yGy[n] * b0 - g0y * yb) * inv_det[n]
        s = (g00 * yb - g0y * b0) * inv_det[n]
        s_only = max(yb, 0.0) * inv_yy[n]
        f_s = -s_only * yb
        f_b = f_s if f_s <= f_a else f_a
        obj[n] = -(a * b0 + s * yb) if (a >= 0 and s >= 0) else f_b
    best, fbest = -1, np.inf
    for n in range(D):  # the first minimum (grid_single_pre's strict <)
        if obj[n] < fbest:
            best, fbest = n, obj[n]
    if best < 0:
        return best, fbest, 0.0, 0.0
    # the winner's amplitudes, as grid_single_pre computes them (its y . b: the same sum in the same order)
    a, s = _pair_pre(yb_all[best], YG0[best], yGy[best], inv_det[best], inv_yy[best], g00, b0, a_only, f_a)[1:]
    return best, fbest, a, s


_U32 = 2.0 ** -24  # float32's unit roundoff


@njit(cache=True, nogil=True, inline="always")
def _gam(n):
    """gamma_n = n u / (1 - n u) for float32's unit roundoff u (the bound of an n-term sum of rounded products)."""
    return n * _U32 / (1.0 - n * _U32)


@njit(cache=True, nogil=True, fastmath={"contract"})
def _screen_sums(DT, k0, cnt, Gp, W3, H, Q, A0, A1, A2, A3):
    """The float32 screen's sums over the candidate columns ``DT[:, :cnt]`` (K, >= cnt) (each candidate's SH row
    less a reference row): Q = d^T G d as sum_k d_k (sum_{l >= k} Gp[k, l] d_l) (``Gp``: G's upper triangle, the
    off-diagonal doubled) and A_c = W3[c] . d for the rows ``W3`` (3, K); the rows before ``k0`` are zero
    (skipped); every loop runs over the candidates (vectorised), several rows of ``DT`` per pass over a sum (fewer
    loads and stores of the sums)."""
    _vector_512()
    K = DT.shape[0]
    for i in range(cnt):
        Q[i] = 0.0
        A0[i] = 0.0
        A1[i] = 0.0
        A2[i] = 0.0
    l = k0
    while l + 2 <= K:
        u0, u1, u2 = W3[0, l], W3[1, l], W3[2, l]
        v0, v1, v2 = W3[0, l + 1], W3[1, l + 1], W3[2, l + 1]
        for i in range(cnt):
            y1 = DT[l, i]
            y2 = DT[l + 1, i]
            A0[i] += u0 * y1 + v0 * y2
            A1[i] += u1 * y1 + v1 * y2
            A2[i] += u2 * y1 + v2 * y2
        l += 2
    while l < K:
        u0, u1, u2 = W3[0, l], W3[1, l], W3[2, l]
        for i in range(cnt):
            A0[i] += u0 * DT[l, i]
            A1[i] += u1 * DT[l, i]
            A2[i] += u2 * DT[l, i]
        l += 1
    H2 = A3  # (two rows of G per pass: two inner sums, the loads of d shared)
    k = k0
    while k + 2 <= K:
        g11, g12, g22 = Gp[k, k], Gp[k, k + 1], Gp[k + 1, k + 1]
        for i in range(cnt):
            d2 = DT[k + 1, i]
            H[i] = g11 * DT[k, i] + g12 * d2
            H2[i] = g22 * d2
        l = k + 2
        while l + 4 <= K:
            p1, p2, p3, p4 = Gp[k, l], Gp[k, l + 1], Gp[k, l + 2], Gp[k, l + 3]
            r1, r2, r3, r4 = Gp[k + 1, l], Gp[k + 1, l + 1], Gp[k + 1, l + 2], Gp[k + 1, l + 3]
            for i in range(cnt):
                e1 = DT[l, i]
                e2 = DT[l + 1, i]
                e3 = DT[l + 2, i]
                e4 = DT[l + 3, i]
                H[i] += p1 * e1 + p2 * e2 + p3 * e3 + p4 * e4
                H2[i] += r1 * e1 + r2 * e2 + r3 * e3 + r4 * e4
            l += 4
        while l < K:
            p1 = Gp[k, l]
            r1 = Gp[k + 1, l]
            for i in range(cnt):
                e1 = DT[l, i]
                H[i] += p1 * e1
                H2[i] += r1 * e1
            l += 1
        for i in range(cnt):
            Q[i] += DT[k, i] * H[i] + DT[k + 1, i] * H2[i]
        k += 2
    if k < K:  # the last row (K odd)
        g = Gp[k, k]
        for i in range(cnt):
            Q[i] += DT[k, i] * (g * DT[k, i])


_U64 = 2.0 ** -53  # float64's


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _pair_floor(g00, q, g0, b0, yb, f_a):
    """The screens' lower bound of one candidate's exact 2 x 2 non-negative objective (:func:`_solve2`'s
    ``f``): the same objective at its terms' bounds, ``q`` (``y G y``) and ``g0`` (``G e0 . y``) at their lower and
    ``yb`` (``y . b``) at its upper one (``f`` falls as ``yb`` grows and rises with ``q`` and ``g0`` wherever both
    amplitudes are >= 0), ``f_a`` the ambient-only objective; -inf where the lowered metric is not positive
    definite (the candidate survives). Branch-free, so the callers' loops vectorise."""
    det = g00 * q - g0 * g0
    pd = det > 0.0
    return _pair_floor_inv(g00, q, g0, b0, yb, f_a, 1.0 / (det if pd else 1.0) if pd else -1.0)


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _pair_floor_inv(g00, q, g0, b0, yb, f_a, inv):
    """:func:`_pair_floor` with the metric's ``1 / (g00 q - g0^2)`` given (``inv``; -1 where that is not positive:
    a fixed metric's terms, precomputed per direction, save the division)."""
    pd = inv > 0.0
    a = (q * b0 - g0 * yb) * inv
    s = (g00 * yb - g0 * b0) * inv
    yp = max(yb, 0.0)
    f_s = -(yp * yp) / (q if pd else 1.0)
    f_b = min(f_s, f_a)
    f = -(a * b0 + s * yb) if (a >= 0.0) & (s >= 0.0) else f_b
    return f if pd else -np.inf


@njit(cache=True, nogil=True, inline="always", error_model="numpy")
def _pair_floor_inv2(g00, q, g0, b0, yb, f_a, inv, inv_q):
    """:func:`_pair_floor_inv` with ``1 / q`` also given (``inv_q``, where ``inv`` > 0: no division at all; the
    product by the reciprocal is within an ulp of the quotient, far inside the screens' 1e-9 slack)."""
    pd = inv > 0.0
    a = (q * b0 - g0 * yb) * inv
    s = (g00 * yb - g0 * b0) * inv
    yp = max(yb, 0.0)
    f_s = -(yp * yp) * inv_q
    f_b = min(f_s, f_a)
    f = -(a * b0 + s * yb) if (a >= 0.0) & (s >= 0.0) else f_b
    return f if pd else -np.inf


@njit(cache=True, nogil=True, inline="always")
def _first_min(flo, cnt):
    """The first index of the smallest of ``flo[:cnt]``, -1 when none is below +inf (NaN never chosen). Four
    interleaved chains (the indices i = c mod 4, each its own first minimum; branch-free), then the smallest value,
    of equal ones the smallest index: the same index as one scan's strict ``<``, without its serial chain."""
    m0, m1, m2, m3 = -1, -1, -1, -1
    f0, f1, f2, f3 = np.inf, np.inf, np.inf, np.inf
    i = 0
    while i + 4 <= cnt:
        x0, x1, x2, x3 = flo[i], flo[i + 1], flo[i + 2], flo[i + 3]
        c0, c1, c2, c3 = x0 < f0, x1 < f1, x2 < f2, x3 < f3
        m0 = i if c0 else m0
        f0 = x0 if c0 else f0
        m1 = i + 1 if c1 else m1
        f1 = x1 if c1 else f1
        m2 = i + 2 if c2 else m2
        f2 = x2 if c2 else f2
        m3 = i + 3 if c3 else m3
        f3 = x3 if c3 else f3
        i += 4
    while i < cnt:  # (the tail's indices follow all the chains')
        if flo[i] < f0:
            m0, f0 = i, flo[i]
        i += 1
    m, fm = m0, f0
    if m1 >= 0 and (f1 < fm or (f1 == fm and (m < 0 or m1 < m))):
        m, fm = m1, f1
    if m2 >= 0 and (f2 < fm or (f2 == fm and (m < 0 or m2 < m))):
        m, fm = m2, f2
    if m3 >= 0 and (f3 < fm or (f3 == fm and (m < 0 or m3 < m))):
        m, fm = m3, f3
    return m


@njit(cache=True, nogil=True, inline="always")
def _survivors(flo, cnt, fu, ta, ts):
    """The screens' cut: ``fu`` (the objective at the best lower bound's candidate, its terms at their other
    bounds: an upper bound of the minimum) with a 1e-9 relative slack for the float64 2 x 2 solve over its terms
    ``ta`` = a b0 and ``ts`` = s yb, and how many of ``flo[:cnt]`` reach it (the candidates re-scored exactly)."""
    bound = fu + 1e-9 * (abs(fu) + abs(ta) + abs(ts))
    n = 0
    for i in range(cnt):
        n += 1 if flo[i] <= bound else 0
    return bound, n


@njit(cache=True, nogil=True, fastmath={"reassoc", "nsz", "contract"})
def _screen_setup(G, yref, b, gy, Gp, W3):
    """:func:`_screened_best`'s per-metric terms: ``gy = G yref``, ``qref = yref . gy``, ``g0ref = G[0] . yref``,
    ``ybref = yref . b``, ``rn = |gy|``, ``g2 = min(||G||_F, max row sum of |G|)`` (>= G's largest eigenvalue),
    ``g0n = |G[0]|``, ``bn = |b|``; the screen's float32 weights ``W3`` (G[0], b, 2 gy) and ``Gp`` (G's upper
    triangle, the off-diagonal doubled). The sums reassociated (they vectorise; they were latency-bound scalar
    chains): every use is a screen bound or a float32 screen term, whose error bounds (gamma_n) hold for any
    summation order; the winner is re-scored exactly, so the result does not depend on their last bits."""
    K = G.shape[0]
    qref = 0.0
    g0ref = 0.0
    ybref = 0.0
    rn = 0.0
    for k in range(K):
        rk = 0.0
        for l in range(K):
            rk += G[k, l] * yref[l]
        gy[k] = rk
        qref += yref[k] * rk
        g0ref += G[0, k] * yref[k]
        ybref += yref[k] * b[k]
        rn += rk * rk
    rn = np.sqrt(rn)
    for k in range(K):
        W3[0, k] = np.float32(G[0, k])
        W3[1, k] = np.float32(b[k])
        W3[2, k] = np.float32(2.0 * gy[k])
        for l in range(K):
            Gp[k, l] = np.float32(G[k, l] * (1.0 if l == k else 2.0)) if l >= k else np.float32(0.0)
    gF = 0.0
    for k in range(K):
        for l in range(K):
            gF += G[k, l] * G[k, l]
    gF = np.sqrt(gF)
    gR = 0.0  # the largest row sum of |G| (>= its largest eigenvalue, as ||G||_F is)
    for k in range(K):
        t = 0.0
        for l in range(K):
            t += abs(G[k, l])
        gR = max(gR, t)
    g2 = min(gF, gR)
    g0n = 0.0
    bn = 0.0
    for k in range(K):
        g0n += G[0, k] * G[0, k]
        bn += b[k] * b[k]
    return qref, g0ref, ybref, rn, g2, np.sqrt(g0n), np.sqrt(bn)


@njit(cache=True, nogil=True, error_model="numpy")  # (divisions without a zero test: they vectorise)
def _screened_best(DT, yref, dmax, Yex, nb, cnt, ident, G, b, ymax, Gp, W3, sc, flo, gy, Ys, GYs, cap, k0=0):
    """The best of the candidate rows ``nb[:cnt]`` of ``Yex`` (n, K) in the metric G (the first minimum of the
    objective in list order, as :func:`_best_of_rows` finds it from the BLAS product ``Y G``), by a float32 screen
    and an exact float64 re-score of the candidates the screen cannot exclude.

    Each candidate's row is ``y = yref + d`` with ``d`` its float32 column of ``DT`` (``|d| <= dmax``); the terms
    of the objective are ``yGy = yref G yref + 2 (G yref) . d + d G d``, ``g0y = G[0] . yref + G[0] . d`` and
    ``yb = yref . b + b . d``: the parts in ``yref`` exact (float64, once), the parts in ``d`` float32 sums
    (:func:`_screen_sums`), each within the standard bound of a rounded sum of rounded products (gamma_n of the
    sum of the terms' sizes, bounded with ``dmax`` and the norms of G, G yref, G[0] and b), plus the float64
    rounding of the exact score (gamma_n of the terms' sizes with ``|y| <= ymax``). The objective
    (:func:`_solve2`'s non-negative 2 x 2 minimum) is the minimum over a, s >= 0 of functions affine in
    (yGy, g0y, yb), non-decreasing in yGy and g0y and non-increasing in yb: its value at (yGy - e_yy, g0y - e_g,
    yb + e_b) is a lower bound of a candidate's exact objective (-inf where that 2 x 2 matrix is not positive
    definite), the value of the screen's best at (+e_yy, +e_g, -e_b) an upper bound of the minimum. Only the
    candidates whose lower bound reaches that upper bound (plus 1e-9 of the scores' size, for the float64
    evaluation of the 2 x 2 solves) can be the exact search's winner; they are re-scored as the exact search
    scores them (their rows' ``Y G`` in one BLAS product, :func:`_best_of_rows`), in list order.

    Args:
        DT: (K, >= cnt) float32, column i = candidate i's row less ``yref`` (K,) float64; dmax: the largest
            column norm; Yex: (N, K) float64 rows; nb: (>= cnt,) int64 candidate i's row of Yex (ignored when
            ``ident``: row i); G: (K, K) float64 metric; b: (K,); ymax: the largest row norm; k0: the rows of
            ``DT`` before it are zero (the fine blocks' row 0: every direction's Y_00 is the same). Gp (K, K),
            W3 (3, K), sc (6, >= cnt) float32 and flo (>= cnt,), gy (K,), Ys, GYs (>= cap, K) float64: scratch.
        cap: the most re-scores; more survivors (an ill-conditioned frame) return row -2 (the caller searches
            exactly).

    Returns:
        (row of Yex, or -1 when none is finite, or -2; f, a, s, the number of candidates re-scored).
    """
    _vector_512()
    K = G.shape[0]
    qref, g0ref, ybref, rn, g2, g0n, bn = _screen_setup(G, yref, b, gy, Gp, W3)
    H, Q, A0, A1, A2 = sc[0], sc[1], sc[2], sc[3], sc[4]
    _screen_sums(DT, 0 if ident else k0, cnt, Gp, W3, H, Q, A0, A1, A2, sc[5])
    # float32: a rounded sum of n products of rounded inputs is within gamma(n + 2) of the sum of the terms'
    # sizes: A0 (G[0] . d) K terms, <= dmax |G[0]|; A1 (b . d) <= dmax |b|; A2 (2 G yref . d) <= 2 dmax |G yref|;
    # Q: inner sums (<= K terms) then K products, <= gamma(2 K + 3) dmax^2 g2; the float64 parts and the exact
    # score's own rounding: gamma64(2 K + 3) ymax^2 g2 and gamma64(K + 2) ymax |G[0]|, |b|
    e64 = (2 * K + 4) * _U64 * 1.01
    e_g = _gam(K + 2) * dmax * g0n + e64 * ymax * g0n
    e_b = _gam(K + 2) * dmax * bn + e64 * ymax * bn
    e_yy = _gam(2 * K + 3) * dmax * dmax * g2 + _gam(K + 2) * 2.0 * dmax * rn + e64 * ymax * ymax * g2
    g00 = G[0, 0]
    b0 = b[0]
    a_only = max(b0, 0.0) / max(g00, 1e-300)
    f_a = -a_only * b0
    q0 = qref - e_yy
    g0l = g0ref - e_g
    yb0 = ybref + e_b
    for i in range(cnt):  # the lower bounds (no branches: the loop vectorises)
        q = q0 + (np.float64(A2[i]) + np.float64(Q[i]))
        g0 = g0l + np.float64(A0[i])
        yb = yb0 + np.float64(A1[i])
        flo[i] = _pair_floor(g00, q, g0, b0, yb, f_a)
    m = _first_min(flo, cnt)
    if m < 0:  # nothing finite
        return -1, np.inf, 0.0, 0.0, 0
    qh = qref + np.float64(A2[m]) + np.float64(Q[m]) + e_yy
    g0h = g0ref + np.float64(A0[m]) + e_g
    ybh = ybref + np.float64(A1[m]) - e_b
    if not g00 * qh - g0h * g0h > 0.0:
        return -2, np.inf, 0.0, 0.0, 0
    fu, au, su = _solve2(g00, g0h, qh, b0, ybh)
    bound, n = _survivors(flo, cnt, fu, au * b0, su * ybh)
    if n > cap:
        return -2, np.inf, 0.0, 0.0, n
    n = 0
    for i in range(cnt):  # the survivors' rows, in list order
        if flo[i] <= bound:
            r = i if ident else nb[i]
            for k in range(K):
                Ys[n, k] = Yex[r, k]
            sc[0, n] = r  # (H is spent) the row, exactly (rows < 2^24)
            n += 1
    np.dot(Ys[:n], G, GYs[:n])
    j, f, a, s = _best_of_rows(Ys, GYs, n, b, g00)
    if j < 0:
        return -1, np.inf, 0.0, 0.0, n
    return int(sc[0, j]), f, a, s, n


@njit(cache=True, nogil=True, fastmath={"contract"})
def _screen_dot(DT, k0, cnt, w, out):
    """out[i] = w . DT[:, i] for i < cnt in float32, the rows before ``k0`` being zero (eight, then four rows of
    ``DT`` per pass over ``out``; vectorised)."""
    _vector_512()
    K = DT.shape[0]
    for i in range(cnt):
        out[i] = 0.0
    l = k0
    while l + 8 <= K:
        w1, w2, w3, w4 = w[l], w[l + 1], w[l + 2], w[l + 3]
        w5, w6, w7, w8 = w[l + 4], w[l + 5], w[l + 6], w[l + 7]
        for i in range(cnt):
            out[i] += (w1 * DT[l, i] + w2 * DT[l + 1, i] + w3 * DT[l + 2, i] + w4 * DT[l + 3, i]
                       + w5 * DT[l + 4, i] + w6 * DT[l + 5, i] + w7 * DT[l + 6, i] + w8 * DT[l + 7, i])
        l += 8
    while l + 4 <= K:
        w1, w2, w3, w4 = w[l], w[l + 1], w[l + 2], w[l + 3]
        for i in range(cnt):
            out[i] += w1 * DT[l, i] + w2 * DT[l + 1, i] + w3 * DT[l + 2, i] + w4 * DT[l + 3, i]
        l += 4
    while l < K:
        w1 = w[l]
        for i in range(cnt):
            out[i] += w1 * DT[l, i]
        l += 1


@njit(cache=True, nogil=True)
def _exact_full(Yex, m, b, g00, q, g0):
    """The all-valid search's score of fine row ``m`` (its ``y . b`` as the sequential sum it is computed as)."""
    yb = 0.0
    for k in range(Yex.shape[1]):
        yb += Yex[m, k] * b[k]
    return _solve2(g00, g0, q, b[0], yb)


@njit(cache=True, nogil=True, error_model="numpy")  # (divisions without a zero test: they vectorise)
def _screened_best_full(DT, yref, dmax, Yex, nb, cnt, FQ, g00, b, ymax, w32, sc, flo, cap, k0=0):
    """:func:`_screened_best` for the all-valid metric, whose per-candidate terms ``g0y`` and ``yGy`` are
    precomputed (``FQ`` (2, >= cnt): exact, the values the exact search uses): only ``y . b = yref . b + b . d``
    is screened in float32 (:func:`_screen_dot`), within ``e_b``; the survivors are scored as the exact search
    scores them (:func:`_exact_full`), in list order. Returns (row of Yex or -1 or -2, f, a, s, number
    re-scored)."""
    _vector_512()
    K = b.shape[0]
    ybref = 0.0
    bn = 0.0
    for k in range(K):
        ybref += yref[k] * b[k]
        bn += b[k] * b[k]
        w32[k] = np.float32(b[k])
    bn = np.sqrt(bn)
    A = sc[0]
    _screen_dot(DT, k0, cnt, w32, A)
    e_b = _gam(K + 2) * dmax * bn + (2 * K + 4) * _U64 * 1.01 * ymax * bn
    b0 = b[0]
    a_only = max(b0, 0.0) / max(g00, 1e-300)
    f_a = -a_only * b0
    yb0 = ybref + e_b
    for i in range(cnt):  # the lower bounds (no branches: the loop vectorises)
        q = FQ[1, i]
        g0 = FQ[0, i]
        yb = yb0 + np.float64(A[i])
        flo[i] = _pair_floor(g00, q, g0, b0, yb, f_a)
    m = _first_min(flo, cnt)
    if m < 0:
        return -1, np.inf, 0.0, 0.0, 0
    q = FQ[1, m]
    g0 = FQ[0, m]
    if not g00 * q - g0 * g0 > 0.0:
        return -2, np.inf, 0.0, 0.0, 0
    ybh = ybref + np.float64(A[m]) - e_b
    fu, au, su = _solve2(g00, g0, q, b0, ybh)
    bound, n = _survivors(flo, cnt, fu, au * b0, su * ybh)
    if n > cap:
        return -2, np.inf, 0.0, 0.0, n
    best, fbest, abest, sbest = -1, np.inf, 0.0, 0.0
    for i in range(cnt):
        if flo[i] <= bound:
            r = nb[i]
            f, a, s = _exact_full(Yex, r, b, g00, FQ[1, i], FQ[0, i])
            if f < fbest:
                best, fbest, abest, sbest = r, f, a, s
    return best, fbest, abest, sbest, n


@njit(cache=True, nogil=True, error_model="numpy")  # (divisions without a zero test: they vectorise)
def _screened_coarse(Y32T, YT, b, g00, YG0, yGy, inv_det, inv_yy, ymax, w32, A, flo, cap, inv_floor=None,
                     inv_q=None):
    """:func:`_coarse_pre`'s search (the first minimum over the D coarse directions with the all-valid metric's
    precomputed terms) by a float32 screen of ``Y b`` (``Y32T`` (K, D) float32; :func:`_screened_best_full`'s
    bound) and an exact re-score of the survivors with :func:`_coarse_pre`'s own arithmetic (``y . b`` summed in
    row order, the same case analysis), in direction order. ``w32`` (K,), ``A`` (>= D,) float32 and ``flo``
    (>= D,) scratch; ``inv_floor`` (D,) optional, :func:`_pair_floor_inv`'s ``inv`` of each direction (computed
    here when None), and with it ``inv_q`` (D,) optional, ``1 / yGy`` where ``inv_floor`` > 0 (no division per
    direction: :func:`_pair_floor_inv2`). Returns (direction or -2 when more than ``cap`` survive, f, a, s, number
    re-scored)."""
    _vector_512()
    K, D = YT.shape
    bn = 0.0
    for k in range(K):
        bn += b[k] * b[k]
        w32[k] = np.float32(b[k])
    bn = np.sqrt(bn)
    _screen_dot(Y32T, 0, D, w32, A)
    e_b = _gam(K + 2) * ymax * bn + (2 * K + 4) * _U64 * 1.01 * ymax * bn
    b0 = b[0]
    a_only = max(b0, 0.0) / max(g00, 1e-300)
    f_a = -a_only * b0
    for i in range(D):  # the lower bounds (no branches: the loop vectorises)
        q = yGy[i]
        g0 = YG0[i]
        yb = np.float64(A[i]) + e_b
        if inv_floor is None:
            flo[i] = _pair_floor(g00, q, g0, b0, yb, f_a)
        elif inv_q is None:
            flo[i] = _pair_floor_inv(g00, q, g0, b0, yb, f_a, inv_floor[i])
        else:
            flo[i] = _pair_floor_inv2(g00, q, g0, b0, yb, f_a, inv_floor[i], inv_q[i])
    m = _first_min(flo, D)
    if m < 0 or not g00 * yGy[m] - YG0[m] * YG0[m] > 0.0:
        return -2, np.inf, 0.0, 0.0, 0
    ybh = np.float64(A[m]) - e_b
    fu, au, su = _solve2(g00, YG0[m], yGy[m], b0, ybh)
    bound, n = _survivors(flo, D, fu, au * b0, su * ybh)
    if n > cap:
        return -2, np.inf, 0.0, 0.0, n
    best, fbest, abest, sbest = -1, np.inf, 0.0, 0.0
    for i in range(D):
        if flo[i] <= bound:  # _coarse_pre's arithmetic for direction i
            yb = 0.0
            for k in range(K):
                yb += YT[k, i] * b[k]
            f, a, s = _pair_pre(yb, YG0[i], yGy[i], inv_det[i], inv_yy[i], g00, b0, a_only, f_a)
            if f < fbest:
                best, fbest, abest, sbest = i, f, a, s
    return best, fbest, abest, sbest, n


@njit(cache=True, nogil=True)
def estimate_frame(img, lm, keep, cb, wb):
    """One BGR uint8 frame and its landmarks -> the ``single`` estimate (see the block comment above).

    Args:
        img: (H, W, 3) uint8 C-contiguous, H, W >= 2, under 2 GB (the linear table: the model's gamma is 1).
        lm: (468, >=2) landmarks, float32 or float64. keep: (J,) bool (False positions are missing, as NaN
            samples; all True for none).
        cb: the packed constants (:class:`FusedSingle`), one float64 buffer (a compiled call costs about 0.06 us
            per array argument) holding ``ci`` (int64, starting with the sizes and offsets), ``cf`` (float64) and
            ``cs`` (float32: the fine and coarse grids' SH rows, for the float32 screens of :func:`_screened_best`).
        wb: the work buffer, float64 ``wf`` then uint32 ``wq``.

    Returns:
        the status (:data:`facelight_torch.light.core.STATUS`, or -1 for non-finite landmarks); the results are
        in ``wf``: sh (3, K) rows R, G, B, weights (J,), [status, d_x, d_y, d_z, intensity, ambient, confidence,
        rms], the points (J, 2).
    """
    _vector_512()
    ci = cb.view(np.int64)
    dims = ci  # (the sizes and offsets lead the int64 constants)
    cf = cb[dims[_bCF]:]
    cs = cb[dims[_bCS]:].view(np.float32)
    wf = wb
    wq = wb[dims[_bWQ]:].view(np.uint32)
    J, K, D, F, NB = dims[_J], dims[_K], dims[_D], dims[_F], dims[_NB]
    T = _view(cf, dims[_oT], (J, K))
    sqrt_p = cf[dims[_oSP]:dims[_oSP] + J]
    G_full = _view(cf, dims[_oG], (K, K))
    Ydirs = _view(cf, dims[_oY], (D, K))
    YT = _view(cf, dims[_oYT], (K, D))
    co = _view(cf, dims[_oCO], (4, D))
    Yfine = _view(cf, dims[_oYF], (F, K))
    fi = _view(cf, dims[_oFI], (2, F))
    ridge_diag = cf[dims[_oRD]:dims[_oRD] + K]
    bary = _view(cf, dims[_oBA], (J, 3))
    par = cf[dims[_oPA]:dims[_oPA] + _PAR]
    tri = _view(ci, dims[_oTRI], (J, 3))
    fine_nb = _view(ci, dims[_oNB], (D, NB))
    fine_cnt = ci[dims[_oCNT]:dims[_oCNT] + D]
    out_sh = _view(wf, dims[_wSH], (3, K))
    out_w = wf[dims[_wW]:dims[_wW] + J]
    res = wf[dims[_wRES]:dims[_wRES] + 8]
    pts = _view(wf, dims[_wPTS], (J, 2))
    lum = wf[dims[_wLUM]:dims[_wLUM] + J]
    lv = wf[dims[_wLV]:dims[_wLV] + J]
    I = _view(wf, dims[_wI], (3, J))  # the samples, RGB rows
    B4 = _view(wf, dims[_wB4], (4, K))
    G = _view(wf, dims[_wG], (K, K))
    A = _view(wf, dims[_wA], (K, K))
    E = wf[dims[_wE]:dims[_wE] + K]
    yb_all = wf[dims[_wYB]:dims[_wYB] + D]
    v1 = wf[dims[_wV1]:dims[_wV1] + K]
    v2 = wf[dims[_wV2]:dims[_wV2] + K]
    v3 = wf[dims[_wV3]:dims[_wV3] + K]
    lum0 = wf[dims[_wL0]:dims[_wL0] + J]
    flo = wf[dims[_wFLO]:dims[_wFLO] + max(D, NB)]
    NBP = dims[_NBP]  # the candidate blocks' padded width (0: no blocks, the candidates gathered)
    blocks = _view(cs, dims[_oFB], (D, K, NBP))
    YdT32 = _view(cs, dims[_oYD32], (K, D))
    dmax = cf[dims[_oDM]:dims[_oDM] + D]  # the blocks' largest column norms
    zeroK = cf[dims[_oZ]:dims[_oZ] + K]
    fq = _view(cf, dims[_oFQ], (D, 2, NBP))  # the blocks' candidates' (YG0, yGy)
    inv_floor = cf[dims[_oIF]:dims[_oIF] + D]  # the coarse screen's 1 / det per direction (all-valid metric)
    inv_q = cf[dims[_oIF] + D:dims[_oIF] + 2 * D]  # and its 1 / yGy where that det > 0
    nm = max(NB, D)  # (the screen's float32 scratch, once the taps are spent)
    wq32 = wq.view(np.float32)
    o = J
    Gp32 = _view(wq32, o, (K, K))
    o += K * K
    Wr3 = _view(wq32, o, (3, K))
    o += 3 * K
    scr = _view(wq32, o, (6, nm))
    o += 6 * nm
    YTg = _view(wq32, o, (K, NB))
    saturation, black_level, min_valid_fraction, noise_sigma, lam_ref = par[0], par[1], par[2], par[3], par[4]
    for i in range(8):
        res[i] = 0.0
    res[7] = np.nan
    if not _finite_xy(lm):
        res[0] = _NO_FACE_CODE
        return _NO_FACE_CODE

    # ---- points and their spread (as sample_landmarks; every landmark is finite)
    spread = _points_spread_finite(lm, tri, bary, pts)
    radius = par[5] * spread

    # ---- footprint samples (the arithmetic of _sample_bgr_linear, in passes: the taps' byte offsets and
    # fractions, the pixel bytes, the weighted sums, the validity test; the second and third vectorise over the
    # positions)
    H, W, _ = img.shape
    flat = img.reshape(-1)
    W3 = 3 * W
    inb = wq[33 * J:34 * J]  # 1 where the point's taps lie in the image
    pix = _view(wq, 0, (5, 3, J))  # each tap's bytes (below)
    frac = _view(wq32, 20 * J, (6, J))  # the fractions of the taps' three x and three y (below)
    cx = lum  # (scratch until the samples are done) the points, or (PIXEL_CENTRE, radius 0) for a point with a
    cy = lv  # tap outside: every tap's offset lies in the image
    rj = lum0
    for j in range(J):
        xj = pts[j, 0]
        yj = pts[j, 1]
        ok_j = ((xj + radius * -1.0 - PIXEL_CENTRE >= 0.0) & (yj + radius * -1.0 - PIXEL_CENTRE >= 0.0)
                & (xj + radius - PIXEL_CENTRE <= W - 1) & (yj + radius - PIXEL_CENTRE <= H - 1))
        inb[j] = ok_j
        cx[j] = xj if ok_j else PIXEL_CENTRE
        cy[j] = yj if ok_j else PIXEL_CENTRE
        rj[j] = radius if ok_j else 0.0
    # each tap's fractions and byte offset (vectorised; few arrays per pass, or the loop is not vectorised), then
    # its 2 x 2 pixels' bytes as four 4-byte words (no branch: x0 <= W - 2 and y0 <= H - 2, so the bytes
    # p + W3 - 2 .. p + W3 + 5 lie in the image; the caller keeps the image under 2 GB): the top row's
    # B0 G0 R0 B1 and R0 B1 G1 R1, the same for the bottom
    # the taps lie at three x (_FX[0:3]: 0, +1, -1 radius; taps 3 and 4 share tap 0's) and three y (_FY[0], _FY[3],
    # _FY[4]; taps 1 and 2 share tap 0's): each x and y, its pixel and fraction computed once per position
    fxa, fxb, fxc, fya, fyb, fyc = _FX[0], _FX[1], _FX[2], _FY[0], _FY[3], _FY[4]
    for j in range(J):
        xa = cx[j] + rj[j] * fxa - PIXEL_CENTRE
        xb = cx[j] + rj[j] * fxb - PIXEL_CENTRE
        xc = cx[j] + rj[j] * fxc - PIXEL_CENTRE
        ya = cy[j] + rj[j] * fya - PIXEL_CENTRE
        yb = cy[j] + rj[j] * fyb - PIXEL_CENTRE
        yc = cy[j] + rj[j] * fyc - PIXEL_CENTRE
        xa0 = min(int(xa), W - 2)
        xb0 = min(int(xb), W - 2)
        xc0 = min(int(xc), W - 2)
        ya0 = min(int(ya), H - 2)
        yb0 = min(int(yb), H - 2)
        yc0 = min(int(yc), H - 2)
        frac[0, j] = np.float32(xa - xa0)
        frac[1, j] = np.float32(xb - xb0)
        frac[2, j] = np.float32(xc - xc0)
        frac[3, j] = np.float32(ya - ya0)
        frac[4, j] = np.float32(yb - yb0)
        frac[5, j] = np.float32(yc - yc0)
        pix[0, 0, j] = np.uint32(ya0 * W3 + 3 * xa0)  # the byte offsets, replaced by the bytes below
        pix[1, 0, j] = np.uint32(ya0 * W3 + 3 * xb0)
        pix[2, 0, j] = np.uint32(ya0 * W3 + 3 * xc0)
        pix[3, 0, j] = np.uint32(yb0 * W3 + 3 * xa0)
        pix[4, 0, j] = np.uint32(yc0 * W3 + 3 * xa0)
    for t in range(5):
        j0 = 0
        while j0 + 8 <= J:  # eight taps at a time by two gathers (the same words as the loop below)
            _tap_words8(flat, wq, 3 * t * J + j0, (3 * t + 1) * J + j0, (3 * t + 2) * J + j0, W3 - 2)
            j0 += 8
        for j in range(j0, J):
            p = np.int64(pix[t, 0, j])
            u = _load_u64(flat, p)  # (p + 8 <= size: the bottom row follows)
            v = _load_u64(flat, p + W3 - 2) >> np.uint64(16)  # (ends at byte p + W3 + 5)
            pix[t, 0, j] = np.uint32(u & np.uint64(0xFFFFFFFF))  # B0 G0 R0 B1 (top)
            pix[t, 1, j] = np.uint32(((u >> np.uint64(32)) & np.uint64(0xFFFF))
                                     | ((v & np.uint64(0xFFFF)) << np.uint64(16)))  # G1 R1 (top) B0 G0 (bottom)
            pix[t, 2, j] = np.uint32((v >> np.uint64(16)) & np.uint64(0xFFFFFFFF))  # R0 B1 G1 R1 (bottom)
    # the bilinear sums in float32 (the five taps written out: the loop vectorises over the positions)
    acc = _view(wq32, 30 * J, (3, J))  # B, G, R sums
    for j in range(J):
        b0, g0, r0 = np.float32(0.0), np.float32(0.0), np.float32(0.0)
        b0, g0, r0 = _tap32(pix[0, 0, j], pix[0, 1, j], pix[0, 2, j], frac[0, j], frac[3, j],
                            b0, g0, r0)
        b0, g0, r0 = _tap32(pix[1, 0, j], pix[1, 1, j], pix[1, 2, j], frac[1, j], frac[3, j],
                            b0, g0, r0)
        b0, g0, r0 = _tap32(pix[2, 0, j], pix[2, 1, j], pix[2, 2, j], frac[2, j], frac[3, j],
                            b0, g0, r0)
        b0, g0, r0 = _tap32(pix[3, 0, j], pix[3, 1, j], pix[3, 2, j], frac[0, j], frac[4, j],
                            b0, g0, r0)
        b0, g0, r0 = _tap32(pix[4, 0, j], pix[4, 1, j], pix[4, 2, j], frac[0, j], frac[5, j],
                            b0, g0, r0)
        acc[0, j] = b0
        acc[1, j] = g0
        acc[2, j] = r0
    # the samples as float32 values (I is RGB: the bytes' BGR reversed; NaN where missing) and the validity test
    # of estimate_single (no branches)
    sc = np.float32(0.2 / 255.0)
    n_valid = 0
    n_lit = 0
    for j in range(J):
        use = (inb[j] != 0) & keep[j]
        i0 = np.float64(np.float32(acc[2, j] * sc)) if use else np.nan
        i1 = np.float64(np.float32(acc[1, j] * sc)) if use else np.nan
        i2 = np.float64(np.float32(acc[0, j] * sc)) if use else np.nan
        good = ((i0 < saturation) & (i0 > -0.01) & (i1 < saturation) & (i1 > -0.01) & (i2 < saturation)
                & (i2 > -0.01))  # False for NaN
        I[0, j] = i0
        I[1, j] = i1
        I[2, j] = i2
        lj = par[6] * i0 + par[7] * i1 + par[8] * i2
        lum[j] = lj
        l0 = lj if np.isfinite(lj) else 0.0
        lum0[j] = l0
        n_lit += 1 if l0 >= black_level else 0
        out_w[j] = 1.0 if good else 0.0
        n_valid += 1 if good else 0

    # ---- the black test, the median (as estimate_single)
    for c in range(3):
        for k in range(K):
            out_sh[c, k] = 0.0
    if n_valid < max(K + 2, min_valid_fraction * J):
        res[0] = STATUS_TOO_FEW
        return STATUS_TOO_FEW
    i = 0
    n_bad = 0
    bad = wq[0:J]  # (the taps' words are spent) the missing positions
    j0 = 0
    while j0 + 8 <= J:  # the valid luminances and the missing positions' list, eight positions at a time
        c = _split8(lum, out_w, j0, lv, i, bad, n_bad)
        i += c
        n_bad += 8 - c
        j0 += 8
    for j in range(j0, J):  # (the rest: the same lists, no branch)
        use = out_w[j] > 0
        lv[i] = lum[j]
        i += 1 if use else 0
        bad[n_bad] = j
        n_bad += 0 if use else 1
    # np.sort(lum0)[k98] < black level (k98 = int(0.98 (J - 1))): the (J - k98)-th largest value is below it, i.e.
    # fewer than J - k98 values reach it
    if n_lit < dims[_KTOP]:
        res[0] = STATUS_TOO_DARK
        return STATUS_TOO_DARK
    scale = _median_inner(lv[:n_valid], n_valid)  # np.median's own selection (lv is scratch)
    if not scale > 1e-4:
        tot = 0.0
        for j in range(J):  # lv was reordered: the mean in the valid positions' order, as lv.mean()
            if out_w[j] > 0:
                tot += lum[j]
        scale = tot / n_valid
        if not scale > 1e-4:
            res[0] = STATUS_TOO_DARK
            return STATUS_TOO_DARK

    # ---- the right-hand sides in one pass over T: P = T^T X (K, 3) for the colour rows X = W^(1/2) I / scale (0
    # where missing), kept in B4[1:4] (B4[1 + c, k] = P[k, c]); the luminance's b = T^T y = P luma (y = X^T luma);
    # c = y^T y. The colour rows are needed at the chosen direction only (below): ybest . P[:, c].
    b = B4[0]
    Tt = _view(cf, dims[_oTt], (K, J))  # (float64: T^T X without a widening per entry)
    X = _view(wf, dims[_wACC], (3, J))  # the colour rows (3, J)
    yv = lum0  # (the black test is done) y = W^(1/2) lum / scale, 0 where missing
    # (one array stored per loop, selects, no branch: each loop vectorises; storing the four in one loop needs more
    # run-time overlap checks than LLVM makes, and that loop ran scalar)
    ws = lv  # (the median is done: scratch) W^(1/2) / scale
    r_scale = 1.0 / scale
    for j in range(J):
        ws[j] = _div_rn(sqrt_p[j], scale, r_scale)  # sqrt_p[j] / scale, the same bits
    for j in range(J):
        yv[j] = lum[j] * ws[j] if out_w[j] > 0 else 0.0
    for c in range(3):
        Ic = I[c]
        Xc = X[c]
        for j in range(J):
            Xc[j] = Ic[j] * ws[j] if out_w[j] > 0 else 0.0
    k = 0
    while k + 5 <= K:  # five rows of T^T per pass over X (15 sums in registers)
        _dot3x5(Tt, k, X, J, B4)
        k += 5
    while k < K:
        _dot3(Tt[k], X, J, B4, k)
        k += 1
    for k in range(K):
        b[k] = par[6] * B4[1, k] + par[7] * B4[2, k] + par[8] * B4[3, k]
    c0 = _dot(yv, yv, J)
    exact_coarse = True
    if n_bad == 0:
        Gm = G_full
        best, f, a, s, _ = _screened_coarse(YdT32, YT, b, G_full[0, 0], co[0], co[1], co[2], co[3], par[9], Wr3[0],
                                            scr[0], flo, _SCREEN_CAP, inv_floor, inv_q)
        if best == -2:
            best, f, a, s = _coarse_pre(YT, b, G_full[0, 0], co[0], co[1], co[2], co[3], yb_all, flo)
    elif n_bad <= J // 8:
        # nearly all valid: the coarse search with the missing rows imputed (one EM step), exact fine search
        # G = G_full - Tb^T Tb: the missing rows gathered, their Gram matrix as one BLAS product
        Tb = _view(wf, dims[_wWTS], (n_bad, K))  # (the scratch slot: the tap weights are spent)
        for i in range(n_bad):
            j = bad[i]
            for k in range(K):
                Tb[i, k] = T[j, k]
        np.dot(Tb.T, Tb, A)
        for k in range(K):
            for l in range(K):
                G[k, l] = G_full[k, l] - A[k, l]
        tr = 0.0
        for k in range(K):
            tr += G[k, k]
        for k in range(K):
            for l in range(K):
                A[k, l] = G[k, l]
            A[k, k] += 1e-3 * tr / K * ridge_diag[k]
        if not _solve_spd(A, b, E):  # (not positive definite: LU)
            for k in range(K):
                for l in range(K):
                    A[k, l] = G[k, l]
                A[k, k] += 1e-3 * tr / K * ridge_diag[k]
            _solve_lu(A, b, E)
        for k in range(K):
            v1[k] = b[k]
        for i in range(n_bad):  # the missing rows, in order
            p = _dot(Tb[i], E, K)
            for k in range(K):
                v1[k] += Tb[i, k] * p
        best, f, a, s, _ = _screened_coarse(YdT32, YT, v1, G_full[0, 0], co[0], co[1], co[2], co[3], par[9], Wr3[0],
                                            scr[0], flo, _SCREEN_CAP, inv_floor, inv_q)
        if best == -2:
            best, f, a, s = _coarse_pre(YT, v1, G_full[0, 0], co[0], co[1], co[2], co[3], yb_all, flo)
        exact_coarse = False
        Gm = G
    else:
        # the valid rows gathered, their Gram matrix as one BLAS product (was a scalar triple loop: ~150 us)
        Tv = _view(wf, dims[_wWTS], (n_valid, K))  # (the taps' scratch is spent)
        i = 0
        for j in range(J):
            if out_w[j] > 0:
                for k in range(K):
                    Tv[i, k] = T[j, k]
                i += 1
        np.dot(Tv.T, Tv, G)
        # the grid search with this metric: a float32 screen, the survivors scored exactly
        best, f, a, s, _ = _screened_best(YdT32, zeroK, par[9], Ydirs, fine_nb[0], D, True, G, b, par[9], Gp32, Wr3,
                                          scr, flo, v2, _view(wf, dims[_wWTS], (_SCREEN_CAP, K)),
                                          _view(wf, dims[_wWTS] + _SCREEN_CAP * K, (_SCREEN_CAP, K)),
                                          _SCREEN_CAP)
        if best == -2:  # (the screen excluded too few) the exact search
            YG = _view(wf, dims[_wWTS], (D, K))  # (the tap weights are spent) Y G in one BLAS product
            np.dot(Ydirs, G, YG)
            best, f, a, s = _best_of_rows(Ydirs, YG, D, b, G[0, 0])
        Gm = G
    for k in range(K):
        v3[k] = Ydirs[best, k]  # ybest
    if not exact_coarse:  # re-score the coarse winner in the exact metric
        f, a, s = _score_exact(Ydirs, best, Gm, b, v2)
    if s > 0 or not exact_coarse:
        nb = fine_nb[best]
        cnt = fine_cnt[best]
        nf = -2
        if n_bad == 0 and NBP > 0:  # the float32 screen of y . b, the survivors scored exactly
            nf, fc, ac, scf, _ = _screened_best_full(blocks[best], Ydirs[best], dmax[best], Yfine, nb, cnt, fq[best],
                                                     Gm[0, 0], b, par[9], Wr3[0], scr, flo, _SCREEN_CAP, dims[_K0])
        if n_bad == 0 and nf == -2:
            nf, fc, ac, scf = -1, np.inf, 0.0, 0.0
            g00 = Gm[0, 0]
            b0 = b[0]
            for ii in range(cnt):
                m = nb[ii]
                yb = 0.0
                for k in range(K):
                    yb += Yfine[m, k] * b[k]
                fm, am, sm = _solve2(g00, fi[0, m], fi[1, m], b0, yb)
                if fm < fc:
                    nf, fc, ac, scf = m, fm, am, sm
        elif n_bad > 0:
            # a float32 screen of the candidates, the ones it cannot exclude scored exactly
            if NBP > 0:  # the candidates' float32 columns less the coarse direction's row, per coarse direction
                YTc = blocks[best]
                yref = Ydirs[best]
                dm = dmax[best]
            else:  # the candidates' float32 rows gathered
                Y32T = _view(cs, dims[_oYF32], (K, F))
                for k in range(K):
                    for ii in range(cnt):
                        YTg[k, ii] = Y32T[k, nb[ii]]
                YTc = YTg
                yref = zeroK
                dm = par[9]
            nf, fc, ac, scf, _ = _screened_best(YTc, yref, dm, Yfine, nb, cnt, False, Gm, b, par[9], Gp32, Wr3, scr,
                                                  flo, v2, _view(wf, dims[_wWTS], (_SCREEN_CAP, K)),
                                                  _view(wf, dims[_wWTS] + _SCREEN_CAP * K, (_SCREEN_CAP, K)),
                                                  _SCREEN_CAP, dims[_K0] if NBP > 0 else 0)
            if nf == -2:  # the exact search: the candidates' Y G in one matrix product (BLAS), the 2x2 solves
                Yc = _view(wf, dims[_wWTS], (cnt, K))  # (the tap weights are spent)
                GYc = _view(wf, dims[_wWTS] + cnt * K, (cnt, K))
                for ii in range(cnt):
                    for k in range(K):
                        Yc[ii, k] = Yfine[nb[ii], k]
                np.dot(Yc, Gm, GYc)
                ii, fc, ac, scf = _best_of_rows(Yc, GYc, cnt, b, Gm[0, 0])
                nf = nb[ii] if ii >= 0 else -1
        if fc < f:
            f, a, s = fc, ac, scf
            for k in range(K):
                v3[k] = Yfine[nf, k]
    ybest = v3
    for k in range(K):
        E[k] = s * ybest[k]
    E[0] += a
    rss = max(f + c0, 0.0)
    rms = np.sqrt(rss / max(float(n_valid), 1e-12))
    # colour: each channel's own amplitudes at the chosen direction
    for l in range(K):
        v2[l] = 0.0
    for k in range(K):
        yk = ybest[k]
        for l in range(K):
            v2[l] += Gm[l, k] * yk  # G y
    yGy1 = 0.0
    for k in range(K):
        yGy1 += ybest[k] * v2[k]
    g00 = Gm[0, 0]
    # the colour rows at the chosen direction only: Bc[0] = P[0, c], ybest . Bc = ybest . P[:, c]
    for ch in range(3):
        B4[ch + 1, 1] = _dot(ybest, B4[ch + 1], K)  # (B4[c + 1, 0] = P[0, c] stays)
    for ch in range(3):
        bc0 = B4[ch + 1, 0]
        if s > 0:
            _, ac, scc = _solve2(g00, v2[0], yGy1, bc0, B4[ch + 1, 1])
        else:
            ac, scc = max(bc0 / max(g00, 1e-300), 0.0), 0.0
        for k in range(K):
            out_sh[ch, k] = (scc * ybest[k] + (ac if k == 0 else 0.0)) * scale
    vx, vy, vz = E[3], E[1], E[2]
    nrm = np.sqrt(vx * vx + vy * vy + vz * vz)
    intensity = nrm / C1 * scale
    if n_bad == 0:
        info = lam_ref
    else:
        info = max(_sym3_min_eig(Gm[1:4, 1:4]), 0.0)
    frac = n_valid / J
    conf = frac * min(1.0, info / max(lam_ref, 1e-300)) ** 0.5 / (1.0 + (rms / (2 * noise_sigma)) ** 2)
    if not (nrm > 1e-12 and np.isfinite(nrm)):
        conf = 0.0
        dx, dy, dz = 0.0, 0.0, 0.0
    else:
        dx, dy, dz = vx / nrm, vy / nrm, vz / nrm
    conf = min(max(conf, 0.0), 1.0)
    for ch in range(3):
        for k in range(K):
            if not np.isfinite(out_sh[ch, k]):
                for c2 in range(3):
                    for k2 in range(K):
                        out_sh[c2, k2] = 0.0
                res[0] = STATUS_NUMERICAL
                return STATUS_NUMERICAL
    res[0] = STATUS_OK
    res[1] = dx
    res[2] = dy
    res[3] = dz
    res[4] = intensity
    res[5] = E[0] * scale
    res[6] = conf
    res[7] = rms
    return STATUS_OK


class FusedSingle:
    """The packed constants and the preallocated buffers of :func:`estimate_frame` for one estimator.

    Args:
        est: a :class:`~facelight_torch.light.estimator.LightEstimator` (solver ``single``, not robust).
        triangles: (J, 3) int landmark indices; barycentric: (J, 3) weights (the sample positions).
        radius_per_spread: footprint radius in units of the points' RMS spread (footprint x eye_per_spread).

    ``run(image, landmarks, keep)`` returns the status; the results are views into the work buffer
    (``sh`` (3, K), ``weights`` (J,), ``res`` (8,), ``points`` (J, 2)), overwritten by the next call.

    Example:
        >>> f = FusedSingle(model.estimator, model.positions.triangles, model.positions.barycentric, 0.06)
        >>> f.run(bgr_uint8, landmarks, None) in (0, 1, 2, 3, -1)
        True
    """

    def __init__(self, est, triangles: np.ndarray, barycentric: np.ndarray, radius_per_spread: float) -> None:
        J, K = est.J, est.K
        D, F, NB = len(est.dirs), len(est.fine_dirs), est.fine_nb.shape[1]
        nb = np.ascontiguousarray(est.fine_nb, np.int64)
        # the padded neighbour lists repeat their first entries: the search stops at the first repeat
        cnt = np.array([next((i for i in range(1, NB) if r[i] == r[0]), NB) for r in nb], np.int64)
        # the fine grid's rows in the order of their nearest coarse direction, so that a coarse direction's
        # candidates lie in a few contiguous runs (its cell and its neighbours') instead of one row per cache-line
        # group spread over the whole grid (a coarse direction's candidates span a fifth of it in the spiral's
        # order); the lists keep their order (the same candidates in the same order: the same result)
        owner = np.concatenate([np.argmax(est.fine_dirs[i:i + 4096] @ est.dirs.T, axis=1) for i in range(0, F, 4096)])
        perm = np.argsort(owner, kind="stable")  # new row -> fine direction
        inv = np.empty(F, np.int64)
        inv[perm] = np.arange(F)
        nb = inv[nb]
        s = est.settings
        # the largest SH row norm of a grid direction (sum_k Y_k^2 = K / (4 pi) for every direction; measured,
        # rounded up: the float32 screen's error bounds use it)
        ymax = max(np.sqrt((est.Yfine ** 2).sum(1)).max(), np.sqrt((est.Ydirs ** 2).sum(1)).max()) * (1 + 1e-9)
        par = np.array([s.saturation, s.black_level, s.min_valid_fraction, s.noise_sigma, est._lam_ref,
                        float(radius_per_spread), *LUMA, ymax], np.float64)
        assert len(par) == _PAR
        dims = np.zeros(_NDIMS, np.int64)
        dims[[_J, _K, _D, _F, _NB]] = J, K, D, F, NB
        dims[_KTOP] = J - int(0.98 * (J - 1))

        def pack(parts, dtype, base=0):
            out, off = [], 0
            for slot, a in parts:
                a = np.ascontiguousarray(a, dtype).reshape(-1)
                dims[slot] = base + off
                out.append(a)
                off += a.size
            return np.concatenate(out) if out else np.zeros(0, dtype)

        # the float32 screen's constants: the coarse grid's SH columns (K, D), and each coarse direction's fine
        # candidates as columns in list order (D, K, NBP: padded to a multiple of 16 by repeating the first), or,
        # when those blocks would be too big, the fine grid's columns (K, F) to gather them from
        NBP = -(-NB // 16) * 16
        Yf = est.Yfine[perm]
        if D * K * NBP * 4 <= _BLOCK_BYTES:
            pad = np.concatenate([nb, np.repeat(nb[:, :1], NBP - NB, 1)], 1)
            # cs = [the coarse columns (K, D), the blocks (D, K, NBP)], filled in chunks of coarse directions (no
            # block-sized float64 temporaries)
            dims[_oYF32], dims[_oYD32], dims[_oFB] = 0, 0, K * D
            self.cs = np.empty(K * D + D * K * NBP, np.float32)
            self.cs[:K * D] = est.Ydirs.T.reshape(-1)
            blocks = self.cs[K * D:].reshape(D, K, NBP)
            dmax = np.empty(D)
            k0 = 1
            for c0 in range(0, D, 32):
                c1 = min(D, c0 + 32)
                dY = (Yf[pad[c0:c1]] - est.Ydirs[c0:c1, None, :]).astype(np.float32)  # (c, NBP, K) less the row
                blocks[c0:c1] = dY.transpose(0, 2, 1)
                # the largest column norm of each block (of the float32 values, in float64, rounded up)
                dmax[c0:c1] = np.sqrt((dY.astype(np.float64) ** 2).sum(2)).max(1) * (1 + 1e-9)
                k0 = k0 if not dY[:, :, 0].any() else 0
            dims[_K0] = k0  # row 0 (Y_00, the same for every direction) is zero
            fq = np.stack([est._YG0_fine, est._yGy_fine])[:, perm][:, pad].transpose(1, 0, 2)  # (D, 2, NBP)
        else:
            NBP = 0
            dmax = np.zeros(D)
            fq = np.zeros(0)
            self.cs = pack([(_oYF32, Yf.T), (_oYD32, est.Ydirs.T), (_oFB, np.zeros(0))], np.float32)
        dims[_NBP] = NBP
        # the coarse screen's 1 / det of each direction in the all-valid metric (as _pair_floor computes it)
        det = est._G_full[0, 0] * est._yGy_full - est._YG0_full * est._YG0_full
        inv_floor = np.where(det > 0.0, 1.0 / np.where(det > 0.0, det, 1.0), -1.0)
        inv_q = np.where(det > 0.0, 1.0 / np.where(det > 0.0, est._yGy_full, 1.0), 1.0)  # (q > 0 where det > 0)
        self.cf = pack([(_oT, est.T), (_oTt, est._Tt), (_oSP, est.sqrt_p), (_oG, est._G_full), (_oY, est.Ydirs),
                        (_oYT, est.Ydirs.T), (_oCO, np.stack([est._YG0_full, est._yGy_full, est._inv_det_full,
                                                               est._inv_yy_full])),
                        (_oYF, est.Yfine[perm]), (_oFI, np.stack([est._YG0_fine, est._yGy_fine])[:, perm]),
                        (_oRD, est.ridge_diag), (_oBA, barycentric), (_oPA, par), (_oDM, dmax),
                        (_oZ, np.zeros(K)), (_oFQ, fq), (_oIF, np.concatenate([inv_floor, inv_q]))], np.float64)
        ci = pack([(_oTRI, triangles), (_oNB, nb), (_oCNT, cnt)], np.int64, _NDIMS)  # (after dims, below)
        # the tap weights' slot is reused once they are spent: the missing rows (n_bad K), the coarse Y G (D K),
        # the fine candidates' Y and G Y (2 NB K); so it holds the largest of these, not only the 20 J tap weights
        scratch = max(20 * J, J * K, D * K, 2 * NB * K, 2 * _SCREEN_CAP * K)
        sizes = [(_wSH, 3 * K), (_wW, J), (_wRES, 8), (_wPTS, 2 * J), (_wLUM, J), (_wLV, J), (_wL0, J),
                 (_wI, 3 * J), (_wB4, 4 * K), (_wG, K * K), (_wA, K * K), (_wE, K), (_wYB, D),
                 (_wV1, K), (_wV2, K), (_wV3, K), (_wACC, 3 * J), (_wFLO, max(D, NB)), (_wWTS, scratch)]
        nwf = pack([(slot, np.zeros(n)) for slot, n in sizes], np.float64).size
        # the taps' words; once spent, the missing positions' list and the float32 screen's scratch
        nwq = max(34 * J, J + K * K + 3 * K + 6 * max(NB, D) + K * NB)
        # one constants buffer (float64 units, each part from a 64-byte boundary): ci (int64), cf, cs; one work
        # buffer: wf, wq (uint32)
        up = lambda n: -(-n // 8) * 8  # noqa: E731
        dims[_bCF] = up(_NDIMS + ci.size)
        dims[_bCS] = dims[_bCF] + up(self.cf.size)
        dims[_bWQ] = up(nwf)
        cb = np.zeros(dims[_bCS] + up(-(-self.cs.size // 2)), np.float64)
        cb[:_NDIMS + ci.size].view(np.int64)[:] = np.concatenate([dims, ci])
        cb[dims[_bCF]:dims[_bCF] + self.cf.size] = self.cf
        cb[dims[_bCS]:].view(np.float32)[:self.cs.size] = self.cs
        self.cb = cb
        self.wb = np.zeros(dims[_bWQ] + -(-nwq // 2), np.float64)
        # the parts as views (the sizes and offsets, then the int64 constants; the work arrays)
        self.ci = cb[:_NDIMS + ci.size].view(np.int64)
        self.cf = cb[dims[_bCF]:dims[_bCF] + self.cf.size]
        self.cs = cb[dims[_bCS]:].view(np.float32)[:self.cs.size]
        self.dims = dims = self.ci[:_NDIMS]
        self.wf = self.wb[:nwf]
        self.wq = self.wb[dims[_bWQ]:].view(np.uint32)[:nwq]
        self.no_keep = np.ones(J, np.bool_)
        self.est = est
        self.frame_key = None  # (image shape, landmarks shape, landmarks dtype) of the last accepted frame
        self.J, self.K = J, K
        wf = self.wf
        self.sh = wf[dims[_wSH]:dims[_wSH] + 3 * K].reshape(3, K)
        self.weights = wf[dims[_wW]:dims[_wW] + J]
        self.res = wf[dims[_wRES]:dims[_wRES] + 8]
        self.points = wf[dims[_wPTS]:dims[_wPTS] + 2 * J].reshape(J, 2)
        assert dims[_wW] == dims[_wSH] + 3 * K and dims[_wRES] == dims[_wW] + J
        self._out = wf[dims[_wSH]:dims[_wRES] + 8]
        # (the Estimate's parts of a copy of _out)
        self._s_sh, self._s_w, self._s_dir = slice(0, 3 * K), slice(3 * K, 3 * K + J), slice(3 * K + J + 1, 3 * K + J + 4)
        self._shape_sh = (3, K)
        self.settings = est.settings
        self.image_shape = self.lm_shape = self.lm_dtype = None  # (the frame key's parts)

    def estimate(self, status: int, prior=None):
        """The :class:`~facelight_torch.light.core.Estimate` of the last :meth:`run` (its arrays copied: ``sh``,
        ``weights`` and ``direction`` are views into one copy of the results); with ``prior`` (3,) (the model's
        ``directionless_direction``) applied as :func:`~facelight_torch.light.core.with_directionless_prior`
        does."""
        if status == STATUS_OK:
            c = self._out.copy()  # sh (3 K), weights (J), res (8): adjacent in the work buffer
            r = self.res.tolist()
            e = Estimate(c[self._s_sh].reshape(self._shape_sh), c[self._s_dir], r[4], r[5], r[6], True, "", "single",
                         r[7], c[self._s_w])
            if prior is not None and ambient_share(r[5], r[4]) >= DIRECTIONLESS_SHARE:
                return with_directionless_prior(e, prior)
            return e
        if status == _NO_FACE_CODE:
            return Estimate.unusable(3, self.K, NO_FACE)
        reason = STATUS.get(status, STATUS[STATUS_NUMERICAL])
        if status == STATUS_TOO_FEW:
            reason += f" ({int(self.weights.sum())} of {self.J})"
        return Estimate.unusable(3, self.K, reason)

    def run_estimate(self, image: np.ndarray, landmarks: np.ndarray, keep: np.ndarray | None = None):
        """:meth:`estimate` of :meth:`run` ``(image, landmarks, keep)`` with the estimator's directionless prior,
        for a frame whose checks the caller has made (``FaceLightModel.estimate_image``'s per-frame short cut)."""
        return self.estimate(estimate_frame(image, landmarks, self.no_keep if keep is None else keep, self.cb, self.wb),
                             self.settings.directionless_direction)

    def run(self, image: np.ndarray, landmarks: np.ndarray, keep: np.ndarray | None) -> int:
        """One frame: (H, W, 3) uint8 C-contiguous BGR (H, W >= 2), (468, >=2) float32/float64 landmarks,
        optional (J,) bool positions to use. Returns the status (-1: non-finite landmarks)."""
        return int(estimate_frame(image, landmarks, self.no_keep if keep is None else keep, self.cb, self.wb))
