"""A view set (light/view_set.py): the viewing angle against closed forms, the weight's shape, the blend against
a light built by hand from its directions, the bundled set's members at the two ends of its range, the video
loop handing it the head pose, the manifest's errors, and its ONNX export against the numpy set."""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from facelight_torch.camera import rotation_from_euler, view_angle_deg
from facelight_torch.errors import InputError, ModelFileError
from facelight_torch.light.core import C1, Estimate, angle_deg
from facelight_torch.light.view_set import (ViewRange, ViewSetModel, blend_estimates, estimate_at_pose,
                                            view_weight)

MODELS = Path(__file__).resolve().parents[1] / "models"
MANIFEST = MODELS / "default_views.json"


# ------------------------------------------------------------------ the viewing angle and the weight
@pytest.mark.parametrize("yaw,pitch,roll", [(0, 0, 0), (20, 0, 0), (-35, 0, 40), (0, -15, 0), (30, 15, -10),
                                            (-45, -15, 5)])
def test_view_angle_is_the_angle_between_the_face_and_camera_axes(yaw, pitch, roll):
    # R = Rz Ry Rx: the face's z axis ends at (cos p sin y, -sin p, cos p cos y) before the roll, which keeps its z
    want = math.degrees(math.acos(math.cos(math.radians(yaw)) * math.cos(math.radians(pitch))))
    assert float(view_angle_deg(rotation_from_euler(yaw, pitch, roll))) == pytest.approx(want, abs=1e-9)


def test_view_angle_of_a_stack_and_a_bad_shape():
    R = np.stack([rotation_from_euler(a, 0.0) for a in (0.0, 10.0, 90.0)])
    np.testing.assert_allclose(view_angle_deg(R), [0.0, 10.0, 90.0], atol=1e-9)
    with pytest.raises(InputError, match=r"\(4,\)"):
        view_angle_deg(np.zeros(4))


def test_weight_is_one_then_a_smooth_fall_to_zero():
    a = np.linspace(0.0, 20.0, 2001)
    w = np.array([view_weight(x, 5.0, 11.0) for x in a])
    assert np.all(w[a <= 5.0] == 1.0) and np.all(w[a >= 11.0] == 0.0)
    assert np.all(np.diff(w) <= 0.0)  # monotone
    assert np.abs(np.diff(w)).max() < 0.003  # continuous: no jump larger than the grid step allows
    assert view_weight(8.0, 5.0, 11.0) == pytest.approx(0.5)
    assert view_weight(4.9, 5.0, 5.0) == 1.0 and view_weight(5.1, 5.0, 5.0) == 0.0  # equal ends: a step
    with pytest.raises(InputError, match="nan"):
        view_weight(float("nan"), 5.0, 11.0)


@pytest.mark.parametrize("full,zero", [(-1.0, 5.0), (6.0, 5.0), (5.0, 95.0), (float("nan"), 5.0)])
def test_bad_ranges_are_named(full, zero):
    with pytest.raises(InputError, match="full_deg"):
        ViewRange(full, zero)


def test_range_from_training_views_is_their_median_and_largest():
    assert ViewRange.from_training_views(np.array([3.0, 1.0, 9.0, 4.0, 2.0])) == ViewRange(3.0, 9.0)
    with pytest.raises(InputError, match="NaN"):
        ViewRange.from_training_views(np.array([1.0, np.nan]))
    with pytest.raises(InputError):
        ViewRange.from_training_views(np.array([]))


# ------------------------------------------------------------------ the blend
def _single(direction, strength: float, ambient: float, K: int, conf: float = 0.8) -> Estimate:
    """A grey estimate of ambient + one light: band 0 ``ambient``, band 1 ``strength C1 d`` (order y, z, x)."""
    d = np.asarray(direction, np.float64) / np.linalg.norm(direction)
    sh = np.zeros((1, K))
    sh[0, 0] = ambient
    sh[0, 1:4] = strength * C1 * np.array([d[1], d[2], d[0]])
    return Estimate(sh, d, strength, ambient, conf, True, "", "single")


