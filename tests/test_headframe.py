"""Head-frame lights (facelight_torch.light.headframe)."""
from __future__ import annotations

import numpy as np
import pytest

from facelight_torch.errors import InputError
from facelight_torch.light.headframe import FOCAL_PER_SIZE, head_rotation, rotate_sh_np, to_camera_frame
from facelight_torch.light.sh import sh_basis_np


def _rot(yaw, pitch, roll):
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("yxz", [yaw, pitch, roll], degrees=True).as_matrix()


def test_rotating_a_delta_light_equals_the_light_from_the_rotated_direction():
    R = _rot(25, -12, 5)
    d = np.array([[0.3, 0.5, 0.81]])
    d /= np.linalg.norm(d)
    for L in (1, 2, 4):
        assert np.allclose(rotate_sh_np(sh_basis_np(d, L), R), sh_basis_np(d @ R.T, L), atol=1e-10)


def test_head_rotation_recovers_a_known_pose_from_projected_template_points():
    from facelight_torch.face.tracking import Camera, load_template

    W, H = 168, 192
    cam = Camera.for_frame(W, H, focal=FOCAL_PER_SIZE * max(W, H))
    R = _rot(10, -8, 3)
    t = np.array([0.0, 0.0, -FOCAL_PER_SIZE * 420.0])
    pts = cam.project(load_template().astype(np.float64) @ R.T + t)
    Rh = head_rotation(np.c_[pts, np.zeros(len(pts))], W, H)
    ang = np.degrees(np.arccos(np.clip((np.trace(Rh.T @ R) - 1) / 2, -1, 1)))
    assert ang < 0.5


def test_to_camera_frame_turns_sh_and_direction():
    from facelight_torch.light.estimator import Estimate

    d = np.array([0.0, 0.0, 1.0])
    e = Estimate(sh_basis_np(d[None], 2), d, 1.0, 0.1, 0.9, True, model="single")
    R = _rot(90, 0, 0)
    c = to_camera_frame(e, R)
    assert np.allclose(c.direction, R @ d) and np.allclose(c.sh, sh_basis_np((R @ d)[None], 2), atol=1e-10)
    assert c.model == "single" and c.confidence == 0.9
    bad = Estimate(np.zeros((1, 9)), np.zeros(3), 0, 0, 0, False, "no face")
    assert to_camera_frame(bad, R) is bad


def test_bad_landmarks_are_a_clear_error():
    with pytest.raises(InputError, match="468"):
        head_rotation(np.zeros((10, 2)), 100, 100)
    lm = np.full((468, 2), np.nan)
    with pytest.raises(InputError, match="finite"):
        head_rotation(lm, 100, 100)
