"""``auto`` on the per-frame path: ``FaceLightModel.estimate_image`` runs the fused sampling + single-light kernel,
then the broad rule's step on the kernel's own samples (``LightEstimator.auto_from_single``). Checked against the
two-call path (compiled sampling, then ``LightEstimator.estimate`` with ``auto``), on frames that take the broad
light and frames that keep the single light, with and without missing positions."""
from __future__ import annotations

import numpy as np
import pytest

from facelight_torch.light.model import FaceLightModel, default_model_path
from facelight_torch.paths import DATA_DIR

# one pass (the landmark pull's second pass: tests/test_landmark_pull.py)
MODEL = FaceLightModel.load(default_model_path()).with_settings(solver="auto", landmark_pull=False)


def _face(H=480, W=640, width=220.0):
    lm = np.load(DATA_DIR / "facemesh_template.npz")["points"][:, :2].astype(np.float64)
    lm[:, 1] *= -1
    return (lm - lm.mean(0)) / np.ptp(lm[:, 0]) * width + [W / 2, H / 2]


def _frame(tilt: float, side: float, seed: int, H=480, W=640) -> np.ndarray:
    """A BGR frame: a soft gradient (``tilt``) plus a hard side light (``side``), coloured, with noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    g = 110 * (1 + tilt * (xx / W - 0.5) + tilt * (0.5 - yy / H)) + side * np.clip(xx / W - 0.45, 0, None) * 400
    g = g + rng.normal(0, 2, (H, W))
    return np.clip(g[..., None] * np.array([0.8, 0.9, 1.0]), 0, 255).astype(np.uint8)


def _two_call(img, lm, visible=None):
    v = MODEL._sample_fast(img, lm)[:, ::-1].astype(np.float64)
    if visible is not None:
        v[~visible] = np.nan
    return MODEL.estimator.estimate(v)


@pytest.mark.parametrize("tilt,side,masked", [(0.1, 0.0, False), (0.3, 0.0, True), (0.0, 6.0, False),
                                               (0.0, 10.0, True)])
def test_auto_frame_path_matches_the_solver(tilt, side, masked):
    lm = _face()
    img = _frame(tilt, side, seed=int(10 * tilt + side))
    assert MODEL._fused_for(MODEL.estimator, img, lm) is not None  # the fused kernel runs auto's first step
    vis = (np.arange(MODEL.num_points) % 6 != 0) if masked else None
    a = MODEL.estimate_image(img, lm, vis)
    b = _two_call(img, lm, vis)
    assert a.usable and b.usable and a.model == b.model
    assert np.abs(a.sh - b.sh).max() <= 1e-6 * np.abs(b.sh).max()
    np.testing.assert_allclose(a.direction, b.direction, atol=1e-7)
    assert a.confidence == pytest.approx(b.confidence, abs=1e-7)
    assert a.ambient_share == pytest.approx(b.ambient_share, abs=1e-7)


def test_auto_frame_path_takes_both_models():
    """A nearly flat light gets the broad light, a hard side light keeps the single light."""
    lm = _face()
    assert MODEL.estimate_image(_frame(0.1, 0.0, 1), lm).model == MODEL.settings.choice_broad_model
    assert MODEL.estimate_image(_frame(0.0, 6.0, 2), lm).model == "single"
