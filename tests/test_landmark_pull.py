"""The light's landmark pull: fitted per light in each face's own eye frame, removed for the nearest light."""
import numpy as np
import pytest

from facelight_torch.errors import FacelightError
from facelight_torch.face.landmark_pull import LandmarkPull
from facelight_torch.face.positions import LEFT_EYE, RIGHT_EYE


def _faces(n, rng):
    """(n, 468, 2) random landmark sets, each a different similarity (scale, rotation, shift) of one layout."""
    base = rng.normal(size=(468, 2))
    base[list(RIGHT_EYE)] = [-0.5, 0.0]
    base[list(LEFT_EYE)] = [0.5, 0.0]  # eye centres one unit apart: base is in eye-frame units
    out = []
    for _ in range(n):
        a, s = rng.uniform(-0.3, 0.3), rng.uniform(40, 120)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        out.append(s * base @ R.T + rng.uniform(0, 300, 2))
    return np.array(out)


def test_pull_is_recovered_in_the_eye_frame_and_removed_for_the_nearest_light():
    rng = np.random.default_rng(0)
    lights = {"left": np.array([-0.8, 0.0, 0.6]), "right": np.array([0.8, 0.0, 0.6])}
    pull = {k: 0.02 * rng.normal(size=(468, 2)) for k in lights}  # (u, v) eye distances, v down the face
    pull["left"][list(RIGHT_EYE) + list(LEFT_EYE)] = 0.0  # keep the eyes still (the frame itself)
    pull["right"][list(RIGHT_EYE) + list(LEFT_EYE)] = 0.0
    pooled = _faces(40, rng)
    keys = np.array(["left", "right"] * 20)
    img = pooled.copy()
    for i, k in enumerate(keys):  # displace in each face's own frame: ex = right eye -> left eye, ey = perpendicular
        ex = pooled[i, list(LEFT_EYE)].mean(0) - pooled[i, list(RIGHT_EYE)].mean(0)
        ey = np.array([-ex[1], ex[0]])
        img[i] += pull[k][:, :1] * ex + pull[k][:, 1:] * ey
    dirs = np.stack([lights[k] for k in keys])
    lp = LandmarkPull.fit(img, pooled, dirs, keys)
    order = np.argsort([str(k) for k in np.unique(keys)])
    np.testing.assert_allclose(lp.offsets[order[0]], pull["left"], atol=1e-9)
    np.testing.assert_allclose(lp.offsets[order[1]], pull["right"], atol=1e-9)
    # an estimate 20 deg off the right light still picks it; the landmarks come back to the pooled ones
    est = np.array([0.55, 0.3, 0.78])
    np.testing.assert_allclose(lp.remove(img[1], est / np.linalg.norm(est)), pooled[1], atol=1e-9)
    with pytest.raises(FacelightError, match="468"):
        lp.remove(np.zeros((10, 2)), est)
    with pytest.raises(FacelightError, match="no light"):
        LandmarkPull.fit(img[:2], pooled[:2], dirs[:2], keys[:2])
