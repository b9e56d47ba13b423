"""The full-frame (video) render options: framing by face width, textured backgrounds, occluders, environment-only
light, and the training side (known-pose head frame, visible-face mask, landmark noise)."""
from __future__ import annotations

import os
from dataclasses import replace

import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from facelight_torch.config import ConfigError, from_dict, load_config  # noqa: E402
from facelight_torch.synth.config import SyntheticConfig  # noqa: E402
from facelight_torch.synth.scene import sample_scene  # noqa: E402


def _video_cfg(n: int = 4) -> SyntheticConfig:
    return from_dict(SyntheticConfig, {
        "seed": 5, "num_images": n, "images_per_identity": 2, "shard_size": 2, "detect_landmarks": False,
        "camera": {"height": 120, "width": 160, "focal_px": 160.0, "face_width_px_range": [50.0, 90.0],
                   "textured_background_prob": 1.0, "colour": True},
        "face": {"yaw_deg": 60.0, "pitch_deg": 30.0, "roll_deg": 20.0},
        "light": {"environment_prob": 0.5, "coloured": True},
        "occluders": {"hair_prob": 1.0, "hand_prob": 0.5, "microphone_prob": 0.5},
        "render": {"ao_directions": 16},
    })


def test_extras_do_not_change_the_other_random_choices():
    """The full-frame extras draw from their own stream: every other choice of a scene is what the plain config
    draws (so the earlier presets render the same images)."""
    base = SyntheticConfig(seed=5)
    cfg = replace(base, camera=replace(base.camera, textured_background_prob=1.0),
                  occluders=replace(base.occluders, hair_prob=1.0))
    for i in range(5):
        a, b = sample_scene(base, i, 6), sample_scene(cfg, i, 6)
        for name in ("pose", "light_dirs", "light_rgb", "env_sh", "eye_px", "expression"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert a.gamma == b.gamma and a.noise_seed == b.noise_seed and a.jpeg_quality == b.jpeg_quality
        assert a.occluders == () and b.occluders == ("hair",) and b.textured_background


def test_environment_mode_has_no_delta_light():
    cfg = _video_cfg()
    cfg.light = replace(cfg.light, yale_prob=0.0, sphere_prob=0.0, multi_prob=0.0, environment_prob=1.0)
    sc = sample_scene(cfg, 0, 6)
    assert sc.light_dirs.shape == (0, 3) and sc.light_rgb.shape == (0, 3)
    assert np.abs(sc.env_sh[:, 1:4]).sum() > 0  # a directional part (the main lobe)


def test_video_config_errors():
    with pytest.raises(ConfigError, match="occluders.*unknown key 'beard'"):
        from_dict(SyntheticConfig, {"occluders": {"beard": 0.5}}, "")
    with pytest.raises(ConfigError, match="face_width_px_range"):
        from_dict(SyntheticConfig, {"camera": {"face_width_px_range": [80.0, 300.0]}})  # 168 x 192 frame
    with pytest.raises(ConfigError, match="hand_prob"):
        from_dict(SyntheticConfig, {"occluders": {"hand_prob": 1.5}})


def test_bundled_video_preset_loads():
    from pathlib import Path

    cfg = load_config(SyntheticConfig, Path(__file__).resolve().parent.parent / "configs" / "synthetic-video.yaml")
    assert (cfg.camera.width, cfg.camera.height, cfg.camera.colour) == (640, 480, True)
    assert (cfg.face.yaw_deg, cfg.face.pitch_deg, cfg.face.roll_deg) == (60.0, 30.0, 20.0)
    assert cfg.camera.face_width_px_range == (80.0, 300.0) and cfg.occluders.enabled


def test_video_renders_deterministic_regardless_of_workers(sfm_dir, tmp_path):
    from facelight_torch.synth.driver import render_dataset

    cfg = _video_cfg()
    render_dataset(cfg, tmp_path / "a", workers=1, model_dir=sfm_dir, progress=False)
    render_dataset(cfg, tmp_path / "b", workers=2, model_dir=sfm_dir, progress=False)
    for s in ("shard_00000.npz", "shard_00001.npz"):
        assert (tmp_path / "a" / s).read_bytes() == (tmp_path / "b" / s).read_bytes(), s


def test_face_width_occluders_and_mask(sfm_dir):
    """A frontal face is as wide as asked (measured on the mask); occluders change the image only where they
    are and are removed from the mask."""
    from facelight_torch.synth.renderer import FaceRenderer

    cfg = _video_cfg()
    with FaceRenderer(cfg, sfm_dir) as r:
        sc = r.sample_scene(1)
        sc.pose = np.zeros(3)
        sc.jpeg_quality = 0
        sc.occluders = ()
        plain = r.render(sc)
        sc.occluders = ("hair", "microphone")
        occ = r.render(sc)
    cols = np.flatnonzero(plain["mask"].any(0))
    width = cols[-1] - cols[0] + 1
    assert abs(width - sc.face_width_px) < 0.12 * sc.face_width_px, (width, sc.face_width_px)
    assert (occ["mask"] <= plain["mask"]).all()
    lost = (plain["mask"] == 1) & (occ["mask"] == 0)
    assert lost.sum() > 50  # the hair covers part of the forehead
    diff = np.abs(occ["image"].astype(int) - plain["image"].astype(int)).max(-1)
    assert np.median(diff[lost]) > 3 * max(np.median(diff[(occ["mask"] == 1)]), 1)
    np.testing.assert_array_equal(occ["sh"], plain["sh"])  # the light's truth does not change


def test_known_head_frame_turns_a_delta_light_like_its_direction():
    """Reference: the direction rotated into the head frame (R_head^T d, R_head = R_sfm HEAD_FROM_SFM^T) and
    projected afresh, against the band-wise SH rotation of the projected light."""
    from facelight_torch.camera import rotation_from_euler
    from facelight_torch.face.head_frame import HEAD_FROM_SFM
    from facelight_torch.light.sh_numpy import sh_basis_np
    from train.pipeline import known_head_frame

    rng = np.random.default_rng(0)
    d = rng.standard_normal((6, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    R = np.stack([rotation_from_euler(*rng.uniform(-1, 1, 3) * [60, 30, 20]) for _ in range(6)])
    out, stats = known_head_frame(sh_basis_np(d, 4), R)
    ref = np.stack([sh_basis_np((R[i] @ HEAD_FROM_SFM.T).T @ d[i], 4) for i in range(6)])
    np.testing.assert_allclose(out, ref, atol=1e-6)
    assert stats["yaw_pitch_roll_abs_max_deg"][0] <= 60.5


def test_landmark_noise_is_deterministic_and_scaled():
    from facelight_torch.face.positions import eye_centres
    from train.pipeline import landmark_noise

    rng = np.random.default_rng(1)
    lm = (rng.uniform(100, 300, (40, 468, 2))).astype(np.float32)
    a, b = eye_centres(lm)
    eye = np.linalg.norm(b - a, axis=-1)
    n1, n2 = landmark_noise(lm, 0.02, 3), landmark_noise(lm, 0.02, 3)
    np.testing.assert_array_equal(n1, n2)
    rel = (n1 - lm) / eye[:, None, None]
    assert 0.02 < rel.std() < 0.036  # shift + per-landmark: sqrt(2) x 0.02


def test_training_config_errors_for_render_poses():
    from train.config import TrainConfig

    with pytest.raises(ConfigError, match="'known' is for renders"):
        from_dict(TrainConfig, {"data": {"source": "yale", "head_pose": "known"}})
    with pytest.raises(ConfigError, match="'tracked' is for Yale B"):
        from_dict(TrainConfig, {"data": {"source": "synthetic", "synthetic_dir": "x", "head_pose": "tracked"}})
    with pytest.raises(ConfigError, match="synthetic_dir is required for data.source 'mixed'"):
        from_dict(TrainConfig, {"data": {"source": "mixed"}})
    with pytest.raises(ConfigError, match="yale_weight"):
        from_dict(TrainConfig, {"data": {"source": "mixed", "synthetic_dir": "x", "yale_weight": 0}})
    with pytest.raises(ConfigError, match="render_pose_frame"):
        from_dict(TrainConfig, {"data": {"source": "synthetic", "synthetic_dir": "x", "render_pose_frame": "cam"}})
    for name in ("video.yaml", "video-yale.yaml"):
        from pathlib import Path

        load_config(TrainConfig, Path(__file__).resolve().parent.parent / "configs" / name)
