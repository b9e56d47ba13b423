"""The video loop's per-frame light path on preallocated buffers (issue 12): every fast form gives the plain form's
numbers bit for bit on varied inputs, and no two streams or models share a buffer.

Fast forms checked against their plain forms: ``PointsBuffer`` against ``SamplePositions.points`` cast to float32,
``PullRemoval`` against ``LandmarkPull.remove``, ``eye_axis`` against numpy's ``mean``, ``sh_columns_scalar``
against the general recurrence ``sh_columns``, ``Degree2Rotation`` and ``LightFilter.update`` against their
previous (allocating) expressions, written out here, ``OnnxLightModel.estimate_image`` against its plain path (the
points from :meth:`points`), and two ``LightPath`` streams interleaved against each alone.
"""
import math
import struct

import numpy as np
import pytest

from facelight_torch.face.landmark_pull import LandmarkPull, PullRemoval
from facelight_torch.face.positions import LEFT_EYE, RIGHT_EYE, PointsBuffer, SamplePositions, eye_axis


def _bits(a) -> bytes:
    return np.ascontiguousarray(np.asarray(a)).tobytes()


def _face(rng, dtype=np.float32, cols=2):
    """(468, cols) landmarks: a random layout with the eyes ~60-200 px apart at a random place, roll and size."""
    base = rng.normal(size=(468, 2))
    base[list(RIGHT_EYE)] = [-0.5, 0.0] + 0.05 * rng.normal(size=(16, 2))
    base[list(LEFT_EYE)] = [0.5, 0.0] + 0.05 * rng.normal(size=(16, 2))
    a, s = rng.uniform(-0.6, 0.6), rng.uniform(60, 200)
    R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    lm = s * base @ R.T + rng.uniform(100, 500, 2)
    if cols > 2:
        lm = np.concatenate([lm, rng.normal(size=(468, cols - 2))], 1)
    return lm.astype(dtype)


def _positions(rng, J=300, frame="landmarks"):
    tri = rng.integers(0, 468, (J, 3))
    b = rng.random((J, 3)) + 0.05
    return SamplePositions(tri, b / b.sum(1, keepdims=True), rng.normal(size=(J, 2)), frame)


def _unit(rng):
    d = rng.normal(size=3)
    return d / np.linalg.norm(d)


# ------------------------------------------------------------------------------------------------------ points
@pytest.mark.parametrize("dtype,cols", [(np.float32, 2), (np.float64, 2), (np.float32, 3), (np.float64, 3)])
def test_points_buffer_equals_points_as_float32_bit_for_bit(dtype, cols):
    rng = np.random.default_rng(1)
    pos = _positions(rng)
    pb = PointsBuffer(pos)
    for i in range(200):
        lm = _face(rng, dtype, cols) * (10.0 ** rng.uniform(-2, 2))
        assert pb(lm) is True
        assert _bits(pb.out) == _bits(pos.points(lm).astype(np.float32)), i
    eyes = SamplePositions(pos.triangles, pos.barycentric, pos.eye_uv, "eyes")  # the other registration
    pe = PointsBuffer(eyes)
    lm = _face(rng, dtype, cols)
    assert pe(lm) and _bits(pe.out) == _bits(eyes.points(lm).astype(np.float32))


def test_points_buffer_missing_landmarks_and_bad_input():
    rng = np.random.default_rng(2)
    pos = _positions(rng, 50)
    out = np.full((50, 2), 7.0, np.float32)
    pb = PointsBuffer(pos, out)
    for bad in (np.nan, np.inf, -np.inf):
        lm = _face(rng)
        lm[rng.integers(468), rng.integers(2)] = bad  # any landmark, referenced or not: no face
        assert pb(lm) is False
    assert (out == 7.0).all()  # not written
    assert pb(np.full((468, 2), 3e38, np.float32)) is True  # large but finite
    with pytest.raises(ValueError, match="468"):
        pb(np.zeros((467, 2)))
    with pytest.raises(ValueError, match="float32"):
        PointsBuffer(pos, np.zeros((50, 2)))


# -------------------------------------------------------------------------------------------------- the pull
def _pull(rng, K=9, limit=0.05):
    return LandmarkPull(0.02 * rng.normal(size=(K, 468, 2)), np.full(468, limit) * rng.uniform(0.5, 2.0, 468))


