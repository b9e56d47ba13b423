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


def test_broad_estimate_carries_the_single_light_of_its_frame():
    """A frame that takes the broad light carries the single light of the same samples (``Estimate.single``), equal
    to what solver ``single`` returns on them (the fallback of the video loop's BroadGate); a single-light frame
    carries none."""
    lm = _face()
    img = _frame(0.1, 0.0, 1)
    a = MODEL.estimate_image(img, lm)
    assert a.model == MODEL.settings.choice_broad_model and a.single is not None
    one = MODEL.with_settings(solver="single").estimate_image(img, lm)
    assert a.single.model == "single" and not np.shares_memory(a.single.sh, one.sh)
    np.testing.assert_allclose(a.single.sh, one.sh, rtol=1e-9, atol=1e-12)
    assert a.single.confidence == pytest.approx(one.confidence, abs=1e-12)
    assert not np.allclose(a.single.sh, a.sh)  # the broad light is another light
    b = MODEL.estimate_image(_frame(0.0, 6.0, 2), lm)
    assert b.model == "single" and b.single is None


def test_broad_gate_in_a_stream():
    """BroadGate: the broad light is used only after the rule chose it on every usable frame for hold_s; a single
    frame ends the run, an unusable frame does not; frames before that get their own single light."""
    from facelight_torch.errors import ConfigError
    from facelight_torch.light.core import Estimate
    from facelight_torch.light.temporal import BroadGate

    lm = _face()
    broad = MODEL.estimate_image(_frame(0.1, 0.0, 1), lm)
    one = MODEL.estimate_image(_frame(0.0, 6.0, 2), lm)
    bad = Estimate.unusable(3, MODEL.estimator.K, "no face")
    seq = [broad, broad, broad, bad, broad, one, broad, broad, broad, broad]
    g = BroadGate(hold_s=0.1)  # 3 frames at 30 fps: frames 0, 1, 2 (0.0 .. 0.067 s) are not enough
    used = [g.select(e, i / 30.0) for i, e in enumerate(seq)]
    want = ["single", "single", "single", "", "lobes", "single", "single", "single", "single", "lobes"]
    assert [u.model for u in used] == want
    assert used[0] is broad.single and used[4] is broad and used[5] is one and used[3] is bad
    assert [BroadGate(0.0).select(e, 0.0).model for e in (broad, one)] == ["lobes", "single"]  # 0: per frame
    g = BroadGate(hold_s=0.1)  # a gap longer than hold_s without a usable frame starts the run again
    assert [g.select(e, t).model for e, t in ((broad, 0.0), (broad, 0.05), (broad, 0.5), (broad, 0.6))] == \
        ["single", "single", "single", "lobes"]
    with pytest.raises(ConfigError, match="broad_hold_s"):
        BroadGate(-1.0)


def test_broad_gate_crossfade_and_release():
    """With a crossfade the light used moves linearly from the frame's single light to its broad light over fade_s
    (one step of dt / fade_s per frame), and back; while released (release_s) or fading out, single-light frames
    keep the last broad frame's difference; a broad frame while fading out turns back at once (no new hold)."""
    from facelight_torch.light.temporal import BroadGate, FilterSettings

    lm = _face()
    broad = MODEL.estimate_image(_frame(0.1, 0.0, 1), lm)
    one = MODEL.estimate_image(_frame(0.0, 6.0, 2), lm)
    s1, d = broad.single.sh, broad.sh - broad.single.sh

    def weights(g, seq):
        out = []
        for i, e in enumerate(seq):
            u = g.select(e, i / 30.0)
            base = s1 if e is broad else one.sh  # the frame's own single light
            k = np.flatnonzero(np.abs(d) > 1e-6 * np.abs(d).max())
            out.append(float(np.median((u.sh - base).ravel()[k] / d.ravel()[k])))
        return pytest.approx(out, abs=1e-6)

    g = BroadGate(hold_s=0.05, release_s=0.0, fade_s=0.1)  # on at the third broad frame, 3 frames to fade
    assert [0, 0, 1 / 3, 2 / 3, 1, 1, 2 / 3, 1 / 3, 0, 0] == weights(g, [broad] * 6 + [one] * 4)
    g = BroadGate(hold_s=0.05, release_s=0.05, fade_s=0.1)  # two single frames before it lets go
    assert [0, 0, 1 / 3, 2 / 3, 1, 1, 1, 2 / 3, 1 / 3, 0] == weights(g, [broad] * 5 + [one] * 5)
    g = BroadGate(hold_s=0.1, fade_s=0.1)  # fading out, a broad frame turns back without waiting hold_s
    assert [0, 0, 0, 1 / 3, 2 / 3, 1, 2 / 3, 1, 1] == weights(g, [broad] * 6 + [one, broad, broad])
    u = BroadGate(hold_s=0.05, fade_s=0.1)
    used = [u.select(e, i / 30.0) for i, e in enumerate([broad] * 5)]
    assert [x.model for x in used] == ["single", "single", "single+lobes", "single+lobes", "lobes"]
    assert used[4] is broad and used[0] is broad.single
    assert min(broad.single.confidence, broad.confidence) <= used[2].confidence <= max(broad.single.confidence,
                                                                                      broad.confidence)
    g = BroadGate.from_settings(FilterSettings())
    assert (g.hold_s, g.release_s, g.fade_s) == (FilterSettings.broad_hold_s, FilterSettings.broad_release_s,
                                                 FilterSettings.broad_fade_s)
    with pytest.raises(Exception, match="broad_fade_s"):
        BroadGate(fade_s=float("nan"))
