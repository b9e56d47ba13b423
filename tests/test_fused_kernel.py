"""The fused per-frame kernel (light/kernels.py ``estimate_frame``, used by ``FaceLightModel.estimate_image`` for
BGR frames) against the two-call compiled path it replaces (``sample_landmarks`` then ``estimate_single``) and
against the torch estimator (an independent implementation of sampling and solve).

The two-call path is the semantics: the same status and reason, the same per-position weights, ``sh`` within
2e-7 relative (the kernel sums the samples' bilinear taps in float32, the two-call path in float64: measured at
most 4e-8 on these cases and 4.7e-8 on 420 real-frame cases of the demo recording and the studio clip), on
inputs that reach every branch (all valid, a few missing (the imputed coarse search), many missing (the recomputed metric), too few,
black, saturated, no face, a visibility mask).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from facelight_torch.light.model import FaceLightModel, default_model_path
from facelight_torch.paths import DATA_DIR

# one pass: the kernel against the two-call path (the landmark pull's second pass: tests/test_landmark_pull.py)
MODEL = FaceLightModel.load(default_model_path()).with_settings(landmark_pull=False)


def _two_call(model, img, lm, visible=None):
    """The previous per-frame path: compiled sampling, then the compiled solve."""
    if lm is None or not np.isfinite(np.asarray(lm)[:, :2]).all():
        from facelight_torch.light.core import NO_FACE, Estimate

        return Estimate.unusable(3, model.T.shape[1], NO_FACE)
    v = model._sample_fast(img, lm)[:, ::-1]
    if visible is not None:
        v = np.array(v, np.float32)
        v[~visible] = np.nan
    return model.estimator.estimate(v)


def _face(H=480, W=640, width=220.0, shift=(0.0, 0.0)):
    """The FaceMesh template's landmarks as a frontal face of ``width`` px in an H x W frame (468, 2) px."""
    lm = np.load(DATA_DIR / "facemesh_template.npz")["points"][:, :2].astype(np.float64)
    lm[:, 1] *= -1  # y up -> rows down
    lm = (lm - lm.mean(0)) / np.ptp(lm[:, 0]) * width + [W / 2 + shift[0], H / 2 + shift[1]]
    return lm