def _remove_plain(pull, landmarks, direction):
    """The pull removal as it was written before its per-frame form (the reference the loop's numbers were
    checked against, md5 of ``lighting.jsonl``): the recurrence's SH basis, allocating numpy expressions."""
    from facelight_torch.face.positions import RIGHT_EYE, LEFT_EYE
    from facelight_torch.light.sh_numpy import sh_columns

    src = np.asarray(landmarks)
    lm = np.array(src, src.dtype if src.dtype in (np.float32, np.float64) else np.float64, copy=True)
    d = np.asarray(direction, np.float64)
    x, y, z = (d / np.sqrt((d * d).sum())).tolist()
    Y = np.array(sh_columns(x, y, z, pull.degree))
    o = (Y @ pull.coefficients.reshape(len(Y), -1).astype(np.float64)).reshape(468, 2)
    n2 = (o * o).sum(1)
    lim2 = pull.limit.astype(np.float64) ** 2
    over = n2 > lim2
    o[over] *= np.sqrt(lim2[over] / n2[over])[:, None]
    eyes = lm[:, :2]
    a, b = (eyes[list(LEFT_EYE)].mean(0) - eyes[list(RIGHT_EYE)].mean(0)).tolist()
    lm[:, :2] -= o @ np.array([[a, b], [-b, a]])
    return lm


@pytest.mark.parametrize("K", [4, 9])
def test_pull_removal_equals_remove_bit_for_bit(K):
    """Varied faces, directions (incl. ones where the clip to ``limit`` acts, and unnormalised ones), dtypes
    (float32 stays float32; float64 and int give float64) and extra columns; against the plain form (to float
    rounding: its normalisation and the SH recurrence differ in the last bit) and the stream form against
    :meth:`LandmarkPull.remove` bit for bit."""
    rng = np.random.default_rng(3)
    pull = _pull(rng, K)
    rm = pull.removal()
    clipped = 0
    for i in range(300):
        dtype, cols = [(np.float32, 2), (np.float64, 2), (np.float32, 3), (np.int64, 2)][i % 4]
        lm = _face(rng, np.float64, cols)
        lm = np.rint(lm).astype(dtype) if dtype == np.int64 else lm.astype(dtype)
        d = _unit(rng) * rng.uniform(0.5, 2.0)
        want = pull.remove(lm, d)
        got = rm(lm, d)
        assert got.dtype == want.dtype and got.shape == want.shape
        assert _bits(got) == _bits(want), i
        ref = _remove_plain(pull, lm, d)
        assert ref.dtype == got.dtype
        np.testing.assert_allclose(got, ref, rtol=1e-6 if dtype == np.float32 else 1e-12, atol=1e-4)
        o = pull.offsets(d)
        clipped += bool((np.hypot(o[:, 0], o[:, 1]) >= pull.limit * (1 - 1e-9)).any())
    assert clipped > 50  # the clip branch was taken (and matched) on many frames


def test_pull_removal_errors_and_own_buffers():
    rng = np.random.default_rng(4)
    pull = _pull(rng)
    a, b = pull.removal(), pull.removal()
    f1, f2 = _face(rng), _face(rng)
    d1, d2 = _unit(rng), _unit(rng)
    r1 = a(f1, d1)
    r2 = b(f2, d2)  # another stream's call does not touch the first stream's result
    assert _bits(r1) == _bits(pull.remove(f1, d1)) and _bits(r2) == _bits(pull.remove(f2, d2))
    assert not np.shares_memory(r1, r2)
    for bad in (np.zeros(3), np.array([np.nan, 0.0, 1.0]), np.zeros(2)):
        with pytest.raises(Exception, match="landmark pull: direction"):
            a(f1, bad)
    with pytest.raises(Exception, match="468"):
        a(np.zeros((10, 2)), d1)
    assert isinstance(a, PullRemoval)


