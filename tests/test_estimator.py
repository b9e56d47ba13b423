"""The online estimator: known lights are recovered, bad frames are flagged, outputs are finite."""
import math

import numpy as np
import pytest
import torch

from facelight_torch.light.core import LUMA
from facelight_torch.light.estimator import SOLVERS, Estimate, EstimatorSettings, LightEstimator
from facelight_torch.light.sh import clamped_cosine_bands, fibonacci_sphere, sh_basis, sh_basis_np


def lambert_T(J=300, L=2, seed=0):
    """RTFs of Lambertian points with normals over the front hemisphere (irradiance transfer A_l Y_lm(n))."""
    n = fibonacci_sphere(2 * J, torch.float64, hemisphere=False).numpy()
    n = n[n[:, 2] > 0.1][:J]
    A = clamped_cosine_bands(L).numpy()
    band = np.array([l for l in range(L + 1) for _ in range(2 * l + 1)])
    return sh_basis_np(n, L) * A[band] * 0.3


def light(d, L, s=1.0, ambient=0.3):
    d = np.asarray(d, float) / np.linalg.norm(d)
    e = s * sh_basis_np(d, L)
    e[0] += ambient
    return e, d


def angle(a, b):
    return math.degrees(math.acos(np.clip(np.dot(a, b), -1, 1)))


@pytest.mark.parametrize("solver", ["single", "double", "nonneg", "ridge", "ls", "auto"])
def test_recovers_known_directional_light(solver):
    T = lambert_T(L=4)
    est = LightEstimator(T, solver=solver, noise_sigma=0.01)
    for d in ([0.3, 0.5, 0.8], [-0.7, 0.1, 0.7], [0.0, -0.4, 0.9]):
        e, d = light(d, 4)
        r = est.estimate(T @ e)
        assert r.usable and np.isfinite(r.sh).all()
        tol = 3.0 if solver in ("single", "double", "auto") else 12.0
        assert angle(r.direction, d) < tol, (solver, d, r.direction)
        # an exact model leaves no residual: high confidence; biased (regularised) solvers still report some
        assert r.confidence > (0.5 if solver in ("single", "double", "auto") else 0.0)


def test_single_light_amplitudes_and_scale():
    T = lambert_T(L=2)
    e, d = light([0.2, 0.3, 0.9], 2, s=2.0, ambient=0.5)
    r = LightEstimator(T, solver="single").estimate(T @ e)
    np.testing.assert_allclose(r.sh[0], e, atol=0.05)  # T @ sh reproduces the intensities
    assert r.intensity == pytest.approx(2.0, rel=0.05)


def test_rgb_light_colour():
    T = lambert_T(L=2)
    e, d = light([0.3, 0.2, 0.9], 2)
    colour = np.array([1.0, 0.6, 0.2])
    I = (T @ e)[:, None] * colour[None]
    r = LightEstimator(T, solver="single").estimate(I)
    assert r.sh.shape == (3, 9)
    ratio = r.sh[:, 0] / r.sh[0, 0]
    np.testing.assert_allclose(ratio, colour, atol=0.03)


def test_black_face_and_too_few_positions_are_flagged():
    T = lambert_T()
    est = LightEstimator(T)
    r = est.estimate(np.full(T.shape[0], 0.01))
    assert not r.usable and r.reason == "face too dark" and r.confidence == 0.0
    I = np.full(T.shape[0], np.nan)
    I[:5] = 0.5
    r = est.estimate(I)
    assert not r.usable and "too few valid" in r.reason
    assert np.isfinite(r.sh).all() and np.isfinite(r.direction).all()


def test_nan_inf_and_saturated_positions_are_missing():
    T = lambert_T(L=2)
    e, d = light([0.5, 0.2, 0.8], 2)
    I = T @ e
    I[::7] = np.nan
    I[1::11] = np.inf
    I[2::13] = 1.0  # clipped
    r = LightEstimator(T, solver="single").estimate(I)
    assert r.usable and angle(r.direction, d) < 3
    assert r.weights is not None and r.weights[::7].sum() == 0