@pytest.mark.parametrize("w", [0.25, 0.5, 0.9])
def test_blend_is_the_weighted_light_of_the_two(w):
    near = _single([1.0, 0.2, 0.5], 2.0, 0.5, 49, 0.9)
    far = _single([-0.3, 0.6, 1.0], 1.0, 0.3, 25, 0.5)
    e = blend_estimates(near, far, w)
    # by hand: the dominant part of w s1 d1 + (1 - w) s2 d2, the ambient and confidence blended
    v = w * 2.0 * near.direction + (1 - w) * 1.0 * far.direction
    assert angle_deg(e.direction, v / np.linalg.norm(v)) < 1e-6
    assert e.intensity == pytest.approx(np.linalg.norm(v))
    assert e.ambient == pytest.approx(w * 0.5 + (1 - w) * 0.3)
    assert e.confidence == pytest.approx(w * 0.9 + (1 - w) * 0.5)
    assert e.sh.shape == (1, 49) and e.usable
    assert e.model == "single"


def test_blend_pads_and_keeps_bands_beyond_the_lower_degree():
    near = _single([0.0, 0.0, 1.0], 1.0, 0.4, 49)
    near.sh[0, 30] = 0.2  # a band-5 coefficient only the degree-6 member has
    far = _single([0.0, 0.0, 1.0], 1.0, 0.4, 25)
    e = blend_estimates(near, far, 0.5)
    assert e.sh[0, 30] == pytest.approx(0.1)
    assert blend_estimates(near, far, 0.0).sh.shape == (1, 49)
    np.testing.assert_array_equal(blend_estimates(near, far, 0.0).sh[0, :25], far.sh[0])
    np.testing.assert_array_equal(blend_estimates(near, far, 0.0).sh[0, 25:], 0.0)
    assert blend_estimates(near, far, 1.0) is near


def test_an_unusable_member_leaves_the_other():
    good = _single([0.3, 0.3, 1.0], 1.0, 0.4, 25)
    bad = Estimate.unusable(1, 49, "face too dark")
    for w in (0.2, 0.8):
        e = blend_estimates(bad, good, w)
        assert e.usable and np.allclose(e.direction, good.direction) and e.sh.shape == (1, 49)
    e = blend_estimates(bad, Estimate.unusable(1, 25, "too few valid positions"), 0.7)
    assert not e.usable and e.reason == "face too dark"
    with pytest.raises(InputError, match="1.5"):
        blend_estimates(good, good, 1.5)


def test_a_nearly_ambient_blend_reports_the_prior():
    a = _single([1.0, 0.0, 0.0], 0.05, 1.0, 25)
    b = _single([-1.0, 0.0, 0.2], 0.05, 1.0, 25)
    e = blend_estimates(a, b, 0.5, prior=[0.0, 0.8, -0.6])
    np.testing.assert_allclose(e.direction, [0.0, 0.8, -0.6])


# ------------------------------------------------------------------ the bundled set on a real frame
@pytest.fixture(scope="module")
def bundled():
    from facelight_torch.light.core import load_model

    vs = load_model(MANIFEST)
    assert isinstance(vs, ViewSetModel)
    return vs


@pytest.fixture(scope="module")
def demo_face():
    from export.runtime import _DEMO_POSE, _demo_input

    frame, lm, _ = _demo_input()
    return frame, lm, _DEMO_POSE[0].copy()


def test_bundled_set_is_degree_6_near_and_the_default_far(bundled):
    from facelight_torch.light.model import FaceLightModel

    assert bundled.near.degree == 6 and bundled.far.degree == 4 and bundled.degree == 6
    np.testing.assert_array_equal(bundled.far.T, FaceLightModel.load(MODELS / "default.npz").T)
    assert 0.0 < bundled.views.full_deg < bundled.views.zero_deg < 15.0
    assert bundled.positions is not None and bundled.pull is not None  # shared by the two members
    # each member carries its own lobes-light offset (train/broad_offset.py): without one auto's broad light on
    # environments was 27 % better than single for the degree-6 member instead of 52-60 % (lightscore seed 0)
    for m in (bundled.near, bundled.far):
        assert m.settings.lobe_offset is not None and m.settings.directionless_direction is not None