def _shaded(H=480, W=640, seed=0, gain=1.0):
    """A smooth lit-from-one-side BGR frame with noise (uint8)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    g = 60 + 150 * (0.5 + 0.5 * np.cos(xx / W * rng.uniform(1, 4) + rng.uniform(0, 6)))
    g = g * (0.7 + 0.3 * np.sin(yy / H * 3))
    img = g[..., None] * rng.uniform(0.6, 1.0, 3) * gain + rng.normal(0, 3, (H, W, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def _cases():
    rng = np.random.default_rng(4)
    lm = _face()
    yield "plain", _shaded(seed=1), lm, None
    yield "visibility mask", _shaded(seed=2), lm, rng.random(MODEL.num_points) > 0.3
    img = _shaded(seed=3)
    img[225:240, 300:330] = 255  # a clipped highlight: a few positions missing (imputed coarse search)
    yield "few saturated", img, lm, None
    img = _shaded(seed=4)
    img[:240] = 255  # the upper half clipped: many missing (recomputed metric)
    yield "many saturated", img, lm, None
    yield "partly outside", _shaded(seed=5), _face(shift=(0, 205)), None
    yield "mostly outside", _shaded(seed=6), _face(shift=(330, 120)), None
    yield "black", np.full((480, 640, 3), 3, np.uint8), lm, None
    yield "white", np.full((480, 640, 3), 255, np.uint8), lm, None
    bad = lm.copy()
    bad[10, 0] = np.nan
    yield "non-finite landmark", _shaded(seed=7), bad, None
    yield "float32 landmarks, small frame", _shaded(200, 180, seed=8), _face(200, 180, 90).astype(np.float32), None
    yield "dim", _shaded(seed=9, gain=0.15), lm, None
    yield "tiny face", _shaded(seed=10), _face(width=40), None


@pytest.mark.parametrize("name,img,lm,vis", list(_cases()), ids=[c[0] for c in _cases()])
def test_fused_matches_the_two_call_path(name, img, lm, vis):
    assert MODEL._fused_for(MODEL.estimator, img, lm) is not None  # the fused path applies to these frames
    a = MODEL.estimate_image(img, lm, vis)
    b = _two_call(MODEL, img, lm, vis)
    assert (a.usable, a.reason) == (b.usable, b.reason), name
    if b.usable:
        assert np.abs(a.sh - b.sh).max() <= 2e-7 * np.abs(b.sh).max(), name
        np.testing.assert_allclose(a.direction, b.direction, atol=1e-7)
        assert np.array_equal(a.weights, b.weights), name
        assert a.confidence == pytest.approx(b.confidence, abs=1e-7)
        assert a.rms == pytest.approx(b.rms, rel=1e-6)
        assert a.intensity == pytest.approx(b.intensity, rel=1e-6)
        assert a.ambient == pytest.approx(b.ambient, rel=1e-6)


def test_fused_returns_own_arrays_and_checks_visible():
    img, lm = _shaded(seed=1), _face()
    a = MODEL.estimate_image(img, lm)
    sh = a.sh.copy()
    MODEL.estimate_image(_shaded(seed=2), lm)  # the next call reuses the buffers, not the returned arrays
    assert np.array_equal(a.sh, sh)
    with pytest.raises(ValueError, match="visible"):
        MODEL.estimate_image(img, lm, np.ones(3, bool))


def test_frames_after_an_accepted_one_are_still_checked():
    """The per-frame check is short once a frame of the same shapes was accepted (``FusedSingle.frame_key``):
    frames that differ only in what the short check skips still take the path the full check gives them."""
    m = FaceLightModel.load(default_model_path())
    img, lm = _shaded(seed=11), _face()
    first = m.estimate_image(img, lm)
    assert m._fused.frame_key is not None and first.usable
    for name, im, l in [("Fortran-order image", np.asfortranarray(img), lm),
                        ("non-contiguous image", np.ascontiguousarray(img[:, ::-1])[:, ::-1], lm),
                        ("no landmarks", img, None),
                        ("non-finite landmark", img, np.where(np.arange(468)[:, None] == 3, np.nan, lm)),
                        ("float32 landmarks", img, lm.astype(np.float32)),
                        ("three columns", img, np.c_[lm, np.zeros(468)])]:
        a, b = m.estimate_image(im, l), _two_call(m, np.ascontiguousarray(im), l)
        assert (a.usable, a.reason) == (b.usable, b.reason), name
        if b.usable:
            assert np.abs(a.sh - b.sh).max() <= 1e-6 * np.abs(b.sh).max(), name
    assert np.array_equal(m.estimate_image(img, lm).sh, first.sh)


def test_estimator_follows_the_settings():
    """``FaceLightModel.estimator`` is rebuilt when the settings are replaced by different ones, kept when they
    are the same object or equal."""
    import dataclasses

    m = FaceLightModel.load(default_model_path())
    e = m.estimator
    assert m.estimator is e
    m.settings = dataclasses.replace(m.settings)  # equal, another object
    assert m.estimator is e
    m.settings = dataclasses.replace(m.settings, black_level=m.settings.black_level + 0.01)
    assert m.estimator is not e and m.estimator.settings.black_level == m.settings.black_level


def test_fused_matches_torch_on_demo_frames():
    """Against the torch estimator (float64 solve, its own float32 sampling) on the bundled recording."""
    av = pytest.importorskip("av")
    from facelight_torch.face.tracking import HeadTracker
    from facelight_torch.light.torch_estimator import TorchLightEstimator
    from facelight_torch.synth.recording import demo_video_path

    ref = TorchLightEstimator.from_model(MODEL, torch.float64).eval()
    tracker = HeadTracker()
    n = 0
    try:
        with av.open(str(demo_video_path(None))) as c:
            for i, fr in enumerate(c.decode(video=0)):
                if i >= 24:
                    break
                img = fr.to_ndarray(format="bgr24")
                res = tracker.update(img)
                if res.landmarks is None:
                    continue
                a = MODEL.estimate_image(img, res.landmarks)
                with torch.inference_mode():
                    t = ref(torch.from_numpy(img), torch.from_numpy(MODEL.points(res.landmarks).astype(np.float32)))
                assert a.usable == (int(t["status"][0]) == 0), i
                b = _two_call(MODEL, img, res.landmarks)  # the compiled two-call path (float64 tap sums)
                assert (a.usable, a.reason) == (b.usable, b.reason) and np.array_equal(a.weights, b.weights), i
                if a.usable:
                    assert np.abs(a.sh - b.sh).max() <= 2e-7 * np.abs(b.sh).max(), i
                    want = t["sh"].numpy()
                    assert np.abs(a.sh - want).max() <= 1e-4 * np.abs(want).max(), i
                    n += 1
    finally:
        tracker.close()
    assert n >= 10


def test_fused_path_reports_the_directionless_prior_like_the_solver():
    """A flat-lit face (nearly all ambient): the one-call path reports the model's directionless direction, as
    the solver does (``LightEstimator.estimate``), and keeps the fitted ``sh``."""
    prior = MODEL.settings.directionless_direction
    if prior is None:
        pytest.skip("the bundled model has no directionless_direction")
    rng = np.random.default_rng(7)
    img = np.clip(140 + rng.normal(0, 2, (480, 640, 3)), 0, 255).astype(np.uint8)
    lm = _face()
    fused = MODEL.estimate_image(img, lm)
    ref = _two_call(MODEL, img, lm)
    assert fused.usable and ref.usable and not fused.has_direction
    p = np.asarray(prior, np.float64)
    np.testing.assert_allclose(fused.direction, p / np.linalg.norm(p), atol=1e-9)
    np.testing.assert_allclose(fused.direction, ref.direction, atol=1e-9)
    np.testing.assert_allclose(fused.sh, ref.sh, rtol=1e-6, atol=1e-9)


def test_sym3_min_eig_matches_lapack():
    """The fused kernel's confidence uses the smallest eigenvalue of a symmetric 3x3 block (Jacobi rotations):
    against LAPACK's ``eigvalsh`` on random SPD matrices over six decades and on diagonal ones."""
    from facelight_torch.light.kernels import _sym3_min_eig

    rng = np.random.default_rng(0)
    for i in range(500):
        B = rng.normal(size=(3, 3)) * 10.0 ** rng.uniform(-3, 3)
        A = np.diag(rng.uniform(0, 1, 3)) if i % 7 == 0 else B @ B.T
        ev = np.linalg.eigvalsh(A)
        assert abs(_sym3_min_eig(A) - ev[0]) <= 1e-12 * abs(ev).max()


