"""The fast "single" solvers against the brute-force numpy reference (facelight_torch.light.reference).

The reference tries every direction of a sphere with the exact non-negative two-amplitude fit, from the rows
themselves. Given the union of the fast paths' own coarse and fine grids, the fast result must be the reference's
(the coarse-to-fine shortcut finds the global optimum of its candidate set); given an independent dense sphere,
the fast direction must lie within the grid resolution of the optimum. Checked for the compiled (numba) path,
the exported torch graph (float64) and the ONNX file, on random and adversarial inputs.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from facelight_torch.light.core import LUMA, angle_deg
from facelight_torch.light.estimator import LightEstimator
from facelight_torch.light.reference import nonneg_pair, reference_single
from facelight_torch.light.sh import clamped_cosine_bands, fibonacci_sphere, sh_basis_np
from facelight_torch.light.torch_estimator import TorchLightEstimator


def lambert_T(J=200, L=4, seed=0):
    """Lambertian RTFs (irradiance transfer A_l Y_lm(n)) of points with normals over the front of a head."""
    rng = np.random.default_rng(seed)
    n = fibonacci_sphere(3 * J, torch.float64).numpy()
    n = n[n[:, 2] > 0.1][:J]
    A = clamped_cosine_bands(L).numpy()
    band = np.array([l for l in range(L + 1) for _ in range(2 * l + 1)])
    return sh_basis_np(n, L) * A[band] * rng.uniform(0.2, 0.4, (len(n), 1))


def light(d, L=4, s=1.0, ambient=0.3):
    d = np.asarray(d, float) / np.linalg.norm(d)
    e = s * sh_basis_np(d, L)
    e[0] += ambient
    return e


def random_cases(T, n=12, seed=3):
    """Random single lights with colour, sensor noise, few (downdated path) or many (recomputed path) missing."""
    rng = np.random.default_rng(seed)
    J = len(T)
    for i in range(n):
        e = light(rng.normal(size=3) + [0, 0, 1.2], s=rng.uniform(0.2, 2), ambient=rng.uniform(0, 0.5))
        I = (T @ e)[:, None] * rng.uniform(0.3, 1.0, 3)[None] + rng.normal(0, 0.01, (J, 3))
        if i % 3 == 1:
            I[rng.random(J) < 0.05] = np.nan
        if i % 3 == 2:
            I[rng.random(J) < 0.4] = np.nan
        yield f"random{i}", I, None


def adversarial_cases(T):
    """Inputs chosen to break a shortcut: near-ties, lights behind, flat light, path boundaries, bad values."""
    rng = np.random.default_rng(7)
    J = len(T)
    two = T @ (light([1, 0.2, 1]) + light([-1, 0.2, 1], ambient=0.0))  # two equal lights: a near-tie
    yield "two equal lights", np.repeat(two[:, None], 3, 1), None
    yield "light from behind", T @ light([0.1, 0.3, -1], ambient=0.4), None
    yield "grazing light", T @ light([1, 0, 0.02], s=1.5, ambient=0.05), None
    yield "ambient only", np.full(J, 0.4), None
    yield "light from below, no ambient", T @ light([0, -1, 0.3], s=2.0, ambient=0.0), None
    yield "pure noise", rng.uniform(0.1, 0.9, (J, 3)), None
    base = T @ light([0.4, 0.5, 0.8])
    for n_bad in (J // 8, J // 8 + 1):  # either side of the downdate / recompute switch
        I = base.copy()
        I[rng.choice(J, n_bad, replace=False)] = np.nan
        yield f"{n_bad} missing", I, None
    I = np.repeat(base[:, None], 3, 1)
    I[: J // 2, 0] = 1.0  # half the red channel clipped
    yield "clipped red", I, None
    I = base.copy()
    I[::5] = -0.5  # negative values (bad decoding) are missing
    yield "negative values", I, None
    mask = np.ones(J, bool)
    mask[T[:, 3] > 0] = False  # one side of the face masked out
    yield "half the face masked", base, mask
    yield "dim face (median fallback)", base * 1e-3 + np.where(np.arange(J) % 40 == 0, 0.2, 0.0), None
    yield "black face", np.full(J, 0.01), None
    I = np.full(J, np.nan)
    I[: J // 5] = 0.5
    yield "too few valid", I, None
    yield "one saturated channel everywhere", np.stack([np.full(J, 0.99), base, base], 1), None


#: adversarial frames where far-apart directions fit almost equally well and the coarse grid picks another basin
#: (measured: a flat frame with weighted rows, 37 deg apart, rms 0.192928 against the optimum's 0.192919)
NEAR_TIES = ("ambient only",)
CASES = lambda T: list(random_cases(T)) + list(adversarial_cases(T))  # noqa: E731


@pytest.fixture(scope="module")
def setup():
    T = lambert_T()
    pw = np.random.default_rng(11).uniform(0.2, 3.0, len(T))
    return T, pw


def _check(name, got, ref, dense, tol=1e-9, atol=1e-12):
    """got: dict of usable, reason, direction, sh, rms, confidence, intensity, ambient; ref, dense: Estimates on
    the fast path's grids and on an independent dense sphere (None: not checked).

    ``tol``, ``atol``: precision of the fast path (float64 throughout for the compiled path; the torch graph keeps
    its whitening in float32, and its residual ``f + c`` cancels to small values).
    """
    assert got["usable"] == ref.usable, (name, got["reason"], ref.reason)
    if not ref.usable:
        assert got["reason"].split(" (")[0] == ref.reason.split(" (")[0], name
        return
    # the fast result is a candidate of the reference's set: it cannot be better than the reference's optimum,
    # and the coarse-to-fine search must find that optimum
    assert got["rms"] >= ref.rms * (1 - tol) - atol, name
    if name in NEAR_TIES and float(angle_deg(got["direction"], ref.direction)) > 1e-3:
        # a known limit of coarse-to-fine: basins whose residuals differ by less than the coarse grid resolves
        # (a flat or two-light frame) may be confused; the chosen light must then be nearly as good
        assert got["rms"] <= ref.rms * (1 + 1e-3), name
        return
    assert got["rms"] == pytest.approx(ref.rms, rel=100 * tol, abs=atol), name
    np.testing.assert_allclose(got["sh"], ref.sh, rtol=1000 * tol, atol=1e-9, err_msg=name)
    np.testing.assert_allclose(got["direction"], ref.direction, atol=1e-6, err_msg=name)
    assert got["confidence"] == pytest.approx(ref.confidence, abs=100 * tol), name
    assert got["intensity"] == pytest.approx(ref.intensity, rel=1000 * tol, abs=1e-12), name
    assert got["ambient"] == pytest.approx(ref.ambient, rel=1000 * tol, abs=1e-12), name
    # against an independent dense sphere: within the fine grid's resolution of the optimum
    if dense is not None and dense.direction.any():
        assert float(angle_deg(got["direction"], dense.direction)) < 3.0, name


def _as_dict(r):
    return {k: getattr(r, k) for k in ("usable", "reason", "direction", "sh", "rms", "confidence", "intensity",
                                       "ambient")}


@pytest.mark.parametrize("weighted", [False, True])
def test_compiled_single_matches_the_reference(setup, weighted):
    T, pw = setup
    pw = pw if weighted else None
    est = LightEstimator(T, solver="single", position_weights=pw)
    grid = np.concatenate([est.dirs, est.fine_dirs])
    s = est.settings
    kw = dict(position_weights=pw, saturation=s.saturation, black_level=s.black_level,
              min_valid_fraction=s.min_valid_fraction, noise_sigma=s.noise_sigma)
    for name, I, valid in CASES(T):
        # grey and RGB; weighted rows: RGB only (the weights enter the same sums)
        for x in ((I, I @ LUMA) if I.ndim == 2 and not weighted else (I,)):
            ref = reference_single(T, x, grid, valid=valid, **kw)
            dense = None if weighted or x.ndim == 1 else reference_single(T, x, 12000, valid=valid, **kw)
            _check(name, _as_dict(est.estimate(x, valid)), ref, dense)


def test_torch_single_matches_the_reference(setup):
    T, pw = setup
    est = LightEstimator(T, solver="single", position_weights=pw)
    tor = TorchLightEstimator(T, est.settings, pw, dtype=torch.float64)
    grid = np.concatenate([est.dirs, est.fine_dirs])
    s = est.settings
    kw = dict(position_weights=pw, saturation=s.saturation, black_level=s.black_level,
              min_valid_fraction=s.min_valid_fraction, noise_sigma=s.noise_sigma)
    from facelight_torch.light.core import status_reason

    for name, I, valid in CASES(T):
        x = I if I.ndim == 2 else I[:, None]
        sv = None if valid is None else torch.from_numpy(valid)[None]
        with torch.no_grad():
            o = {k: v[0].numpy() for k, v in tor.solve(torch.from_numpy(x)[None], sv).items()}
        got = {"usable": int(o["status"]) == 0, "reason": status_reason(int(o["status"])), "sh": o["sh"],
               "direction": o["direction"], "rms": float(o["rms"]), "confidence": float(o["confidence"]),
               "intensity": float(o["intensity"]), "ambient": float(o["ambient"])}
        ref = reference_single(T, x, grid, valid=valid, **kw)
        if got["usable"]:  # the closed-form 3x3 eigenvalue of the exported graph is float32
            assert got["confidence"] == pytest.approx(ref.confidence, rel=1e-4, abs=1e-6), name
            got["confidence"] = ref.confidence
        _check(name, got, ref, None, tol=1e-7, atol=1e-6)


@pytest.mark.parametrize("fine_factor", [16, 64])
def test_onnx_single_matches_the_reference(fine_factor):
    """The exported file in onnxruntime: the solve of the sampled values is the reference's (float32 sampling),
    with the default refinement grid and the 4x denser one the bundled models use (``fine_factor`` 64)."""
    pytest.importorskip("onnxruntime")
    import onnxruntime as ort

    from export.wrapper import export_estimator_bytes, export_module
    from facelight_torch.light.estimator import EstimatorSettings
    from facelight_torch.light.model import FaceLightModel, default_model_path

    base = FaceLightModel.load(default_model_path())
    keep = np.arange(0, base.num_points, 8)  # J = 100
    st = EstimatorSettings(**{**base.settings.__dict__, "directions": 128, "fine_factor": fine_factor})
    m = FaceLightModel(base.positions.subset(keep), base.T[keep], st, base.gamma, base.footprint, {"name": "s"},
                       None, base.eye_per_spread)
    sess = ort.InferenceSession(export_estimator_bytes(m), providers=["CPUExecutionProvider"])
    names = [o.name for o in sess.get_outputs()]
    sampler = export_module(m)
    tmp = LightEstimator(m.T, st)
    grid = np.concatenate([tmp.dirs, tmp.fine_dirs])
    rng = np.random.default_rng(5)
    H, W = 120, 110
    yy, xx = np.mgrid[0:H, 0:W]
    n_checked = 0
    for i in range(6):
        g = 40 + 150 * (0.5 + 0.5 * np.cos(xx / W * rng.uniform(1, 4) + rng.uniform(0, 6)))
        img = np.clip(g[..., None] * rng.uniform(0.5, 1.0, 3) + rng.normal(0, 4, (H, W, 3)), 0, 255).astype(np.uint8)
        pts = (rng.random((m.num_points, 2)) * [W - 20, H - 20] + 10).astype(np.float32)
        if i == 4:
            pts[:30] = np.nan  # missing points
        if i == 5:
            pts[:, 0] += 60  # many points outside the image
        o = dict(zip(names, sess.run(None, {"image": img, "points": pts})))
        with torch.no_grad():
            v, ok = sampler.sample(torch.from_numpy(img), torch.from_numpy(pts))
        rgb = v.double().numpy()[:, ::-1]
        ref = reference_single(m.T, rgb, grid, valid=ok.numpy(), saturation=st.saturation,
                               black_level=st.black_level, min_valid_fraction=st.min_valid_fraction,
                               noise_sigma=st.noise_sigma)
        assert (int(o["status"][0]) == 0) == ref.usable, i
        if ref.usable:
            n_checked += 1
            assert float(angle_deg(o["direction"].astype(np.float64), ref.direction)) < 1e-2, i
            np.testing.assert_allclose(o["sh"], ref.sh, rtol=1e-3, atol=1e-5)
            assert float(o["confidence"][0]) == pytest.approx(ref.confidence, abs=1e-4)
            assert float(o["rms"][0]) == pytest.approx(ref.rms, rel=1e-4)
    assert n_checked >= 4


def test_nonneg_pair_against_scipy_nnls():
    """The reference's own two-amplitude fit agrees with scipy's NNLS (an outside implementation)."""
    from scipy.optimize import nnls

    rng = np.random.default_rng(0)
    for _ in range(50):
        A = rng.normal(size=(20, 2)) + [1.0, 0.0]
        y = rng.normal(size=20) + rng.uniform(-1, 2)
        a, s, r = nonneg_pair(A[:, 0], A[:, 1:2], y)
        x, rn = nnls(A, y)
        np.testing.assert_allclose([a[0], s[0]], x, atol=1e-9)
        assert r[0] == pytest.approx(rn ** 2, rel=1e-9, abs=1e-12)


def test_bad_shapes_are_named():
    from facelight_torch.errors import InputError
    from facelight_torch.light.reference import nonneg_pair

    T = np.ones((30, 9))
    with pytest.raises(InputError, match=r"T must be \(J, K\) with K >= 4, got \(9,\)"):
        reference_single(np.ones(9), np.ones(9))
    with pytest.raises(InputError, match=r"J = 30 and C = 1 or 3, got \(29,\)"):
        reference_single(T, np.ones(29))
    with pytest.raises(InputError, match=r"directions must be a count or \(D, 3\), got \(5, 2\)"):
        reference_single(T, np.ones(30), np.ones((5, 2)))
    with pytest.raises(InputError, match=r"valid must be \(J,\) = \(30,\), got \(3,\)"):
        reference_single(T, np.ones(30), 100, valid=np.ones(3, bool))
    with pytest.raises(InputError, match=r"A1 \(n, D\).*\(3,\), \(3,\), \(3,\)"):
        nonneg_pair(np.ones(3), np.ones(3), np.ones(3))
