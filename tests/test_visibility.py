"""Visibility of sample positions under pose, against an independent reference: the SFM mean mesh's own
vertex normals (not the landmark triangles the module uses)."""
from __future__ import annotations

import numpy as np
import pytest

from facelight_torch.errors import InputError


def test_facing_and_hull_basics() -> None:
    from facelight_torch.face.visibility import facing_cosines, inside_hull

    p = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    n = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    c = facing_cosines(p, n, np.eye(3), np.array([0.0, 0.0, -500.0]))
    np.testing.assert_allclose(c, [1.0, 0.0], atol=1e-12)  # facing the camera / edge-on
    square = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    assert inside_hull(np.array([[5.0, 5.0], [11.0, 5.0]]), square).tolist() == [True, False]


def test_far_cheek_dropped_at_large_yaw(sfm_dir) -> None:
    import trimesh

    from facelight_torch.face.head_frame import head_points, sfm_pose
    from facelight_torch.face.tracking import rotation_from_euler
    from facelight_torch.face.visibility import PositionVisibility, facing_cosines
    from facelight_torch.light.model import FaceLightModel, default_model_path
    from facelight_torch.synth.facemodel import FaceModel

    model = FaceLightModel.load(default_model_path())
    vis = PositionVisibility(model.positions)
    t = np.array([0.0, 0.0, -600.0])
    assert vis.mask(np.eye(3), t).mean() > 0.95  # frontal: (nearly) everything is seen
    # reference: normal of the SFM mean mesh at the nearest vertex (head frame)
    fm = FaceModel.load()
    mesh = trimesh.Trimesh(fm.mean, fm.triangles, process=False)
    vn = head_points(mesh.vertex_normals)
    vp = head_points(fm.mean)
    near = np.argmin(((vis.points[:, None, :] - vp[None]) ** 2).sum(2), axis=1)
    agree = []
    for yaw in (50.0, -50.0):
        R = rotation_from_euler(yaw, 0.0)
        keep = vis.mask(R, t)
        ref = facing_cosines(vp[near], vn[near], R, t) > 0.3
        agree.append((keep == ref).mean())
        assert 0.05 < 1 - keep.mean() < 0.6, (yaw, keep.mean())
        # what is dropped is on the far side: yaw > 0 turns the face toward image right, its left (head +x) away
        x = vis.points[:, 0]
        far = x > 20 if yaw > 0 else x < -20
        assert (~keep[far]).mean() > (~keep[~far]).mean()
    assert min(agree) > 0.85, agree
    with pytest.raises(InputError):
        PositionVisibility(model.positions, min_cos=0.6, full_cos=0.5)
