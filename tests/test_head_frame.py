"""The calibrated head frame: conversions, and real frontal faces (yaleB-poses P00) read frontal."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from facelight_torch.config import shared_dir
from facelight_torch.errors import InputError


def test_conversions_invert_and_match_rotate_sh() -> None:
    from facelight_torch.face.head_frame import HEAD_FROM_SFM, head_points, head_pose, sfm_pose, sh_sfm_from_head
    from facelight_torch.light.sh import optimal_linear_direction, project_directional

    R = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    np.testing.assert_allclose(head_pose(sfm_pose(R)), R, atol=1e-12)
    # a point: head -> camera with the head pose equals SFM -> camera with the SFM pose
    x = np.array([[10.0, -20.0, 60.0]])
    np.testing.assert_allclose(head_points(x) @ R.T, x @ sfm_pose(R).T, atol=1e-9)
    # a light along head +z is, in the SFM frame, along HEAD_FROM_SFM^T z (independent: a directional SH)
    d_sfm = HEAD_FROM_SFM.T @ np.array([0.0, 0.0, 1.0])
    e_head = project_directional(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), 4).numpy()
    e_sfm = sh_sfm_from_head(e_head)
    ref = project_directional(torch.tensor(d_sfm), 4).numpy()
    np.testing.assert_allclose(e_sfm, ref, atol=1e-9)
    assert np.allclose(optimal_linear_direction(torch.tensor(e_sfm)).numpy(), d_sfm)
    with pytest.raises(InputError, match="rotation"):
        head_pose(np.eye(2))
    with pytest.raises(InputError, match="K"):
        sh_sfm_from_head(np.zeros(7))


def test_real_frontal_faces_read_frontal(sfm_dir) -> None:
    """yaleB-poses (real photographs, not made by the project): P00 frontal within 5 deg in yaw and pitch."""
    from facelight_torch.face.head_frame import measure_yale_poses

    d = shared_dir() / "data" / "yaleB-poses"
    if not any(d.glob("*_P00*.pgm")):
        pytest.skip(f"yaleB-poses not found at {d}")
    m = measure_yale_poses(d, verbose=False)
    e = np.asarray(m["head_p00_mean_deg"])
    assert abs(e[0]) <= 5.0 and abs(e[1]) <= 5.0, e
    # other camera positions are turned away from P00 (Yale B: 12 deg; see the report for the measured figures)
    assert all(v["angle_deg"] > 3.0 for v in m["relative"].values())
