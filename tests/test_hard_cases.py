"""Hard cases for the estimator with the bundled model's RTFs: extreme lights, bad exposure, occlusion,
rank deficiency, bad conditioning, NaN/inf and strongly coloured light. Every case must give finite outputs;
confidence must drop where information is missing; errors are bounded where the answer is known."""
import math

import numpy as np
import pytest

from facelight_torch.light.estimator import LightEstimator
from facelight_torch.light.model import FaceLightModel, default_model_path
from facelight_torch.light.sh import sh_basis_np
from facelight_torch.yale import yale_direction

MODEL = FaceLightModel.load(default_model_path())
T = MODEL.T
UV = MODEL.positions.eye_uv  # canonical positions: u across the face (image right), v down the face


def est(**kw):
    kw.setdefault("solver", "single")
    return LightEstimator(T, MODEL.settings, **kw)


def face(d, s=1.0, ambient=0.2, albedo=0.45):
    e = s * sh_basis_np(np.asarray(d, float) / np.linalg.norm(d), MODEL.degree)
    e[0] += ambient
    return albedo * (T @ e)


def angle(a, b):
    return math.degrees(math.acos(float(np.clip(np.dot(a, b) / np.linalg.norm(b), -1, 1))))


def finite(r):
    assert np.isfinite(r.sh).all() and np.isfinite(r.direction).all()
    assert math.isfinite(r.intensity) and math.isfinite(r.confidence) and 0 <= r.confidence <= 1


@pytest.mark.parametrize("az,el", [(95, 0), (-110, 15), (120, 0), (-130, 20), (0, 90), (0, -35), (85, -20)])
def test_extreme_yale_lights(az, el):
    d = yale_direction(az, el)
    r = est().estimate(np.clip(face(d), 0, None))
    finite(r)
    assert r.usable and angle(r.direction, d) < 10


def test_light_from_behind_is_not_trusted_like_a_frontal_one():
    front = est().estimate(face([0.2, 0.1, 1.0]))
    behind = est().estimate(np.clip(face([0.1, 0.2, -1.0], ambient=0.02), 0, None))
    finite(behind)
    assert (not behind.usable) or behind.confidence < front.confidence


def test_grazing_light():
    d = np.array([1.0, 0.0, 0.05])
    r = est().estimate(np.clip(face(d), 0, None))
    finite(r)
    assert angle(r.direction, d) < 15


def test_black_saturated_and_noisy_low_light():
    e = est()
    black = e.estimate(np.full(len(T), 0.004))
    assert not black.usable and black.confidence == 0
    sat = e.estimate(np.ones(len(T)))
    assert not sat.usable and sat.confidence == 0
    finite(black), finite(sat)
    d = yale_direction(30, 10)
    rng = np.random.default_rng(0)
    clean = e.estimate(face(d, albedo=0.5))
    noisy = e.estimate(face(d, albedo=0.08) + rng.normal(0, 0.012, len(T)))
    finite(noisy)
    assert noisy.confidence < clean.confidence
    assert angle(noisy.direction, d) < 25


def test_half_face_missing_drops_confidence_bounded_error():
    d = yale_direction(-40, 10)
    I = face(d)
    I_half = I.copy()
    I_half[UV[:, 0] < 0] = np.nan  # the image-left half is occluded (hand, phone)
    full, half = est().estimate(I), est().estimate(I_half)
    finite(half)
    assert half.usable and half.confidence < full.confidence
    assert angle(half.direction, d) < 10


@pytest.mark.parametrize("region", ["beard", "hair", "glasses"])
def test_occluders_over_positions_robust_is_bounded(region):
    d = yale_direction(35, 15)
    I = face(d)
    if region == "beard":
        m = UV[:, 1] > 1.2  # lower face
    elif region == "hair":
        m = UV[:, 1] < np.percentile(UV[:, 1], 12)  # a fringe over the top of the forehead
    else:
        m = (np.abs(UV[:, 1]) < 0.25) & (np.abs(np.abs(UV[:, 0]) - 0.5) < 0.35)  # around the eyes
    assert 0.03 * len(I) < m.sum() < 0.5 * len(I)
    I[m] = 0.02 + 0.01 * np.random.default_rng(1).random(m.sum())  # dark hair or frames
    plain = est().estimate(I)
    robust = est(robust=True).estimate(I)
    finite(plain), finite(robust)
    assert angle(robust.direction, d) < 12
    assert robust.weights[m].mean() < robust.weights[~m].mean()


def test_very_few_positions_and_rank_deficiency():
    I = face(yale_direction(20, 0))
    few = I.copy()
    few[8:] = np.nan
    r = est().estimate(few)
    finite(r)
    assert not r.usable and "too few" in r.reason
    # enough positions, but all on one horizontal line of the face: direction poorly determined
    line = I.copy()
    keep = np.argsort(np.abs(UV[:, 1] - 0.6))[:200]
    mask = np.ones(len(I), bool)
    mask[keep] = False
    line[mask] = np.nan
    r_line = est(min_valid_fraction=0.1).estimate(line)
    finite(r_line)
    assert r_line.confidence < est().estimate(I).confidence


def test_near_duplicate_positions_change_nothing():
    rng = np.random.default_rng(2)
    idx = rng.choice(len(T), 200, replace=False)
    T2 = np.concatenate([T, T[idx] * (1 + 1e-9)])
    d = yale_direction(-25, 20)
    e = 0.3 * sh_basis_np(d, MODEL.degree)
    e[0] += 0.1
    I2 = T2 @ e
    r = LightEstimator(T2, MODEL.settings).estimate(I2)
    finite(r)
    assert angle(r.direction, d) < 2


@pytest.mark.parametrize("solver", ["ls", "ridge", "single", "nonneg", "auto"])
def test_badly_conditioned_T(solver):
    T3 = T.copy()
    T3[:, 5] = T3[:, 4] * (1 + 1e-10)  # two identical columns: rank deficient T^T T
    T3[:, 8] *= 1e-9
    d = yale_direction(40, -10)
    e = 0.5 * sh_basis_np(d, MODEL.degree)
    e[0] += 0.2
    r = LightEstimator(T3, MODEL.settings, solver=solver).estimate(T3 @ e)
    finite(r)
    assert r.usable
    if solver == "single":
        assert angle(r.direction, d) < 5


def test_nan_inf_pixels_and_points():
    I = face(yale_direction(10, 10))
    I[::5] = np.nan
    I[1::9] = np.inf
    I[2::9] = -np.inf
    r = est().estimate(I)
    finite(r)
    assert r.usable
    allnan = est().estimate(np.full(len(T), np.nan))
    finite(allnan)
    assert not allnan.usable and allnan.confidence == 0
    img = np.full((192, 168), 120, np.uint8)
    lm = np.full((468, 3), np.nan, np.float32)
    finite(MODEL.estimate_image(img, lm))
    lm = np.random.default_rng(0).uniform(-5000, 5000, (468, 3)).astype(np.float32)  # points off the image
    r = MODEL.estimate_image(img, lm)
    finite(r)
    assert not r.usable and r.confidence == 0


def test_strongly_coloured_light():
    d = yale_direction(-30, 15)
    colour = np.array([1.0, 0.15, 0.05])
    I = face(d)[:, None] * colour[None]
    r = est().estimate(np.clip(I, 0, None))
    finite(r)
    assert r.usable and angle(r.direction, d) < 8
    ratio = r.sh[:, 0] / r.sh[0, 0]
    np.testing.assert_allclose(ratio, colour, atol=0.05)
