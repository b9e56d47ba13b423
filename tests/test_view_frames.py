"""The light on real off-axis photographs (train/view_frames.py, yaleB-poses): the bundled model's estimates
against the Yale labels, which the project did not make, and clear errors on a folder without frames."""
from __future__ import annotations

from pathlib import Path

import pytest

from facelight_torch.config import shared_dir
from facelight_torch.errors import InputError

MODEL = Path(__file__).resolve().parents[1] / "models" / "default.npz"


def test_bundled_model_on_the_real_pose_frames():
    """Frontal camera within 6 deg of the label on average (4.0 measured), the cameras 12 deg off the axis within
    13 (9.9 measured), and every frame with a face found gets a direction (14 of 15: the A+095 frame is too dark)."""
    from facelight_torch.light.model import FaceLightModel
    from train.view_frames import score_views, view_frames

    d = shared_dir() / "data" / "yaleB-poses"
    if not d.is_dir():
        pytest.skip(f"yaleB-poses not found at {d} (set FACELIGHT_SHARED to the folder holding data/yaleB-poses)")
    r = score_views(FaceLightModel.load(MODEL), view_frames(d))
    assert len(r["rows"]) >= 13
    assert r["p00"] < 6.0
    assert r["off_axis"] < 13.0
    assert {row[0] for row in r["rows"]} == {"P00", "P01", "P02", "P03", "P04"}


def test_a_folder_without_frames_is_named(tmp_path):
    from train.view_frames import view_frames

    with pytest.raises(InputError, match=str(tmp_path)):
        view_frames(tmp_path)
