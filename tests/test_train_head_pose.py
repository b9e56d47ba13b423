"""Training in the head frame: per-subject Yale head rotations relative to the mean subject pose."""
from __future__ import annotations

import numpy as np
import pytest

from facelight_torch.errors import InputError


def test_relative_rotations_from_projected_template() -> None:
    """Landmarks made by projecting the head-frame template at known poses (not the PnP code) give back the
    known rotations relative to their mean; images of one subject share one rotation."""
    from facelight_torch.face.head_frame import head_points
    from facelight_torch.face.tracking import Camera, load_template, rotation_from_euler
    from train.head_pose import CROP_FOCAL, mean_rotation, yale_head_rotations

    tpl = head_points(load_template())
    cam = Camera.for_frame(168, 192, CROP_FOCAL)
    poses = {"a": (6.0, 4.0, 1.0), "b": (-4.0, -7.0, 0.0), "c": (0.0, 3.0, -2.0)}
    lm, person, truth = [], [], {}
    for s, ang in poses.items():
        R = rotation_from_euler(*ang)
        truth[s] = R
        uv = cam.project(tpl @ R.T + np.array([0.0, 0.0, -900.0]))
        for _ in range(2):
            lm.append(uv)
            person.append(s)
    Rs, stats = yale_head_rotations(np.asarray(lm), np.asarray(person))
    M = mean_rotation(np.stack(list(truth.values())))
    for i, s in enumerate(person):
        np.testing.assert_allclose(Rs[i], truth[s] @ M.T, atol=2e-3)
    assert stats["subjects"] == 3
    # the chordal mean of a rotation and its inverse is the identity
    R = rotation_from_euler(20.0, 0.0)
    np.testing.assert_allclose(mean_rotation(np.stack([R, R.T])), np.eye(3), atol=1e-12)
    with pytest.raises(InputError):
        yale_head_rotations(np.zeros((2, 10, 2)), np.array(["a", "b"]))
