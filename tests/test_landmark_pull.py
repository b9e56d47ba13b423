"""The light's landmark pull (face/landmark_pull.py): a known pull, written as a polynomial of the light direction and
put on faces of random size, roll and position, is recovered by the SH fit in eye-frame units and removed; the model
file stores it (old files without one still load); malformed pulls are clear errors; estimate_image's second pass."""
import json

import numpy as np
import pytest

from facelight_torch.errors import FacelightError, ModelFileError
from facelight_torch.face.landmark_pull import LandmarkPull
from facelight_torch.face.positions import LEFT_EYE, RIGHT_EYE
from facelight_torch.light.model import FaceLightModel, default_model_path

EYES = list(RIGHT_EYE) + list(LEFT_EYE)


def _frame(face):
    """(ex, ey) of one face (468, 2): right eye -> left eye, and perpendicular down the face (image y down)."""
    ex = face[list(LEFT_EYE)].mean(0) - face[list(RIGHT_EYE)].mean(0)
    return ex, np.array([-ex[1], ex[0]])


def _faces(n, rng):
    """(n, 468, 2) random landmark sets, each a different similarity (scale, roll, shift) of one layout."""
    base = rng.normal(size=(468, 2))
    base[list(RIGHT_EYE)] = [-0.5, 0.0]
    base[list(LEFT_EYE)] = [0.5, 0.0]
    out = []
    for _ in range(n):
        a, s = rng.uniform(-0.4, 0.4), rng.uniform(40, 160)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        out.append(s * base @ R.T + rng.uniform(0, 400, 2))
    return np.array(out)


def _light(az_deg, el_deg):
    a, e = np.radians(az_deg), np.radians(el_deg)
    return np.array([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)])


def _true_pull(rng):
    """A pull (u, v per landmark, eye distances) as an explicit polynomial of degree <= 2 in the direction (x, y, z):
    c + a x + b y + g x z (all in the span of SH bands 0-2); the eye landmarks stay still."""
    c, a, b, g = (0.02 * rng.normal(size=(468, 2)) for _ in range(4))
    for m in (c, a, b, g):
        m[EYES] = 0.0

    def f(d):
        x, y, z = d
        return c + a * x + b * y + g * x * z
    return f


def _training_set(rng, f, subjects=6, outliers=1):
    """Yale-like data: every subject under 35 lights (az -110..110, el -20..60), each image's landmarks displaced by
    f(light) in its own eye frame; ``outliers`` images per light get a wild displacement (FaceMesh failures)."""
    lights = [(az, el) for az in range(-110, 111, 30) for el in (-20, 0, 20, 40, 60)]
    pooled, img, dirs, keys = [], [], [], []
    faces = _faces(subjects, rng)
    for az, el in lights:
        d = _light(az, el)
        for s in range(subjects):
            ex, ey = _frame(faces[s])
            off = f(d) if s >= outliers else 0.5 * rng.normal(size=(468, 2))
            pooled.append(faces[s])
            img.append(faces[s] + off[:, :1] * ex + off[:, 1:] * ey)
            dirs.append(d)
            keys.append(f"{az:+04d}_{el:+03d}")
    return np.array(img), np.array(pooled), np.array(dirs), np.array(keys)


def test_fitted_pull_recovers_a_known_function_of_the_direction_at_any_face_size():
    rng = np.random.default_rng(0)
    f = _true_pull(rng)
    img, pooled, dirs, keys = _training_set(rng, f)
    pull = LandmarkPull.fit(img, pooled, dirs, keys, degree=2, ridge=0.0)
    assert pull.coefficients.shape == (9, 468, 2) and pull.degree == 2
    for az, el in ((-95, 10), (-35, 45), (0, 0), (15, -10), (80, 30)):  # between the training lights
        d = _light(az, el)
        want = f(d)
        inside = np.linalg.norm(want, axis=1) <= pull.limit  # the rest is clipped to the training maximum
        assert inside.mean() > 0.9
        got = pull.offsets(d)
        np.testing.assert_allclose(got[inside], want[inside], atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(got[~inside], axis=1), pull.limit[~inside], rtol=1e-9)
        # a new face, 300 px between the eyes and rolled: pulled landmarks come back to where they were
        face = _faces(1, rng)[0] * 3.0
        ex, ey = _frame(face)
        back = pull.remove(face + want[:, :1] * ex + want[:, 1:] * ey, d)
        np.testing.assert_allclose(back[inside], face[inside], atol=1e-6)
    # the default ridge shrinks only a little
    soft = LandmarkPull.fit(img, pooled, dirs, keys)
    d = _light(40, 20)
    assert np.abs(soft.offsets(d) - f(d)).max() < 0.1 * np.abs(f(d)).max()