def test_eye_axis_equals_the_difference_of_numpy_means():
    rng = np.random.default_rng(5)
    for i in range(500):
        lm = _face(rng, np.float32 if i % 2 else np.float64, 2 + i % 3 // 2)
        e = lm[:, :2]
        want = (e[list(LEFT_EYE)].mean(0) - e[list(RIGHT_EYE)].mean(0)).tolist()
        assert struct.pack("dd", *eye_axis(lm)) == struct.pack("dd", *want), i


# ------------------------------------------------------------------------------------------------ SH, rotation
def test_scalar_sh_columns_equal_the_recurrence_bit_for_bit():
    from facelight_torch.light.sh_numpy import sh_columns, sh_columns_scalar

    rng = np.random.default_rng(6)
    dirs = [tuple(_unit(rng)) for _ in range(3000)]
    dirs += [(0.0, 0.0, 1.0), (0.0, 0.0, -1.0), (-0.0, 0.0, -1.0), (1.0, -0.0, 0.0), (-0.0, -1.0, -0.0),
             (-1.0, 0.0, 0.0), (0.6, 0.0, -0.8)]
    for d in dirs:
        for L in (0, 1, 2, 3):
            want, got = sh_columns(*d, L), sh_columns_scalar(*d, L)
            assert len(got) == len(want)
            assert struct.pack(f"{len(want)}d", *got) == struct.pack(f"{len(want)}d", *want), (d, L)


def _degree2_rotation_plain(rot, R):
    """The previous Degree2Rotation.__call__ (allocating): the outer product of R^T flattened, flat assignment."""
    a = R.T.ravel()
    aa = a[:, None] * a[None, :]
    D = np.zeros((9, 9))
    D[0, 0] = 1.0
    D.flat[rot._band1] = R.flat[rot._band1_src]
    D.flat[rot._band2] = rot._W @ aa.ravel()
    return D


def test_degree2_rotation_equals_its_plain_form_bit_for_bit():
    from facelight_torch.camera import rotation_from_euler
    from facelight_torch.light.sh_numpy import Degree2Rotation

    rng = np.random.default_rng(7)
    rot, other = Degree2Rotation(), Degree2Rotation()
    for i in range(300):
        R = rotation_from_euler(*rng.uniform(-90, 90, 3))
        if i % 3 == 0:
            R = np.asfortranarray(R)  # another memory layout
        D = rot(R)
        assert _bits(D) == _bits(_degree2_rotation_plain(rot, np.ascontiguousarray(R))), i
        assert other(np.eye(3)) is not D  # each object writes its own matrix


# ------------------------------------------------------------------------------------------------- the filter
def _filter_plain(st):
    """The previous LightFilter.update (a new array per expression), as a closure over its state."""
    from facelight_torch.light.core import luminance
    from facelight_torch.light.temporal import _alpha, _norm, _scale

    S = {"z": None, "dz": None, "logs": 0.0, "dlogs": 0.0, "t_last": None, "t_seen": None, "out": None}

    def reset():
        S.update(z=None, dz=None, logs=0.0, dlogs=0.0, t_last=None, t_seen=None, out=None)

    def value():
        return None if S["out"] is None else S["out"].copy()

    def update(sh, confidence, t):
        ok = sh is not None and confidence is not None and math.isfinite(float(confidence)) and confidence > 0
        if ok:
            x = np.asarray(sh, np.float64)
            if x.ndim == 1:
                x = x[None]
            ok = x.ndim == 2 and x.shape[1] >= 4 and bool(np.all(np.isfinite(x)))
            s = _scale(x) if ok else 0.0
            ok = ok and s > 1e-9
        if not ok:
            if S["t_seen"] is not None and t - S["t_seen"] > st.reset_after_s:
                reset()
            return value()
        if S["z"] is not None and S["z"].shape != x.shape:
            reset()
        z, logs = x / s, math.log(s)
        w = max(float(confidence), st.min_confidence) if confidence < 1 else 1.0
        if S["z"] is None or S["t_last"] is None or t <= S["t_last"]:
            if S["z"] is None:
                S.update(z=z, dz=np.zeros_like(z), logs=logs, dlogs=0.0, t_last=float(t), t_seen=float(t))
                S["out"] = S["z"] * math.exp(S["logs"])
                return value()
            dt = 1.0 / 30.0
        else:
            dt = float(t) - S["t_last"]
        a_d = _alpha(st.d_cutoff, dt)
        dz = (z - S["z"]) / dt
        S["dz"] = S["dz"] + a_d * w * (dz - S["dz"])
        speed = _norm(luminance(S["dz"])[1:4])
        a = _alpha(st.min_cutoff + st.beta * max(0.0, speed - st.speed_deadband), dt) * w
        S["z"] = S["z"] + a * (z - S["z"])
        dl = (logs - S["logs"]) / dt
        S["dlogs"] += a_d * w * (dl - S["dlogs"])
        a_s = _alpha(st.scale_min_cutoff + st.scale_beta * abs(S["dlogs"]), dt) * w
        S["logs"] += a_s * (logs - S["logs"])
        S["t_last"] = S["t_seen"] = float(t)
        S["out"] = S["z"] * math.exp(S["logs"])
        return value()

    return update


def test_light_filter_equals_its_plain_form_bit_for_bit():
    """A varied stream: moving and still lights, confidences below and at 1, missing and non-finite frames, a
    repeated time stamp, a gap that resets, a change of shape (grey, RGB, degree 4); returned arrays are copies."""
    from facelight_torch.light.temporal import LightFilter

    rng = np.random.default_rng(8)
    f = LightFilter()
    plain = _filter_plain(f.settings)
    t, C, K = 0.0, 3, 9
    for i in range(600):
        if i in (150, 300, 450):
            C, K = [(1, 9), (3, 25), (3, 9)][[150, 300, 450].index(i)]
        t += 0.0 if i % 97 == 5 else (1.5 if i % 211 == 7 else rng.uniform(0.02, 0.05))
        sh = rng.normal(size=(C, K)) * 0.2
        sh[:, 0] += 1.0
        sh[:, 3] += 0.8 * math.sin(i / 20)
        conf = [0.9, 1.0, 0.1, 0.0, 0.6][i % 5]
        if i % 41 == 3:
            sh[0, 2] = np.nan
        frame = None if i % 23 == 4 else sh
        got, want = f.update(frame, conf, t), plain(frame, conf, t)
        assert (got is None) == (want is None), i
        if got is not None:
            assert _bits(got) == _bits(want), i
            got[:] = 1e9  # the caller's copy: the filter's state is not changed by it
    assert f.value is not None


# ---------------------------------------------------------------------------- the ONNX model and the light path
@pytest.fixture(scope="module")
def onnx_model():
    from export.runtime import OnnxLightModel
    from facelight_torch.paths import MODELS_DIR

    p = MODELS_DIR / "default.onnx"
    if not p.is_file():
        pytest.skip(f"{p} is not there")
    return OnnxLightModel.load(p, threads=1)


def _demo_face(rng, om):
    """A 480 x 640 BGR frame of smooth shading and noise, and template landmarks placed on it (varied)."""
    from facelight_torch.paths import DATA_DIR

    t = np.load(DATA_DIR / "facemesh_template.npz")["points"][:, :2].astype(np.float64)
    t[:, 1] *= -1
    t = (t - t.min(0)) / np.ptp(t, 0).max()
    s = rng.uniform(180, 260)
    lm = (t * s + rng.uniform([120, 60], [300, 160]) + rng.normal(0, 0.8, t.shape)).astype(np.float32)
    yy, xx = np.mgrid[0:480, 0:640]
    g = 20 + 210 * np.clip((xx - rng.uniform(200, 400)) / rng.choice([-250.0, 250.0]) + 0.5, 0, 1)  # side light
    img = np.clip(g[..., None] * rng.uniform(0.8, 1.1, 3) + rng.normal(0, 4, (480, 640, 3)), 0, 255)
    return img.astype(np.uint8), lm


def _plain(om):
    """The same model, its per-frame points from :meth:`points` (the plain path of ``estimate_image``)."""
    from export.runtime import OnnxLightModel

    class Plain(OnnxLightModel):
        def points(self, landmarks):
            return self.positions.points(landmarks).astype(np.float32)

    return Plain(om.session, om.meta, om.positions, om.path)


def _same(a, b) -> None:
    assert a.usable == b.usable and a.reason == b.reason and a.model == b.model
    assert _bits(a.sh) == _bits(b.sh) and _bits(a.direction) == _bits(b.direction)
    for k in ("intensity", "ambient", "confidence", "rms"):
        x, y = getattr(a, k), getattr(b, k)
        assert struct.pack("d", x) == struct.pack("d", y), k


def test_onnx_estimate_fast_points_equal_the_plain_path(onnx_model):
    """estimate_image with the points written into the bound buffer equals the plain path (points(), copied in),
    frame by frame, with and without a visibility mask, for a grey frame and for missing landmarks; two model
    objects on one session (one_pass) called in turn keep their own buffers."""
    rng = np.random.default_rng(9)
    fast, other, plain = onnx_model.one_pass(), onnx_model.one_pass(), _plain(onnx_model)
    usable = 0
    for i in range(12):
        img, lm = _demo_face(rng, fast)
        vis = rng.random(fast.num_points) > 0.2 if i % 3 == 1 else None
        img2, lm2 = _demo_face(rng, fast)
        a = fast.estimate_image(img, lm, visible=vis)
        b = other.estimate_image(img2, lm2)  # in between: the other object's run
        _same(a, plain.estimate_image(img, lm, visible=vis))
        _same(b, plain.estimate_image(img2, lm2))
        _same(fast.estimate_image(img[..., 1], lm), plain.estimate_image(img[..., 1], lm))
        usable += a.usable
        assert not np.shares_memory(fast._pts, other._pts)
    assert usable >= 6
    bad = lm.copy()
    bad[400, 0] = np.nan
    assert fast.estimate_image(img, bad).reason == plain.estimate_image(img, bad).reason != ""
    assert not fast.estimate_image(img, None).usable


def test_two_light_paths_interleaved_equal_each_alone(onnx_model):
    """Two streams (LightPath objects on one model object and one pull, as two cameras would be) called frame by
    frame in turn give, bit for bit, what each gives alone: the pull removal's and the filter's buffers are each
    stream's own."""
    from facelight_torch.apps.video import LightPath
    from facelight_torch.camera import rotation_from_euler

    m = onnx_model.one_pass()
    pull = onnx_model.pull
    if pull is None:
        pytest.skip("the default model has no landmark pull")
    rng = np.random.default_rng(10)
    streams = [[(*_demo_face(rng, m), rotation_from_euler(*rng.uniform(-20, 20, 3))) for _ in range(8)]
               for _ in range(2)]

    def step(lp, frame, i):
        img, lm, R = frame
        est = lp.estimate(img, lm, R, i / 30.0)
        usable, sh_cam, sh_f, sh_head = lp.filter(est, R, i / 30.0)
        if usable:
            lp.remember(sh_f[:, [3, 1, 2]].mean(0) / np.linalg.norm(sh_f[:, [3, 1, 2]].mean(0)), est)
        return est, sh_f, sh_head

    alone = []
    for s in streams:
        lp = LightPath(m, pull)
        alone.append([step(lp, f, i) for i, f in enumerate(s)])
    lps = [LightPath(m, pull), LightPath(m, pull)]
    pulled = 0
    for i in range(8):
        for k in (0, 1):
            est, sh_f, sh_head = step(lps[k], streams[k][i], i)
            want = alone[k][i]
            _same(est, want[0])
            assert (sh_f is None) == (want[1] is None)
            if sh_f is not None:
                assert _bits(sh_f) == _bits(want[1]) and _bits(sh_head) == _bits(want[2])
            pulled += lps[k].prev_dir is not None
    assert pulled > 4  # the pull removal ran on most frames


def test_light_path_reencodes_around_the_points_as_the_whole_frame(onnx_model):
    """With a gamma table and the ONNX model, LightPath re-encodes only the box of this frame's points grown by
    the largest footprint (``_points_region``) into a buffer whose other pixels are stale (random): the estimate
    equals, bit for bit, the model's on the whole frame re-encoded, also for faces partly outside the frame and
    with a visibility mask (missing points)."""
    import cv2

    from facelight_torch.apps.video import LightPath, _points_region, gamma_lut

    from facelight_torch.light.temporal import FilterSettings

    m = onnx_model.one_pass()
    lut = gamma_lut(2.2, 1.0)
    lp = LightPath(m, None, lut=lut, filter_settings=FilterSettings(broad_hold_s=0.0, broad_fade_s=0.0))  # no gate
    assert lp._by_points
    lp._lut_frame = np.random.default_rng(0).integers(0, 256, (480, 640, 3), np.uint8)
    rng = np.random.default_rng(11)
    for i in range(10):
        img, lm = _demo_face(rng, m)
        if i % 3 == 2:
            lm = lm + np.float32(rng.choice([-1, 1]) * rng.uniform(150, 250))  # partly outside the frame
        vis = rng.random(m.num_points) > 0.3 if i % 2 else None
        want = m.estimate_image(cv2.LUT(img, lut), lm, visible=vis)
        got = lp.estimate(img, lm, np.eye(3), i / 30.0, visible=vis)
        _same(got, want)
        rr, cc = _points_region(m._pts, lp._reach, 480, 640)
        assert (rr.stop - rr.start) * (cc.stop - cc.start) < 480 * 640  # a part of the frame
    assert _points_region(np.full((5, 2), np.nan, np.float32), 0.1, 480, 640) == (slice(0, 0), slice(0, 0))
    with pytest.raises(ValueError, match="one-pass"):
        onnx_model.estimate_image(img, lm, prepare_image=lambda p: img)
