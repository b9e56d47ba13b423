"""The per-subject frame analysis (train/subject_frames.py): the best rotation and the joint shape + pose fit
against known rotations and a known SFM shape (the generating parameters are the reference)."""
from __future__ import annotations

import numpy as np
import pytest

from facelight_torch.camera import Camera, rotation_angle_deg, rotation_from_euler
from facelight_torch.errors import InputError


def test_best_rotation_recovers_a_known_turn_through_noise() -> None:
    from train.subject_frames import best_rotation

    rng = np.random.default_rng(3)
    Q = rotation_from_euler(4.0, -6.0, 3.0)
    v = rng.normal(size=(64, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    noisy = v @ Q.T + rng.normal(scale=0.02, size=v.shape)
    assert rotation_angle_deg(best_rotation(v, noisy) @ Q.T) < 0.5
    with pytest.raises(InputError, match="estimates and truth"):
        best_rotation(v, noisy[:10])


def test_fit_shape_pose_recovers_shape_and_poses(sfm_dir) -> None:
    """Landmarks projected from an SFM identity (10 known coefficients) at three known poses: the fit returns
    the poses and the coefficients; the pose-only fit of the mean face cannot explain them as well."""
    from train.subject_frames import _landmark_basis, fit_shape_pose

    mean, basis = _landmark_basis(10)
    a = np.random.default_rng(0).normal(scale=0.8, size=10)
    face = mean + basis @ a
    cam = Camera.for_frame(640, 480)
    poses = [rotation_from_euler(*e) for e in ((0.0, -6.0, 0.0), (15.0, 2.0, -3.0), (-10.0, -12.0, 4.0))]
    t = np.array([5.0, -10.0, -650.0])
    lm = np.stack([cam.project(face @ R.T + t) for R in poses])
    R_fit, a_fit, rms = fit_shape_pose(lm, cam, mean, basis, prior=1e-8)
    for R, Rf in zip(poses, R_fit):
        assert rotation_angle_deg(Rf @ R.T) < 0.05
    np.testing.assert_allclose(a_fit, a, atol=0.02)
    assert rms < 0.01
    R0, _, rms0 = fit_shape_pose(lm, cam, mean, basis[:, :, :0])
    assert rms0 > 10 * max(rms, 1e-3)
    with pytest.raises(InputError, match="must agree"):
        fit_shape_pose(lm[:, :100], cam, mean, basis)