def test_band_one_fit_of_a_linear_pull_and_clipping_where_no_light_was():
    rng = np.random.default_rng(1)
    a = 0.03 * rng.normal(size=(468, 2))
    a[EYES] = 0.0
    img, pooled, dirs, keys = _training_set(rng, lambda d: a * d[0], outliers=0)
    pull = LandmarkPull.fit(img, pooled, dirs, keys, degree=1, ridge=0.0)
    assert pull.coefficients.shape == (4, 468, 2)
    np.testing.assert_allclose(pull.offsets(_light(50, 10)), a * _light(50, 10)[0], atol=1e-9)
    # each landmark's largest training displacement is its limit; no direction pushes further
    np.testing.assert_allclose(pull.limit, np.linalg.norm(a, axis=1) * np.abs(dirs[:, 0]).max(), rtol=1e-9)
    for d in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0]), np.array([3.0, 1.0, -2.0])):
        assert (np.linalg.norm(pull.offsets(d), axis=1) <= pull.limit + 1e-12).all()


def test_bad_input_is_a_clear_error():
    rng = np.random.default_rng(2)
    img, pooled, dirs, keys = _training_set(rng, lambda d: np.zeros((468, 2)), subjects=3, outliers=0)
    with pytest.raises(FacelightError, match="degree"):
        LandmarkPull.fit(img, pooled, dirs, keys, degree=3)
    few = np.isin(keys, np.unique(keys)[:5])
    with pytest.raises(FacelightError, match="needs >= 9"):
        LandmarkPull.fit(img[few], pooled[few], dirs[few], keys[few])
    with pytest.raises(FacelightError, match="468"):
        LandmarkPull.fit(img[:, :400], pooled[:, :400], dirs, keys)
    pull = LandmarkPull.fit(img, pooled, dirs, keys)
    with pytest.raises(FacelightError, match="468"):
        pull.remove(np.zeros((10, 2)), dirs[0])
    with pytest.raises(FacelightError, match="direction"):
        pull.offsets(np.array([np.nan, 0.0, 1.0]))
    with pytest.raises(FacelightError, match="coefficients"):
        LandmarkPull(np.zeros((5, 468, 2)), np.zeros(468))


def _small_model(pull=None):
    base = FaceLightModel.load(default_model_path())
    return base.with_pull(pull)