def test_members_alone_at_the_ends_and_blended_between(bundled, demo_face):
    frame, lm, _ = demo_face
    near = bundled.near.estimate_image(frame, lm)
    far = bundled.far.estimate_image(frame, lm)
    v = bundled.views
    e0 = bundled.estimate_image(frame, lm, rotation=rotation_from_euler(0.5 * v.full_deg, 0.0))
    np.testing.assert_array_equal(e0.sh, near.sh)
    e1 = bundled.estimate_image(frame, lm, rotation=rotation_from_euler(0.0, v.zero_deg + 2.0))
    np.testing.assert_array_equal(e1.sh[:, :25], far.sh)
    # across the range the light moves from the near member's toward the far one's, without a jump
    gap = float(angle_deg(near.direction, far.direction))
    prev = 0.0
    for a in np.linspace(v.full_deg, v.zero_deg, 9):
        e = bundled.estimate_image(frame, lm, rotation=rotation_from_euler(float(a), 0.0))
        to_near = float(angle_deg(e.direction, near.direction))
        assert prev - 1e-6 <= to_near <= gap + 1e-6
        prev = to_near
    assert prev == pytest.approx(gap, abs=1e-6)


def test_no_pose_is_frontal_and_other_models_ignore_it(bundled, demo_face):
    frame, lm, R = demo_face
    np.testing.assert_array_equal(bundled.estimate_image(frame, lm).sh, bundled.near.estimate_image(frame, lm).sh)
    far = bundled.far
    np.testing.assert_array_equal(estimate_at_pose(far, frame, lm, R).sh, far.estimate_image(frame, lm).sh)


def test_the_video_loop_hands_the_set_its_head_pose(bundled, demo_face):
    from facelight_torch.apps.video import LightPath

    frame, lm, _ = demo_face
    R = rotation_from_euler(0.5 * (bundled.views.full_deg + bundled.views.zero_deg), 0.0)
    got = LightPath(bundled.one_pass()).estimate(frame, lm, R, 0.0)
    want = bundled.one_pass().estimate_image(frame, lm, rotation=R)
    np.testing.assert_array_equal(got.sh, want.sh)
    seen = []

    class Recorder:  # a view-dependent model that records the pose it is given
        view_dependent, degree, meta = True, 4, {}

        def estimate_image(self, image, landmarks, visible=None, rotation=None):
            seen.append(rotation)
            return Estimate.unusable(3, 25, "no face")

    LightPath(Recorder()).estimate(frame, lm, R, 0.0)
    assert seen and seen[0] is R


# ------------------------------------------------------------------ the manifest
def _copy_set(tmp_path: Path) -> Path:
    for f in ("default_near.npz", "default.npz"):
        shutil.copy(MODELS / f, tmp_path / f)
    doc = json.loads(MANIFEST.read_text())
    (tmp_path / "v.json").write_text(json.dumps(doc))
    return tmp_path / "v.json"


def test_manifest_round_trip_and_relative_members(tmp_path, bundled):
    p = bundled.save(tmp_path / "again.json", MODELS / "default_near.npz", MODELS / "default.npz")
    back = ViewSetModel.load(p)
    assert back.views == bundled.views and back.meta == bundled.meta
    m = _copy_set(tmp_path)
    assert json.loads(m.read_text())["near"] == "default_near.npz"  # relative to the manifest's folder
    assert ViewSetModel.load(m).near.degree == 6


@pytest.mark.parametrize("edit,match", [
    (lambda d: d.update(facelight_view_set=2), "format 1"),
    (lambda d: d.update(extra=1), "unknown manifest keys"),
    (lambda d: d.update(near="missing.npz"), "missing.npz not found"),
    (lambda d: d.update(near="v.json"), "itself a view set"),
    (lambda d: d.update(zero_weight_deg=1.0), "full_deg"),
    (lambda d: d.pop("far"), "bad view-set manifest"),
])
def test_bad_manifests_are_named(tmp_path, edit, match):
    m = _copy_set(tmp_path)
    doc = json.loads(m.read_text())
    edit(doc)
    m.write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match=match) as e:
        ViewSetModel.load(m)
    assert str(m) in str(e.value)


