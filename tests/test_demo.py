"""The bundled demo: files present and small, ground truth consistent, `facelight demo` works without ../shared,
the recording regenerates deterministically (with the SFM)."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np

from facelight_torch.synth.recording import DEMO_DIR, FRAMES, STATIC_FRAMES, head_path, light_path, load_ground_truth


def test_bundled_files() -> None:
    names = ["demo.mp4", "ground_truth.jsonl", "recording.json", "assets.npz"]
    for n in names:
        assert (DEMO_DIR / n).is_file(), n
    assert sum((DEMO_DIR / n).stat().st_size for n in names) <= 3_000_000
    gt = load_ground_truth()
    assert len(gt) == FRAMES and [g["frame"] for g in gt] == list(range(FRAMES))
    for g in gt[::17]:
        assert abs(np.linalg.norm(g["light_direction"]) - 1) < 1e-6
        R = np.asarray(g["rotation"])
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-6)
        assert np.asarray(g["sh"]).shape == (3, 9)
    info = json.loads((DEMO_DIR / "recording.json").read_text())
    assert info["static_frames"] == STATIC_FRAMES and info["width"] == 640 and info["fps"] == 30


def test_paths_are_smooth_and_static_first() -> None:
    az = np.array([light_path(i)[0] for i in range(FRAMES)])
    assert np.all(az[:STATIC_FRAMES] == az[0])
    assert az.min() <= -59 and az.max() >= 59
    assert np.abs(np.diff(az)).max() < 2.5  # smooth: < 2.5 deg per frame (75 deg/s at the fastest)
    # the head turns (issue 10): yaw +-40, pitch +-20 deg, both ranges swept inside the static-light segment too
    pose = np.array([head_path(i) for i in range(FRAMES)])
    yaw, pitch = pose[:, 0], pose[:, 1]
    assert 39 < np.abs(yaw).max() <= 40 and 19 < np.abs(pitch).max() <= 20
    assert yaw[:STATIC_FRAMES].min() < -35 and yaw[:STATIC_FRAMES].max() > 35
    assert np.abs(np.diff(pose, axis=0)).max() < 2.0  # smooth: < 2 deg per frame (60 deg/s)


def test_demo_command_without_shared_data(tmp_path) -> None:
    """A fresh machine: no SFM, no Yale B. The demo runs on the bundled recording, model and baked assets."""
    env = dict(os.environ, FACELIGHT_SHARED=str(tmp_path / "no-shared"), FACELIGHT_CACHE=str(tmp_path / "cache"),
               PYOPENGL_PLATFORM="egl")
    out = tmp_path / "demo"
    # 120 frames: the static-light segment, in which the head sweeps its whole yaw / pitch range
    p = subprocess.run([sys.executable, "-m", "facelight_torch.cli", "demo", "--out", str(out), "--max-frames", "120",
                        "--quiet"], env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "direction error" in p.stdout and "flicker" in p.stdout and "fps" in p.stdout
    m = json.loads((out / "demo_metrics.json").read_text())
    assert m["frames"] == 120 and m["n"] == 120
    assert m["mean_deg"] < 20.0 and m["flicker_deg"] is not None
    assert (out / "augmented.mp4").is_file()


def test_recording_regenerates_deterministically(sfm_dir, tmp_path) -> None:
    from facelight_torch.synth.recording import make_recording

    make_recording(tmp_path, frames=3, progress=False)
    again = load_ground_truth(tmp_path)
    for a, b in zip(again, load_ground_truth()[:3]):
        assert a["light_direction"] == b["light_direction"] and a["rotation"] == b["rotation"]
        np.testing.assert_allclose(a["sh"], b["sh"], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(a["translation"], b["translation"], atol=1e-3)