def test_fused_black_test_against_numpy_sort():
    """The fused kernel decides "too dark" by counting the positions that reach the black level: against numpy's
    own sort (``np.sort(lum)[int(0.98 (J - 1))] < black_level``, the estimator's definition) of the sampler's
    luminances, for frames dimmed so that the 98th percentile falls on both sides of the black level (the usable
    ones also against the two-call path)."""
    from facelight_torch.light.core import LUMA, STATUS, STATUS_TOO_DARK

    s = MODEL.estimator.settings
    lm = _face()
    base = _shaded(seed=11)
    J = MODEL.num_points
    k98 = int(0.98 * (J - 1))

    def lum_of(img):
        v = np.asarray(MODEL._sample_fast(img, lm), np.float64)[:, ::-1]  # RGB
        return v @ np.asarray(LUMA, np.float64), v

    p98 = np.sort(np.nan_to_num(lum_of(base)[0], nan=0.0))[k98]
    outcomes = set()
    for g in s.black_level / p98 * np.array([0.8, 0.95, 0.99, 1.0, 1.01, 1.05, 1.3, 3.0]):
        img = np.clip(np.round(base * g), 0, 255).astype(np.uint8)
        lum, v = lum_of(img)
        valid = np.isfinite(lum) & (v < s.saturation).all(1) & (v > -0.01).all(1)
        dark = np.sort(np.nan_to_num(lum, nan=0.0))[k98] < s.black_level
        e = MODEL.estimate_image(img, lm)
        assert (e.reason == STATUS[STATUS_TOO_DARK]) == dark, g
        outcomes.add(dark)
        if not dark:
            assert e.usable
            ref = _two_call(MODEL, img, lm)
            np.testing.assert_allclose(e.sh, ref.sh, rtol=1e-6, atol=1e-9 * np.median(lum[valid]))
    assert outcomes == {True, False}  # the sweep crossed the black level