def test_confidence_drops_when_information_is_missing():
    T = lambert_T(L=2)
    e, d = light([0.5, 0.2, 0.8], 2)
    I = T @ e
    est = LightEstimator(T, solver="single")
    full = est.estimate(I).confidence
    half = I.copy()
    half[T[:, 3] > 0] = np.nan  # one side of the face missing
    part = est.estimate(half)
    assert part.usable and part.confidence < full


def test_robust_rejects_disagreeing_positions():
    T = lambert_T(L=2)
    e, d = light([0.6, 0.3, 0.7], 2)
    I = T @ e
    rng = np.random.default_rng(0)
    bad = rng.choice(len(I), len(I) // 5, replace=False)
    I[bad] = rng.uniform(0.0, 0.05, len(bad))  # dark occluder (hair, beard) over a fifth of the positions
    plain = LightEstimator(T, solver="ridge").estimate(I)
    robust = LightEstimator(T, solver="ridge", robust=True).estimate(I)
    assert angle(robust.direction, d) < angle(plain.direction, d)
    assert robust.weights[bad].mean() < 0.2 * robust.weights[np.setdiff1d(np.arange(len(I)), bad)].mean()


def test_bad_construction_and_inputs():
    with pytest.raises(ValueError):
        LightEstimator(np.zeros((10, 5)))
    with pytest.raises(ValueError):
        LightEstimator(np.full((10, 9), np.nan))
    with pytest.raises(ValueError, match="solver"):
        LightEstimator(lambert_T(), solver="magic")
    with pytest.raises(ValueError, match="J = "):
        LightEstimator(lambert_T()).estimate(np.zeros(3))


def test_compiled_single_matches_the_numpy_reference():
    """The compiled solve against the brute-force reference (facelight_torch.light.reference) on the estimator's
    own grids: the same optimum, amplitudes and confidence (tests/test_reference_solver.py adds adversarial inputs,
    the torch graph and the ONNX file)."""
    from facelight_torch.light.reference import reference_single

    T = lambert_T(L=4)
    fast = LightEstimator(T, solver="single")
    grid = np.concatenate([fast.dirs, fast.fine_dirs])
    rng = np.random.default_rng(3)
    for i in range(30):
        e, d = light(rng.normal(size=3) + [0, 0, 1.5], 4, s=rng.uniform(0.2, 2), ambient=rng.uniform(0, 0.5))
        I = (T @ e)[:, None] * rng.uniform(0.3, 1.0, 3)[None] + rng.normal(0, 0.01, (len(T), 3))
        if i % 3 == 1:
            I[rng.random(len(T)) < 0.05] = np.nan  # a few missing: the downdated path
        if i % 3 == 2:
            I[rng.random(len(T)) < 0.4] = np.nan  # many missing: the recomputed path
        for x in (I, I @ LUMA):
            a, b = fast.estimate(x), reference_single(T, x, grid)
            assert a.usable == b.usable and a.reason == b.reason
            if a.usable:
                np.testing.assert_allclose(a.direction, b.direction, atol=1e-8)
                np.testing.assert_allclose(a.sh, b.sh, rtol=1e-7, atol=1e-12)
                assert a.confidence == pytest.approx(b.confidence, abs=1e-10)
                assert a.rms == pytest.approx(b.rms, rel=1e-8)


def test_auto_ratio_rule_keeps_single_lights_and_switches_for_a_smooth_environment():
    """``choice_rule="ratio"``: single lights stay ``single``; a smooth, light-from-everywhere environment is not
    one light and is fitted by ``ridge``, whose irradiance on the visible normals is closer to the truth (Lambertian
    points: irradiance = T row / albedo, an independent forward model)."""
    T = lambert_T(L=2)
    est = LightEstimator(T, solver="auto", choice_rule="ratio")
    for d in ([0.3, 0.5, 0.8], [-0.7, 0.1, 0.7]):
        e, _ = light(d, 2)
        assert est.estimate(T @ e).model == "single"
    env = np.array([1.2, 0.35, 0.25, -0.3, 0.15, -0.1, 0.12, 0.08, -0.05])
    I = T @ env
    r = est.estimate(I)
    assert r.model == "ridge"
    single = LightEstimator(T, solver="single").estimate(I)
    err = lambda sh: np.linalg.norm(T @ sh[0] - I) / np.linalg.norm(I)
    assert err(r.sh) < 0.5 * err(single.sh)


def test_auto_diffuse_rule_takes_the_smooth_light_only_for_light_from_all_around():
    """``choice_rule="diffuse"``: a strong directional light stays ``single``; a broad environment (a sky plus a
    soft lobe, summed from 400 delta lights) has a mostly ambient single-light fit, so the smooth light replaces
    it when it fits within ``choice_ratio`` (on these exact Lambertian RTFs the single light fits it to 2 %, the
    smooth one about 50x worse in RSS: kept at 1.32, replaced at 60)."""
    T = lambert_T(L=2)
    est = LightEstimator(T, solver="auto", choice_rule="diffuse", choice_ratio=1.32)
    for d in ([0.3, 0.5, 0.8], [-0.7, 0.1, 0.7]):
        e, _ = light(d, 2, ambient=0.1)
        I = T @ e
        I *= 0.4 / np.median(I)
        assert est.estimate(I).model == "single"
        assert LightEstimator(T, solver="auto", choice_rule="diffuse", choice_ratio=60.0).estimate(I).model == "single"
    sky = fibonacci_sphere(400, torch.float64, hemisphere=False).numpy()
    w = 1.0 + 1.5 * np.exp(2.0 * (sky @ np.array([0.6, 0.5, 0.62]) - 1.0))
    env = (w[:, None] * sh_basis_np(sky, 2)).sum(0) * (4 * math.pi / len(sky))
    I = T @ env
    I *= 0.4 / np.median(I)
    assert est.estimate(I).model == "single"
    loose = LightEstimator(T, solver="auto", choice_rule="diffuse", choice_ratio=60.0).estimate(I)
    smooth = LightEstimator(T, solver="smooth").estimate(I)
    assert loose.model == "smooth"
    np.testing.assert_allclose(loose.sh, smooth.sh, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="choice_diffuse"):
        EstimatorSettings(solver="auto", choice_rule="diffuse", choice_diffuse=1.5).validate()


def _sky_env(lobe_dir, strength=1.5):
    sky = fibonacci_sphere(400, torch.float64, hemisphere=False).numpy()
    w = 1.0 + strength * np.exp(2.0 * (sky @ (np.asarray(lobe_dir) / np.linalg.norm(lobe_dir)) - 1.0))
    return (w[:, None] * sh_basis_np(sky, 2)).sum(0) * (4 * math.pi / len(sky))


def test_auto_broad_rule_needs_agreement_and_a_small_residual():
    """Default ``choice_rule="broad"``: a strong lamp (little ambient) stays ``single``; a broad environment (a sky
    plus a soft lobe, 400 delta lights) has a partly ambient single light whose direction the smooth light
    shares, so the smooth light replaces it when its RSS is within ``choice_broad_ratio`` (on exact Lambertian
    RTFs the single light fits it to 2 %, so only a loose ratio lets it through); a residual above
    ``choice_broad_max_rms`` or an agreement cone narrower than the two directions' angle keeps the single light.
    The compiled fast path gives the generic path's estimate."""
    T = lambert_T(L=2)
    assert EstimatorSettings().choice_rule == "broad"
    e, _ = light([0.3, 0.5, 0.8], 2, ambient=0.1)
    I = T @ e
    I *= 0.4 / np.median(I)
    assert LightEstimator(T, solver="auto", choice_broad_ratio=60.0).estimate(I).model == "single"
    I = T @ _sky_env([0.6, 0.5, 0.62])
    I *= 0.4 / np.median(I)
    assert LightEstimator(T, solver="auto").estimate(I).model == "single"  # the single light fits it best
    for broad in ("lobes", "smooth"):  # the default broad light and the earlier rule's
        for summary in ("single", "model"):
            kw = dict(solver="auto", choice_broad_ratio=60.0, choice_broad_model=broad,
                      choice_broad_direction=summary)
            loose = LightEstimator(T, **kw)
            r = loose.estimate(I)
            assert r.model == broad
            np.testing.assert_allclose(r.sh, LightEstimator(T, solver=broad).estimate(I).sh, rtol=1e-9, atol=1e-12)
            generic = LightEstimator(T, **kw)
            generic.use_kernel = False
            missing = I.copy()
            missing[::9] = np.nan
            for J3 in (I, np.stack([I, 0.9 * I, 1.1 * I], 1), missing):  # grey, colour, missing positions
                a, b = loose.estimate(J3), generic.estimate(J3)
                assert a.model == b.model == broad
                np.testing.assert_allclose(a.sh, b.sh, rtol=1e-6, atol=1e-9)
                np.testing.assert_allclose(a.direction, b.direction, atol=1e-9)
                assert a.confidence == pytest.approx(b.confidence, rel=1e-6)
                assert a.ambient_share == pytest.approx(b.ambient_share, abs=1e-9)
            # "single": the single light's direction, intensity and ambient with the broad light's sh; "model": the
            # broad light's own (what that solver reports on its own)
            ref = LightEstimator(T, solver="single" if summary == "single" else broad).estimate(I)
            np.testing.assert_allclose(r.direction, ref.direction, atol=1e-9)
            assert r.ambient_share == pytest.approx(ref.ambient_share, abs=1e-9)
    assert LightEstimator(T, solver="auto", choice_broad_ratio=60.0,
                          choice_broad_max_rms=1e-6).estimate(I).model == "single"
    assert LightEstimator(T, solver="auto", choice_broad_ratio=60.0,
                          choice_broad_agree_deg=1e-4).estimate(I).model == "single"
    # the second set of thresholds alone lets it through, and each of its tests can stop it
    second = dict(solver="auto", choice_broad_max_rms=1e-6, choice_broad2_share=0.3, choice_broad2_ratio=60.0)
    assert LightEstimator(T, **second).estimate(I).model == "lobes"
    for k, v in (("choice_broad2_share", 1.01), ("choice_broad2_max_rms", 1e-6), ("choice_broad2_ratio", 1.0),
                 ("choice_broad2_agree_deg", 1e-4)):
        assert LightEstimator(T, **{**second, k: v}).estimate(I).model == "single", k
    with pytest.raises(ValueError, match="choice_broad_agree_deg"):
        EstimatorSettings(solver="auto", choice_broad_agree_deg=0.0).validate()
    with pytest.raises(ValueError, match="choice_broad_model"):
        EstimatorSettings(solver="auto", choice_broad_model="nonneg").validate()
    with pytest.raises(ValueError, match="choice_broad_direction"):
        EstimatorSettings(solver="auto", choice_broad_direction="mean").validate()
    with pytest.raises(ValueError, match="lobe_kappa"):
        EstimatorSettings(lobe_kappa=0.0).validate()


def test_lobes_model_is_ridge_regression_over_explicit_broad_lobes():
    """The ``lobes`` light (every coefficient, band-weighted ridge) is the ridge fit of the intensities by a light
    made of many von Mises-Fisher lobes ``exp(kappa (w . mu - 1))`` at evenly spread directions: built here
    independently, each lobe projected onto the SH basis by quadrature on a dense sphere grid, and the ridge
    problem solved in the lobes' weights (``min |T B^T x - I|^2 + mu |x|^2``, then ``E = B^T x``). The two agree
    when ``mu`` is matched to the lobes' density; the lobe weights' closed form (Bessel functions) is not used."""
    L, kappa = 2, 0.75
    T = lambert_T(L=L)
    I = T @ _sky_env([0.2, 0.6, 0.77])
    I *= 0.4 / np.median(I)
    K = T.shape[1]
    # explicit lobes: n directions, SH coefficients by quadrature on q points
    mus = fibonacci_sphere(500, torch.float64, hemisphere=False).numpy()
    q = fibonacci_sphere(3000, torch.float64, hemisphere=False).numpy()
    Yq = sh_basis_np(q, L)
    B = np.exp(kappa * (mus @ q.T - 1.0)) @ Yq * (4 * math.pi / len(q))  # (n, K) each lobe's coefficients
    G = T.T @ T
    lam = 0.04
    est = LightEstimator(T, solver="lobes", lobe_kappa=kappa, lobe_ridge=lam)
    E = est.estimate(I).sh[0]
    # the estimator's ridge is lam * mean(diag G) * w_l with w_0 = 1; a dense set of n lobes has the coefficient
    # covariance B^T B ~ n z_0^2 / (4 pi) / w_l, so mu = lam * mean(diag G) * n z_0^2 / (4 pi)
    z0 = B[:, 0].mean() / sh_basis_np(mus, L)[:, 0].mean()
    mu = lam * np.trace(G) / K * len(mus) * z0 ** 2 / (4 * math.pi)
    TB = T @ B.T  # (J, n)
    scale = np.median(I)
    x = np.linalg.solve(TB.T @ TB + mu * np.eye(len(mus)), TB.T @ (I / scale))
    E_ref = (B.T @ x) * scale
    # agree to 3e-5 of the largest coefficient (500 lobes); another kappa is 8 % off, the smooth light 17 %
    np.testing.assert_allclose(E, E_ref, rtol=0, atol=1e-3 * np.abs(E_ref).max())
    other = LightEstimator(T, solver="lobes", lobe_kappa=1.5, lobe_ridge=lam).estimate(I).sh[0]
    assert np.abs(other - E_ref).max() > 0.03 * np.abs(E_ref).max()


def test_ambient_share_separates_a_lamp_from_light_all_around():
    """A delta light alone has ambient share 0 and a direction; a uniform light (the same from every direction,
    summed from 400 delta lights) has share 1 and no direction (light.core.DIRECTIONLESS_SHARE)."""
    T = lambert_T(L=2)
    e, _ = light([0.3, 0.2, 0.9], 2, ambient=0.0)
    I = T @ e
    r = LightEstimator(T, solver="single").estimate(I * 0.4 / np.median(I))
    assert r.ambient_share < 0.1 and r.has_direction  # 0 up to the direction grid
    sky = fibonacci_sphere(400, torch.float64, hemisphere=False).numpy()
    I = T @ sh_basis_np(sky, 2).sum(0)
    r = LightEstimator(T, solver="single").estimate(I * 0.4 / np.median(I))
    assert r.usable and r.ambient_share > 0.95 and not r.has_direction
    assert Estimate.unusable(1, 9, "no face").ambient_share == 1.0


def test_auto_settings_are_checked():
    with pytest.raises(ValueError, match="choice_models"):
        EstimatorSettings(solver="auto", choice_models="single,magic").validate()
    with pytest.raises(ValueError, match="choice_ratio"):
        EstimatorSettings(solver="auto", choice_ratio=0.5).validate()
    with pytest.raises(ValueError, match="choice_rule"):
        EstimatorSettings(solver="auto", choice_rule="vote").validate()


@pytest.mark.parametrize("use_kernel", [True, False])
def test_directionless_estimates_report_the_models_prior_direction(use_kernel):
    """With ``directionless_direction`` set, a nearly all-ambient face (a uniform light summed from 400 delta
    lights) reports that direction; a lamp keeps its own; ``sh`` (what lights the object) is the same either way."""
    T = lambert_T(L=2)
    prior = [0.0, 3.0, -4.0]  # normalised on the way: (0, 0.6, -0.8)
    plain = LightEstimator(T, solver="single")
    withp = LightEstimator(T, solver="single", directionless_direction=prior)
    plain.use_kernel = withp.use_kernel = use_kernel
    sky = fibonacci_sphere(400, torch.float64, hemisphere=False).numpy()
    I = T @ sh_basis_np(sky, 2).sum(0)
    I = I * 0.4 / np.median(I)
    a, b = plain.estimate(I), withp.estimate(I)
    assert not b.has_direction and np.allclose(b.direction, [0.0, 0.6, -0.8])
    assert np.allclose(a.sh, b.sh) and a.ambient_share == b.ambient_share
    e, d = light([0.3, 0.2, 0.9], 2, ambient=0.1)
    r = withp.estimate(T @ e)
    assert r.has_direction and angle(r.direction, d) < 3
    with pytest.raises(ValueError, match="directionless_direction"):
        EstimatorSettings(directionless_direction=[0.0, 0.0, 0.0]).validate()
    with pytest.raises(ValueError, match="directionless_direction"):
        EstimatorSettings(directionless_direction=[1.0, 0.0]).validate()


def test_directionless_direction_is_the_mean_true_direction_of_the_ambient_training_faces():
    """train.fit.directionless_direction: of 6 training faces, the 3 lit all around count (their labelled
    directions averaged by hand), the 3 lamp-lit ones do not."""
    from facelight_torch.face.positions import SamplePositions
    from facelight_torch.light.model import FaceLightModel
    from train.fit import Observations, directionless_direction

    T = lambert_T(L=2)
    sky = fibonacci_sphere(400, torch.float64, hemisphere=False).numpy()
    amb = T @ sh_basis_np(sky, 2).sum(0)
    lamps = [T @ light(d, 2, ambient=0.05)[0] for d in ([0.3, 0.2, 0.9], [-0.5, 0.1, 0.8], [0.1, 0.6, 0.7])]
    I = np.stack([amb * 0.4 / np.median(amb)] * 3 + [x * 0.4 / np.median(x) for x in lamps])
    labels = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0], [0, 0, 1.0], [0, 0, 1.0], [0, 0, 1.0]])
    obs = Observations(I, np.zeros((6, 9)), np.array(["p"] * 6), np.zeros(6, bool), labels, [])
    pos = SamplePositions(np.zeros((len(T), 3), np.int64), np.full((len(T), 3), 1 / 3), np.zeros((len(T), 2)))
    model = FaceLightModel(pos, T, EstimatorSettings(solver="single"))
    expect = np.array([1.0, 1.0, -1.0]) / math.sqrt(3.0)
    assert np.allclose(directionless_direction(model, obs), expect)
    assert directionless_direction(model, obs, min_images=4) is None


