"""The per-frame short cut of ``FaceLightModel.estimate_image`` (the frame checks made once per frame layout and
model state) and the fused kernel's building blocks of issue 12 round h21c (in-place views, the gathered pixel
words, the flat landmark test), each against an independent reference (numpy, a fresh model's full path)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from numba import njit

from facelight_torch.light import kernels as KK
from facelight_torch.light.core import Y00, ambient_share
from facelight_torch.light.model import FaceLightModel, default_model_path
from test_fused_kernel import _face, _shaded  # (tests/ is on the path: pytest prepends it)


def _fields(e):
    return (e.sh, e.direction, e.weights, e.intensity, e.ambient, e.confidence, e.usable, e.reason, e.model, e.rms,
            e.single)


def _same(a, b):
    fa, fb = _fields(a), _fields(b)
    for x, y in zip(fa, fb):
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert x is not None and y is not None and x.dtype == y.dtype and np.array_equal(x, y, equal_nan=True)
        else:
            assert type(x) is type(y) and (x == y or (x != x and y != y)), (x, y)


def test_short_cut_gives_the_full_paths_estimate():
    """Every field of the short cut's Estimate (second and later frames of a layout) equals a fresh model's first
    (full-path) estimate, bit for bit; the returned arrays are the caller's own."""
    m = FaceLightModel.load(default_model_path()).one_pass()
    lm = _face()
    first = m.estimate_image(_shaded(seed=5), lm)
    sh = first.sh.copy()
    assert m._fast is not None
    for seed in (6, 7, 8):
        img = _shaded(seed=seed, gain=0.8 + 0.1 * seed % 3)
        fresh = FaceLightModel.load(default_model_path()).one_pass()
        want = fresh.estimate_image(img, lm)
        got = m.estimate_image(img, lm)
        _same(got, want)
    assert first.usable and np.array_equal(first.sh, sh)  # later frames did not write into an earlier result


def test_short_cut_is_cleared_by_assignments():
    """Replacing the settings (or any attribute) makes the next frame take the full path with the new state."""
    m = FaceLightModel.load(default_model_path()).one_pass()
    img, lm = _shaded(seed=9), _face()
    m.estimate_image(img, lm)
    assert m._fast is not None
    m.settings = dataclasses.replace(m.settings, black_level=0.9)  # every frame is now too dark
    assert m._fast is None
    e = m.estimate_image(img, lm)
    want = FaceLightModel.load(default_model_path()).one_pass().with_settings(black_level=0.9).estimate_image(img, lm)
    assert not e.usable and (e.usable, e.reason) == (want.usable, want.reason)
    m.gamma = 2.2  # the fused path does not apply: the two-call path, no short cut
    m.estimate_image(img, lm)
    assert m._fast is None


def test_short_cut_with_other_frames():
    """A visibility mask (bool array: the short cut; a list: the full path), other landmark dtypes and
    non-contiguous images give the full path's results; a wrong mask is still an error."""
    m = FaceLightModel.load(default_model_path()).one_pass()
    img, lm = _shaded(seed=10), _face()
    m.estimate_image(img, lm)
    keep = np.random.default_rng(0).random(m.num_points) > 0.2
    fresh = FaceLightModel.load(default_model_path()).one_pass()
    want = fresh.estimate_image(img, lm, keep)
    _same(m.estimate_image(img, lm, keep), want)
    _same(m.estimate_image(img, lm, list(keep)), want)
    with pytest.raises(ValueError, match="visible"):
        m.estimate_image(img, lm, keep[:10])
    _same(m.estimate_image(img, lm.astype(np.float32)), fresh.estimate_image(img, lm.astype(np.float32)))
    f_img = np.asfortranarray(img)
    _same(m.estimate_image(f_img, lm), fresh.estimate_image(f_img, lm))


@njit
def _views(a, o, n0, n1):
    return KK._view(a, o, (n0, n1)), KK._view(a, o, (n0 * n1,)), KK._view(a, o + 1, (2, n0, n1 // 2))


def test_view_is_a_reshaped_slice():
    a = np.arange(200.0)
    v2, v1, v3 = _views(a, 7, 6, 10)
    np.testing.assert_array_equal(v2, a[7:67].reshape(6, 10))
    np.testing.assert_array_equal(v1, a[7:67])
    np.testing.assert_array_equal(v3, a[8:68].reshape(2, 6, 5))
    v2[0, 0] = -1.0  # a view: writes reach the array
    assert a[7] == -1.0 and v2.flags.c_contiguous


@njit
def _words(flat, wq, n, d):
    j = 0
    while j + 8 <= n:
        KK._tap_words8(flat, wq, j, n + j, 2 * n + j, d)
        j += 8


def test_tap_words8_against_numpy_bytes():
    """The three words of each tap from the image bytes at p .. p + 5 (top) and p + d + 2 .. p + d + 7 (bottom)."""
    rng = np.random.default_rng(1)
    flat = rng.integers(0, 256, 5000, dtype=np.uint8)
    n, d = 64, 3 * 40 - 2
    p = rng.integers(0, 5000 - d - 8, n).astype(np.uint32)
    wq = np.zeros(3 * n, np.uint32)
    wq[:n] = p
    _words(flat, wq, n, d)
    top = np.stack([flat[p + i] for i in range(6)], 1).astype(np.uint32)
    bot = np.stack([flat[p + d + 2 + i] for i in range(6)], 1).astype(np.uint32)
    word = lambda b: b[:, 0] | b[:, 1] << 8 | b[:, 2] << 16 | b[:, 3] << 24  # noqa: E731
    np.testing.assert_array_equal(wq[:n], word(top[:, 0:4]))
    np.testing.assert_array_equal(wq[n:2 * n], word(np.c_[top[:, 4:6], bot[:, 0:2]]))
    np.testing.assert_array_equal(wq[2 * n:], word(bot[:, 2:6]))


@njit
def _finite(lm):
    return KK._finite_xy(lm)


def test_finite_xy_against_numpy():
    lm = _face()
    for arr in (lm, lm.astype(np.float32), np.c_[lm, np.zeros(468)], np.asfortranarray(lm)):
        assert _finite(arr)
        for bad in (np.nan, np.inf, -np.inf):
            a = arr.copy(order="K")
            a[200, 1] = bad
            assert not _finite(a) and not np.isfinite(a[:, :2]).all()
    c = np.c_[lm, np.full(468, np.nan)]  # a third column is not tested
    assert _finite(c)


def test_ambient_share_is_the_clipped_formula():
    for amb, s in [(1.0, 0.0), (Y00 * 2.0, 2.0), (1.0, 1e9), (1.0, -5.0), (0.0, 1.0), (0.0, 0.0), (-1.0, 1.0),
                   (np.inf, 1.0), (1.0, np.nan), (np.float64(0.3), np.float64(0.2))]:
        want = (0.0 if s > 0 else 1.0) if not amb > 0 else float(min(max(1.0 - Y00 * s / amb, 0.0), 1.0))
        got = ambient_share(amb, s)
        assert type(got) is float and (got == want or (math.isnan(got) and math.isnan(want)))