def test_model_file_round_trip_old_files_and_malformed_pulls(tmp_path):
    rng = np.random.default_rng(3)
    img, pooled, dirs, keys = _training_set(rng, _true_pull(rng))
    pull = LandmarkPull.fit(img, pooled, dirs, keys)
    p = _small_model(pull).save(tmp_path / "with.npz")
    back = FaceLightModel.load(p)
    np.testing.assert_array_equal(back.pull.coefficients, pull.coefficients.astype(np.float32))
    np.testing.assert_array_equal(back.pull.limit, pull.limit.astype(np.float32))
    assert back.use_pull
    # an old file: no pull arrays, settings without the landmark_pull key -> loads, one pass
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    old = {k: v for k, v in arrays.items() if not k.startswith("pull_")}
    meta = json.loads(str(old["meta"]))
    del meta["settings"]["landmark_pull"]
    old["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "old.npz", **old)
    m = FaceLightModel.load(tmp_path / "old.npz")
    assert m.pull is None and not m.use_pull and m.settings.landmark_pull
    # malformed pulls: the file is named
    bad = {**arrays, "pull_coefficients": arrays["pull_coefficients"][:5]}
    np.savez(tmp_path / "bad_shape.npz", **bad)
    with pytest.raises(ModelFileError, match=r"bad_shape\.npz.*landmark pull"):
        FaceLightModel.load(tmp_path / "bad_shape.npz")
    half = {k: v for k, v in arrays.items() if k != "pull_limit"}
    np.savez(tmp_path / "half.npz", **half)
    with pytest.raises(ModelFileError, match=r"half\.npz.*malformed landmark pull"):
        FaceLightModel.load(tmp_path / "half.npz")
    nan = {**arrays, "pull_limit": np.full(468, np.nan, np.float32)}
    np.savez(tmp_path / "nan.npz", **nan)
    with pytest.raises(ModelFileError, match=r"nan\.npz.*finite"):
        FaceLightModel.load(tmp_path / "nan.npz")
    # the ONNX metadata form
    assert np.array_equal(LandmarkPull.from_json(pull.to_json()).coefficients, back.pull.coefficients)
    with pytest.raises(ModelFileError, match=r"x\.onnx: malformed landmark pull"):
        LandmarkPull.from_json('{"coefficients": [1, 2]}', "x.onnx")


def _painted_face(model, lm, d, H=480, W=640):
    """A BGR frame whose every pixel holds the model's own rendering T E (ambient + a light from ``d``) of the
    sample position nearest to it (positions from landmarks ``lm``): sampling elsewhere reads other positions."""
    from scipy.spatial import cKDTree

    from facelight_torch.light.sh_numpy import sh_basis_np

    E = 0.3 * np.eye(1, model.T.shape[1])[0] + 0.8 * sh_basis_np(d, model.degree)
    I = np.clip(model.T @ E, 0, None)
    I = I / np.median(I) * 0.35
    pts = model.points(lm)
    yy, xx = np.mgrid[0:H, 0:W]
    _, idx = cKDTree(pts).query(np.stack([xx.ravel() + 0.5, yy.ravel() + 0.5], 1))
    g = np.clip(I[idx].reshape(H, W) * 255, 0, 255)
    return np.repeat(g[..., None], 3, 2).astype(np.uint8)


def test_second_pass_undoes_a_known_pull_on_a_painted_face():
    """The model's own shading painted at the true positions; the landmarks the estimator gets are pulled by a known
    pull of the light: one pass reads the shading off its positions, the second pass (the model given that pull)
    comes back to the estimate from the true landmarks."""
    from facelight_torch.light.core import angle_deg
    from facelight_torch.light.sh_numpy import sh_basis_np
    from facelight_torch.paths import DATA_DIR

    lm = np.load(DATA_DIR / "facemesh_template.npz")["points"][:, :2].astype(np.float64)
    lm[:, 1] *= -1
    lm = (lm - lm.mean(0)) / np.ptp(lm[:, 0]) * 260 + [320, 240]
    rng = np.random.default_rng(4)
    # a smooth pull toward the light (band 1: 0.12 eye distances x the light's x, everything but the eyes)
    Y = sh_basis_np(np.array([1.0, 0.0, 0.0]), 1)
    C = np.zeros((4, 468, 2))
    C[3, :, 0] = 0.12 / Y[3]  # Y_11 = c x: u offset = 0.12 x
    C[3, EYES] = 0.0
    C[:, :, 1] = 0.01 * rng.normal(size=(4, 468)) * (np.arange(468) % 2)
    C[:, EYES] = 0.0
    pull = LandmarkPull(C, np.full(468, 1.0))
    model = _small_model(pull)
    one = model.with_settings(landmark_pull=False)
    d = _light(-60, 15)
    img = _painted_face(one, lm, d)
    off = pull.offsets(d)
    ex, ey = _frame(lm)
    pulled = lm + off[:, :1] * ex + off[:, 1:] * ey
    e_true = one.estimate_image(img, lm)
    e_one = one.estimate_image(img, pulled)
    e_two = model.estimate_image(img, pulled)
    a_true, a_one, a_two = (float(angle_deg(e.direction, d)) for e in (e_true, e_one, e_two))
    assert e_true.usable and e_one.usable and e_two.usable
    assert a_one > a_true + 2.0, (a_true, a_one)  # the pull matters on this face
    assert float(angle_deg(e_two.direction, e_true.direction)) < 0.25 * float(angle_deg(e_one.direction,
                                                                                       e_true.direction))
    # the two-pass result is the estimate from the pulled landmarks minus the pull of the first estimate
    ref = one.estimate_image(img, pulled - (pull.offsets(e_one.direction)[:, :1] * _frame(pulled)[0]
                                             + pull.offsets(e_one.direction)[:, 1:] * _frame(pulled)[1]))
    np.testing.assert_allclose(e_two.sh, ref.sh, atol=1e-9)


def test_video_loop_modes(tmp_path):
    """``facelight run --landmark-pull``: "off" is the loop without a pull (the same lights as a model file without
    one), "previous" changes the landmarks from the second face frame on; a bad mode is a clear error."""
    from facelight_torch.apps.video import run_video
    from facelight_torch.errors import InputError
    from facelight_torch.synth.recording import DEMO_DIR

    clip = DEMO_DIR / "demo.mp4"
    if not clip.is_file():
        pytest.skip(f"demo recording not found at {clip}")
    model = FaceLightModel.load(default_model_path())
    if model.pull is None:
        pytest.skip("the bundled model has no landmark pull")
    with_pull = model.save(tmp_path / "with.npz")
    without = model.with_pull(None).save(tmp_path / "without.npz")

    def lights(out):
        return [json.loads(line).get("raw_direction") for line in (out / "lighting.jsonl").read_text().splitlines()]

    runs = {}
    for name, path, mode in (("off", with_pull, "off"), ("none", without, "previous"), ("previous", with_pull,
                                                                                        "previous")):
        s = run_video(clip, tmp_path / name, model=path, max_frames=6, video=False, progress=False,
                      landmark_pull=mode)
        runs[name] = (s, lights(tmp_path / name))
    assert runs["off"][0]["landmark_pull"] == "off" and runs["none"][0]["landmark_pull"] == "none"
    assert runs["previous"][0]["landmark_pull"] == "previous"
    assert runs["off"][1] == runs["none"][1]
    assert runs["previous"][1][0] == runs["off"][1][0]  # the first frame has no previous light
    assert runs["previous"][1][1:] != runs["off"][1][1:]
    with pytest.raises(InputError, match="landmark_pull"):
        run_video(clip, tmp_path / "bad", model=with_pull, max_frames=2, video=False, progress=False,
                  landmark_pull="sometimes")


def test_eye_frame_helpers_name_bad_shapes():
    from facelight_torch.errors import InputError
    from facelight_torch.face.positions import SamplePositions, canonicalise

    with pytest.raises(InputError, match=r"landmarks must be \(\.\.\., 468, >=2\), got \(68, 2\)"):
        canonicalise(np.zeros((68, 2)))
    with pytest.raises(InputError, match=r"canonical landmarks must be \(468, 2\), got \(2, 468, 2\)"):
        SamplePositions.dense(np.zeros((2, 468, 2)))