def test_finer_refinement_grid_finds_the_optimum_closer():
    """``fine_factor``: an exact Lambertian model puts the optimum at the true direction; a finer refinement grid
    lands nearer to it (grid spacing sqrt(4 pi / (factor x 512)): 2.2 deg at 16, 1.1 deg at 64), and the compiled
    and generic paths and the torch estimator search the same grid."""
    from facelight_torch.light.torch_estimator import TorchLightEstimator

    T = lambert_T(L=4)
    rng = np.random.default_rng(3)
    d = rng.normal(size=(20, 3)) + [0.0, 0.0, 2.0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    err = {}
    for factor in (16, 64):
        est = LightEstimator(T, solver="single", fine_factor=factor)
        assert len(est.fine_dirs) == factor * 512
        gen = LightEstimator(T, solver="single", fine_factor=factor)
        gen.use_kernel = False
        err[factor] = []
        for di in d:
            I = T @ light(di, 4)[0]
            r = est.estimate(I)
            assert np.allclose(r.direction, gen.estimate(I).direction, atol=1e-9)
            err[factor].append(angle(r.direction, di))
        err[factor] = np.array(err[factor])
    spacing16 = math.degrees(math.sqrt(4 * math.pi / (16 * 512)))
    assert err[16].max() < spacing16  # the optimum is found to within one grid step
    assert err[64].max() < 0.5 * spacing16 + 0.1
    assert err[64].mean() < 0.6 * err[16].mean()
    tor = TorchLightEstimator(T, EstimatorSettings(solver="single", fine_factor=64), dtype=torch.float64)
    assert tor.fine_dirs.shape == (64 * 512, 3)
    with pytest.raises(ValueError, match="fine_factor"):
        LightEstimator(T, fine_factor=2)



def test_polish_finds_the_direction_between_grid_points():
    """``polish``: an exact Lambertian model has its optimum at the true light direction; the quadratic sub-grid
    step lands closer to it than the refinement grid's winner (spacing 2.2 deg), and the light it returns still
    reproduces the intensities (``T @ sh``) at least as well as the grid's."""
    T = lambert_T(L=4)
    rng = np.random.default_rng(5)
    d = rng.normal(size=(20, 3)) + [0.0, 0.0, 2.0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    grid, pol = LightEstimator(T, solver="single"), LightEstimator(T, solver="single", polish=True)
    e_grid, e_pol = [], []
    for di in d:
        I = T @ light(di, 4)[0]
        r0, r1 = grid.estimate(I), pol.estimate(I)
        e_grid.append(angle(r0.direction, di))
        e_pol.append(angle(r1.direction, di))
        assert r1.usable and r1.rms <= r0.rms + 1e-12
        assert r1.ambient_share == pytest.approx(r0.ambient_share, abs=0.02)  # the light's shape: the same
        assert np.abs(T @ r1.sh[0] - I).max() <= np.abs(T @ r0.sh[0] - I).max() + 1e-9
    e_grid, e_pol = np.array(e_grid), np.array(e_pol)
    assert e_pol.mean() < 0.3 * e_grid.mean() and e_pol.max() < 0.3, (e_grid.mean(), e_pol.mean(), e_pol.max())
    # colour: the same direction, own amplitudes per channel
    I3 = (T @ light(d[0], 4)[0])[:, None] * np.array([1.0, 0.7, 0.4])[None]
    r3 = pol.estimate(I3)
    assert angle(r3.direction, d[0]) < 0.3
    np.testing.assert_allclose(r3.sh[1] / r3.sh[0], 0.7, rtol=1e-3)


def test_lobe_offset_removes_a_known_band1_bias():
    """``lobe_offset``: the lobes light's band-1-over-band-0 bias, removed from what it reports. On exact Lambertian
    RTFs of the front half (which cannot see the light from behind), an environment's lobes light has a band-1 error
    relative to the truth; with that error as the offset the reported light's band 1 / band 0 equals the truth's
    (grey and colour, solver lobes and auto's broad step, fast and generic path), its other coefficients are
    unchanged, and the choice (made on the uncorrected fit) is the same."""
    T = lambert_T(L=2)
    E = _sky_env([0.6, 0.5, 0.62])
    I = T @ E
    I *= 0.4 / np.median(I)
    plain = LightEstimator(T, solver="lobes").estimate(I).sh[0]
    off = plain[1:4] / plain[0] - E[1:4] / E[0]
    assert np.abs(off).max() > 0.01  # a bias to remove
    kw = dict(lobe_offset=off.tolist())
    auto = dict(solver="auto", choice_broad_ratio=60.0)
    for J3 in (I, np.stack([I, 0.8 * I, 1.2 * I], 1)):
        for settings, fast in ((dict(solver="lobes"), True), (auto, True), (auto, False)):
            est0, est1 = LightEstimator(T, **settings), LightEstimator(T, **settings, **kw)
            est0.use_kernel = est1.use_kernel = fast
            r0, r1 = est0.estimate(J3), est1.estimate(J3)
            assert r0.model == r1.model == "lobes"
            for c in range(len(r1.sh)):
                np.testing.assert_allclose(r1.sh[c, 1:4] / r1.sh[c, 0], E[1:4] / E[0], rtol=0, atol=1e-9)
                np.testing.assert_allclose(r1.sh[c, [0] + list(range(4, 9))], r0.sh[c, [0] + list(range(4, 9))],
                                           rtol=1e-12, atol=1e-15)
            assert r1.rms == pytest.approx(r0.rms, rel=1e-12)  # the fit's own residual
    one = LightEstimator(T, solver="single").estimate(I)
    np.testing.assert_allclose(LightEstimator(T, solver="single", **kw).estimate(I).sh, one.sh)  # lobes only
    with pytest.raises(ValueError, match="lobe_offset"):
        EstimatorSettings(lobe_offset=[0.1, 0.2]).validate()
    with pytest.raises(ValueError, match="lobe_offset"):
        EstimatorSettings(lobe_offset=[0.1, float("nan"), 0.0]).validate()


def test_input_errors_are_the_projects_and_name_the_value():
    from facelight_torch.errors import ConfigError, InputError
    from facelight_torch.face.sampling import sample_bilinear
    from facelight_torch.light.shading import sh_shading
    from facelight_torch.light.torch_estimator import TorchLightEstimator

    T = sh_basis_np(fibonacci_sphere(40).double().numpy(), 2)
    with pytest.raises(InputError, match=r"T must be \(J, K\), got \(9,\)"):
        LightEstimator(np.ones(9))
    with pytest.raises(InputError, match=r"J = 40, got \(39,\)"):
        LightEstimator(T, directions=64).estimate(np.ones(39))
    with pytest.raises(ConfigError, match=r"supports solvers .* got 'nonneg'"):
        TorchLightEstimator(T, EstimatorSettings(solver="nonneg"))
    with pytest.raises(InputError, match=r"points must be \(J, 2\), got \(3, 3\)"):
        sample_bilinear(np.zeros((4, 4)), np.zeros((3, 3)))
    with pytest.raises(InputError, match=r"light must have K=9 coefficients .* got shape \(3, 4\)"):
        sh_shading(torch.zeros(5, 9), torch.zeros(3, 4))
