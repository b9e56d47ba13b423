"""The video benchmark's scoring (apps/videoscore.py) on a hand-made case, and its ground-truth file."""
from __future__ import annotations

import numpy as np
import pytest

from facelight_torch.apps.videoscore import ClipTruth, load_truth, score_lighting
from facelight_torch.errors import InputError


def _band1_light(axis: int) -> list[list[float]]:
    """A (3, 9) light with only the band-1 coefficient of one axis (basis order y, z, x: index 1 + (1, 2, 0)[axis])."""
    sh = np.zeros((3, 9))
    sh[:, 1 + (2, 0, 1)[axis]] = 1.0
    return sh.tolist()


def test_score_lighting_hand_made():
    """On the camera-facing half sphere a delta light from the camera (+z) has irradiance max(n_z, 0) = n_z: an
    estimate that is a pure band-1 z light gives irradiance proportional to n_z, so its error after the best scale
    is 0 and its direction error 0; against a light from +x (irradiance max(n_x, 0)) the same estimate is 90 deg off
    and far off in irradiance; a frame without a row or without a light is missing."""
    truth = ClipTruth(dirs=np.array([[[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]]]), rgb=np.ones((2, 1, 3)),
                      kinds=["single", "single"], setup=np.array([0, 0, 1, 1, 0]), pose_deg=np.zeros((5, 3)))
    z = {"sh": _band1_light(2), "direction": [0.0, 0.0, 1.0], "model": "single"}
    rows = [dict(frame=0, **z), dict(frame=1, **z), dict(frame=2, **z), {"frame": 3, "sh": None, "direction": None}]
    res = score_lighting(rows, truth)
    f = res["frames"]
    assert res["missing"] == 2  # frame 3 has no light, frame 4 no row
    assert f[0]["irradiance"] == pytest.approx(0.0, abs=1e-9) and f[0]["direction_deg"] == pytest.approx(0.0, abs=1e-6)
    assert f[1]["irradiance"] == pytest.approx(0.0, abs=1e-9)
    assert f[2]["direction_deg"] == pytest.approx(90.0, abs=1e-6) and f[2]["irradiance"] > 0.5
    assert f[3]["irradiance"] is None and f[4]["irradiance"] is None
    # a uniform light (band 0 only) against a uniform sky of many weak lights: nearly constant on both sides
    from facelight_torch.light.scoring import sphere_normals

    sky = sphere_normals(96, facing_camera=False)
    flat = ClipTruth(sky[None], np.full((1, len(sky), 3), 4.0 / len(sky)), ["environment"], np.zeros(1, int),
                     np.zeros((1, 3)))
    sh = np.zeros((3, 9))
    sh[:, 0] = 1.0
    r = score_lighting([{"frame": 0, "sh": sh.tolist(), "direction": [0.0, 0.0, 0.0]}], flat)["frames"][0]
    assert r["irradiance"] < 0.05 and r["setup_kind"] == "environment"


def test_truth_file_round_trip_and_errors(tmp_path):
    t = ClipTruth(np.zeros((2, 3, 3)), np.ones((2, 3, 3)), ["environment", "single"], np.array([0, 1, 1]),
                  np.zeros((3, 3)), switch_frame=1, fps=30.0, focal_px=409.6)
    t.rgb[1, 2] = 0.0  # padding
    t.save(tmp_path / "truth.npz")
    u = load_truth(tmp_path / "truth.npz")
    assert u.kinds == t.kinds and u.switch_frame == 1 and u.focal_px == pytest.approx(409.6)
    assert len(u.lights(0)[0]) == 3 and len(u.lights(2)[0]) == 2
    with pytest.raises(InputError, match="not found"):
        load_truth(tmp_path / "nope.npz")
    np.savez(tmp_path / "bad.npz", dirs=np.zeros(3))
    with pytest.raises(InputError, match="bad.npz"):
        load_truth(tmp_path / "bad.npz")


def test_main_reports_a_missing_model_file_in_one_line_before_rendering(tmp_path, capsys):
    from facelight_torch.apps.videoscore import main

    missing = tmp_path / "nope.onnx"
    assert main(["--models", f"single={missing}", "--out", str(tmp_path / "vs")]) == 2
    err = capsys.readouterr().err
    assert "videoscore: error:" in err and str(missing) in err and "Traceback" not in err
    assert not (tmp_path / "vs").exists()  # nothing rendered or written
