"""The light in the right frame: the estimator's light is in the head frame and the caller turns it into the
camera frame with the tracked pose (the ONNX graph takes no pose); on renders by a plain pyrender path, a light
fixed in the camera frame gives the same camera-frame estimate whichever way the head is turned."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

warnings.filterwarnings("ignore", category=DeprecationWarning)


def _random_rotation(seed: int) -> np.ndarray:
    q = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))[0]
    return q * np.sign(np.linalg.det(q))


def test_rotate_sh_np_matches_torch_and_turns_band1_as_a_vector() -> None:
    from facelight_torch.light.sh import rotate_sh, rotate_sh_np
    from facelight_torch.light.temporal import direction_of

    sh = np.random.default_rng(1).normal(size=(3, 25))
    for seed in range(3):
        R = _random_rotation(seed)
        got = rotate_sh_np(sh, R)
        np.testing.assert_allclose(got, rotate_sh(torch.tensor(sh), torch.tensor(R)).numpy(), atol=1e-10)
        # band 1 is (y, z, x) times a constant: it turns like a direction (independent of the SH code)
        np.testing.assert_allclose(got[:, [3, 1, 2]], sh[:, [3, 1, 2]] @ R.T, atol=1e-10)
        np.testing.assert_allclose(direction_of(got[:, :9]), R @ direction_of(sh[:, :9]), atol=1e-9)
    with pytest.raises(ValueError, match="R"):
        rotate_sh_np(sh, np.eye(4))


def test_onnx_head_frame_light_rotated_by_the_caller_matches_torch() -> None:
    """The exported graph and the PyTorch module give the same head-frame light; rotated by the caller (numpy)
    it is the torch-rotated camera-frame light."""
    import onnxruntime as ort

    from export.wrapper import export_estimator_bytes, export_module
    from facelight_torch.light.estimator import EstimatorSettings
    from facelight_torch.light.model import FaceLightModel, default_model_path
    from facelight_torch.light.sh import rotate_sh, rotate_sh_np

    base = FaceLightModel.load(default_model_path())
    keep = np.arange(0, base.num_points, 10)
    s = EstimatorSettings(**{**base.settings.__dict__, "directions": 128})
    m = FaceLightModel(base.positions.subset(keep), base.T[keep], s, base.gamma, base.footprint, {"name": "small"},
                       None, base.eye_per_spread)
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    sess = ort.InferenceSession(export_estimator_bytes(m), so, providers=["CPUExecutionProvider"])
    est = export_module(m)
    rng = np.random.default_rng(4)
    img = rng.integers(40, 220, (120, 110, 3), dtype=np.uint8)
    pts = rng.uniform(10, 100, (m.num_points, 2)).astype(np.float32)
    names = [o.name for o in sess.get_outputs()]
    o = dict(zip(names, sess.run(None, {"image": img, "points": pts})))
    with torch.inference_mode():
        t = est(torch.from_numpy(img), torch.from_numpy(pts))
    np.testing.assert_allclose(o["sh"], t["sh"].numpy(), rtol=1e-4, atol=1e-5)
    R = _random_rotation(7)
    cam_onnx = rotate_sh_np(o["sh"].astype(np.float64), R)
    cam_torch = rotate_sh(t["sh"].double(), torch.tensor(R)).numpy()
    np.testing.assert_allclose(cam_onnx, cam_torch, rtol=1e-4, atol=1e-5)


def test_camera_fixed_light_same_estimate_at_yaw_0_and_30(sfm_dir) -> None:
    """Plain pyrender (default material), the SFM mean, a light fixed in the camera frame: the camera-frame
    estimate at yaw -30 and +30 is within TOL of the yaw-0 one, while the head-frame estimate (what the loop
    reported before) turns with the head. TOL from the measured noise: camera-frame changes of 4-11 deg for these
    lights and 5-14 deg over four lights with the SFM-mean template, 1.8-7.9 deg with the canonical one
    (``-s`` prints them), head-frame changes 24-35 deg."""
    import pyrender

    from facelight_torch.apps.evaluate_poses import PlainScene
    from facelight_torch.face.head_frame import sfm_pose
    from facelight_torch.face.tracking import HeadTracker, rotation_from_euler
    from facelight_torch.light.model import FaceLightModel, default_model_path
    from facelight_torch.light.sh import azel_to_direction, rotate_sh_np
    from facelight_torch.light.temporal import direction_of
    from facelight_torch.render.compositor import release_offscreen
    from facelight_torch.synth.facemodel import FaceModel

    import cv2

    from facelight_torch.apps.evaluate_poses import PYRENDER_GAMMA
    from facelight_torch.apps.video import gamma_lut

    TOL = 15.0
    fm = FaceModel.load()
    model = FaceLightModel.load(default_model_path())
    lut = gamma_lut(PYRENDER_GAMMA, model.gamma)
    r = pyrender.OffscreenRenderer(640, 480)
    tr = HeadTracker()
    try:
        scene = PlainScene(r, fm.mean, fm.triangles, focal=640.0)
        for az, el in ((-25.0, 15.0), (30.0, 5.0)):
            d_true = azel_to_direction(az, el).numpy().astype(np.float64)
            cam, head = {}, {}
            for yaw in (-30.0, 0.0, 30.0):  # in order, as a head turning in a video
                img = scene.render(sfm_pose(rotation_from_euler(yaw, 0.0)), np.array([0.0, 0.0, -600.0]), d_true)
                for _ in range(5):  # a still head: the tracking ROI settles
                    res = tr.update(img)
                assert res is not None, (az, yaw)
                e = model.estimate_image(cv2.LUT(img, lut), res.landmarks)
                assert e.usable, (az, yaw)
                head[yaw] = direction_of(np.asarray(e.sh)[:, :9])
                cam[yaw] = direction_of(rotate_sh_np(np.asarray(e.sh, np.float64)[:, :9], res.rotation))
            ang = lambda a, b: float(np.degrees(np.arccos(np.clip(a @ b, -1, 1))))  # noqa: E731
            d_cam = [ang(cam[y], cam[0.0]) for y in (-30.0, 30.0)]
            d_head = [ang(head[y], head[0.0]) for y in (-30.0, 30.0)]
            print(f"light az {az} el {el}: camera-frame change {np.round(d_cam, 1)}, head-frame {np.round(d_head, 1)}")
            assert max(d_cam) < TOL, (az, d_cam)
            assert min(d_head) > max(d_cam) + 10.0, (az, d_head, d_cam)  # the old frame error is visible here
    finally:
        tr.close()
        release_offscreen(r)


def test_evaluate_poses_command_writes_its_outputs(sfm_dir, tmp_path, monkeypatch) -> None:
    """``facelight evaluate poses`` end to end on a 1 x 1 x 1 grid (the command's own code path: model loading,
    the plain-pyrender render, tracking, the tables and files; the full grid is a benchmark)."""
    import argparse
    import json

    import facelight_torch.apps.evaluate_poses as ep

    full = ep.evaluate_poses
    monkeypatch.setattr(ep, "evaluate_poses", lambda model, **kw: full(model, yaws=(0.0,), pitches=(0.0,),
                                                                       lights=((23.0, 17.0),), **kw))
    args = argparse.Namespace(out=str(tmp_path / "poses"), model=None, identities=1, quiet=True, visibility=False,
                              shadows=False)
    assert ep.run(args) == 0
    res = json.loads((tmp_path / "poses" / "poses.json").read_text())
    assert res["all"]["images"] == 1 and (tmp_path / "poses" / "poses.md").is_file()
    assert res["shadows"] is False


def test_plain_scene_shadows_darken_the_far_side_of_the_nose(sfm_dir) -> None:
    """``evaluate poses --shadows``: with pyrender's directional shadow map a light from the side leaves a cast
    shadow (the nose's on the far cheek): pixels turn darker, and none of them lighter than the speckle of the
    shadow map; without the flag the render is pyrender's shadowless one."""
    import pyrender

    from facelight_torch.apps.evaluate_poses import PlainScene
    from facelight_torch.face.head_frame import sfm_pose
    from facelight_torch.render.compositor import release_offscreen
    from facelight_torch.synth.facemodel import FaceModel

    fm = FaceModel.load()
    r = pyrender.OffscreenRenderer(640, 480)
    try:
        d = np.array([0.8, 0.1, 0.6]) / np.linalg.norm([0.8, 0.1, 0.6])
        plain, shadowed = (PlainScene(r, fm.mean, fm.triangles, 640.0, shadows=s).render(
            sfm_pose(np.eye(3)), np.array([0.0, 0.0, -600.0]), d).astype(int) for s in (False, True))
    finally:
        release_offscreen(r)
    diff = (shadowed - plain).max(axis=2), (shadowed - plain).min(axis=2)
    assert (diff[1] < -20).sum() > 300  # a cast shadow: hundreds of pixels darker
    assert (diff[0] > 20).sum() == 0  # a shadow only takes light away


def test_lightscore_scores_in_the_camera_frame_of_its_unrotated_sfm_faces() -> None:
    """lightscore's renders place the SFM mesh unrotated, so the camera frame is the SFM frame and a light at
    camera direction d has head-frame direction HEAD_FROM_SFM @ d (CONVENTIONS.md); the estimate (head frame) must
    come back as the camera-frame light, sh and direction, before it is compared with the scene's lights."""
    from facelight_torch.apps.lightscore import camera_frame_estimate
    from facelight_torch.face.head_frame import head_from_sfm
    from facelight_torch.light.core import Estimate
    from facelight_torch.light.sh import sh_basis_np

    d_cam = np.array([0.5, 0.4, 0.7]) / np.linalg.norm([0.5, 0.4, 0.7])
    d_head = head_from_sfm() @ d_cam
    assert np.degrees(np.arccos(np.clip(d_head @ d_cam, -1, 1))) > 5.0  # the two frames differ: the test can fail
    sh_head = np.repeat(sh_basis_np(d_head[None], 2), 3, 0)
    est = Estimate(sh_head, d_head, 1.0, 0.0, 0.9, True, model="single")
    sh_cam, direction = camera_frame_estimate(est)
    np.testing.assert_allclose(sh_cam, np.repeat(sh_basis_np(d_cam[None], 2), 3, 0), atol=1e-12)
    np.testing.assert_allclose(direction, d_cam, atol=1e-12)


def test_lightscore_reports_a_missing_model_file_in_one_line(tmp_path, capsys):
    from facelight_torch.apps.lightscore import main

    missing = tmp_path / "nope.npz"
    assert main(["--model", str(missing), "--scenes", "1"]) == 2
    err = capsys.readouterr().err
    assert "lightscore: error:" in err and str(missing) in err and "Traceback" not in err