@pytest.mark.parametrize("J", [60, 200])
def test_fused_small_model_with_many_missing_positions(J):
    """A model with few positions (J * 20 < directions * K) on frames with a few and with many positions missing:
    the kernel reuses its tap-weight scratch for the coarse search's Y G (D x K) and must size it for that
    (it raised numba's "total size of new array must be unchanged" in ``facelight bench`` at J < 640);
    the result equals the two-call path."""
    idx = np.linspace(0, MODEL.num_points - 1, J).astype(int)
    small = FaceLightModel(MODEL.positions.subset(idx), MODEL.T[idx], MODEL.settings, MODEL.gamma, MODEL.footprint,
                           dict(MODEL.meta), None if MODEL.position_weights is None else MODEL.position_weights[idx],
                           MODEL.eye_per_spread)
    lm = _face()
    rng = np.random.default_rng(J)
    for frac in (0.1, 0.5):
        img = _shaded(seed=5)
        vis = rng.random(J) > frac
        assert small._fused_for(small.estimator, img, lm) is not None
        a = small.estimate_image(img, lm, vis)
        b = _two_call(small, img, lm, vis)
        assert (a.usable, a.reason) == (b.usable, b.reason)
        if b.usable:
            assert np.abs(a.sh - b.sh).max() <= 1e-6 * np.abs(b.sh).max()
            assert np.array_equal(a.weights, b.weights)


def test_first_min_against_numpy():
    """The screens' first minimum (``_first_min``: four interleaved chains) against numpy: the first index of the
    smallest value below +inf (NaN ignored), -1 when there is none; ties (the first one wins), -inf, NaN, +inf and
    every length 0 .. 40 (the chains' tail)."""
    from facelight_torch.light.kernels import _first_min

    rng = np.random.default_rng(3)
    for t in range(3000):
        n = t % 41
        a = rng.integers(0, 4 if t % 3 else 40, n).astype(np.float64)  # many ties
        for v in (np.nan, np.inf, -np.inf):
            a[rng.random(n) < (0.3 if v != -np.inf else 0.03)] = v
        b = np.where(np.isnan(a), np.inf, a)
        ref = int(np.argmin(b)) if n and b.min() < np.inf else -1
        assert _first_min(a, n) == ref, (a, ref)


def test_division_by_the_reciprocal_is_correctly_rounded():
    """The right-hand sides' weights ``sqrt_p / scale`` are computed as ``_div_rn`` (a product by the reciprocal and
    one FMA correction): against numpy's division, bit for bit, on random operands over many binades and on
    adversarial ones (mantissas next to 1 and to 2, where the reciprocal's rounding is largest)."""
    from numba import njit

    from facelight_torch.light.kernels import _div_rn

    @njit(cache=False)
    def div_all(a, b, out):
        for i in range(a.shape[0]):
            out[i] = _div_rn(a[i], b[i], 1.0 / b[i])

    rng = np.random.default_rng(5)
    n = 200_000
    near1 = 1 + rng.integers(0, 2 ** 20, n) * 2.0 ** -52
    near2 = 2 - rng.integers(1, 2 ** 20, n) * 2.0 ** -52
    bits = lambda e: ((np.uint64(e) << np.uint64(52)) | rng.integers(0, 2 ** 52, n, dtype=np.uint64)).view(np.float64)  # noqa: E731
    cases = [(rng.random(n) * 2.0 ** rng.integers(-6, 6, n), rng.random(n) * 2.0 ** rng.integers(-13, 4, n) + 1e-4),
             (near1, near2), (near2, near1), (near2 * 0.75, near1), (bits(1023), bits(1018)), (bits(1020), bits(1023))]
    for a, b in cases:
        out = np.empty(n)
        div_all(a, b, out)
        np.testing.assert_array_equal(out.view(np.uint64), (a / b).view(np.uint64))