def test_unreadable_manifest_and_member_gamma_mismatch(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ModelFileError, match="not a view-set manifest"):
        ViewSetModel.load(bad)
    from facelight_torch.light.model import FaceLightModel

    m = FaceLightModel.load(MODELS / "default.npz")
    m2 = FaceLightModel(m.positions, m.T, m.settings, 2.2, m.footprint, dict(m.meta), m.position_weights,
                        m.eye_per_spread, m.pull)
    with pytest.raises(InputError, match="gamma"):
        ViewSetModel(m, m2, ViewRange(5.0, 10.0))
    with pytest.raises(TypeError, match="near"):
        ViewSetModel("model.npz", m, ViewRange(5.0, 10.0))


def test_a_failed_save_keeps_the_earlier_manifest(tmp_path, bundled):
    p = bundled.save(tmp_path / "v.json", MODELS / "default_near.npz", MODELS / "default.npz")
    before = p.read_bytes()
    with pytest.raises(InputError, match="not found"):
        bundled.save(p, tmp_path / "gone.npz", MODELS / "default.npz")
    assert p.read_bytes() == before
    with pytest.raises(InputError, match=".json"):
        bundled.save(tmp_path / "v.txt", MODELS / "default_near.npz", MODELS / "default.npz")


# ------------------------------------------------------------------ ONNX
def test_bundled_onnx_set_matches_the_numpy_set(demo_face):
    """The bundled ONNX view set (the video loop's default) against the .npz set with the solver it was exported
    with, at poses where the near member is alone, blended and absent: onnxruntime against numpy."""
    from facelight_torch.light.core import load_model

    onnx_set = load_model(MODELS / "default_views.onnx.json")
    npz_set = load_model(MANIFEST)
    solver = onnx_set.far.meta["settings"]["solver"]
    npz_set = ViewSetModel(npz_set.near.with_settings(solver=solver), npz_set.far.with_settings(solver=solver),
                           npz_set.views)
    assert onnx_set.views == npz_set.views
    frame, lm, _ = demo_face
    v = npz_set.views
    for a in (0.0, 0.5 * (v.full_deg + v.zero_deg), v.zero_deg + 3.0):
        R = rotation_from_euler(a, 0.0)
        x = onnx_set.one_pass().estimate_image(frame, lm, rotation=R)
        y = npz_set.one_pass().estimate_image(frame, lm, rotation=R)
        assert x.usable and y.usable
        np.testing.assert_allclose(x.sh, y.sh, rtol=1e-4, atol=1e-5)


def test_view_set_export_writes_nothing_on_a_bad_output(tmp_path):
    from facelight_torch.errors import FacelightError
    from export.cli import export_model

    with pytest.raises(FacelightError, match=r"\.json"):
        export_model(MANIFEST, tmp_path / "set.onnx")
    assert not any(tmp_path.iterdir())


def test_auto_single_lights_are_blended_too():
    """auto's single light beside its broad one (the video loop's BroadGate subtracts it from the light): the
    members' single lights blended, padded like the light."""
    far_single = _single([0.0, 0.0, 1.0], 1.0, 0.3, 25)
    far = _single([0.0, 0.3, 1.0], 0.8, 0.5, 25)
    far.single, far.model = far_single, "smooth"
    near = _single([0.2, 0.0, 1.0], 1.0, 0.3, 49)
    for w in (0.0, 0.3, 0.7):
        e = blend_estimates(near, far, w)
        assert e.single is not None and e.single.sh.shape == e.sh.shape == (1, 49)
        v = w * near.direction + (1 - w) * far_single.direction
        assert angle_deg(e.single.direction, v / np.linalg.norm(v)) < 1e-6


def test_the_video_loop_defaults_to_the_onnx_view_set(tmp_path, monkeypatch):
    from facelight_torch.apps import video

    model, path, notes = video.resolve_model(None)
    assert path.name == "default_views.onnx.json" and isinstance(model, ViewSetModel) and not notes
    assert type(model.near).__name__ == "OnnxLightModel" and model.near.degree == 6
    # a manifest that does not load is skipped with a note naming it, the next default taken
    bad = tmp_path / "default_views.onnx.json"
    bad.write_text("{}")
    monkeypatch.setattr(video, "MODELS_DIR", tmp_path)
    model, path, notes = video.resolve_model(None)
    assert path.name != "default_views.onnx.json" and any("default_views.onnx.json" in n for n in notes)
