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
from numba import njit

from facelight_torch.camera import PIXEL_CENTRE
from facelight_torch.light.core import C1, STATUS_NUMERICAL, STATUS_OK, STATUS_TOO_DARK, STATUS_TOO_FEW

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
        yb = yb_all[n]
        g0y = YG0[n]
        a = (yGy[n] * b0 - g0y * yb) * inv_det[n]
        s = (g00 * yb - g0y * b0) * inv_det[n]
        if a >= 0 and s >= 0:
            f = -(a * b0 + s * yb)
        else:
            s_only = max(yb, 0.0) * inv_yy[n]
            f_s = -s_only * yb
            if f_s <= f_a:
                f, a, s = f_s, 0.0, s_only
            else:
                f, a, s = f_a, a_only, 0.0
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
    return sample_u8(img, lut, pts[:, 0], pts[:, 1], radius_per_spread * spread, out)
