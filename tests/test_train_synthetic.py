"""Training on renders only: known-albedo normalisation, per-image gamma, debiased landmarks, and a tiny
end-to-end ``facelight train`` on a few dozen renders whose model recovers held-out renders' lights."""
from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from train.pipeline import debias_landmarks  # noqa: E402
from facelight_torch.light.model import sample_images  # noqa: E402
from train.fit import Observations, normalised  # noqa: E402


# --- pieces (no face model needed) -------------------------------------------------------------------------------


def test_known_albedo_normalisation_is_per_image():
    rng = np.random.default_rng(0)
    I = rng.uniform(0.1, 0.9, (6, 20))
    alb = np.array([0.5, 0.5, 0.25, 0.25, 1.0, 1.0])
    obs = Observations(I, np.zeros((6, 9)), np.array(list("aabbcc")), np.zeros(6, bool), np.zeros((6, 3)),
                       [str(i) for i in range(6)], alb)
    In, ok = normalised(obs, 0.035)
    assert ok.all()
    assert np.allclose(In, I / alb[:, None])
    # subset keeps the albedo aligned
    sub = obs.subset(np.array([2, 5]))
    assert np.allclose(sub.albedo, [0.25, 1.0])
    with pytest.raises(ValueError, match="albedo"):
        Observations(I, np.zeros((6, 9)), np.zeros(6), np.zeros(6, bool), np.zeros((6, 3)), [], alb[:3])


def test_per_image_gamma_linearises_each_image():
    from facelight_torch.face.positions import SamplePositions

    pos = SamplePositions(np.array([[0, 1, 2]]), np.array([[1 / 3, 1 / 3, 1 / 3]]), np.zeros((1, 2)))
    lm = np.full((2, 468, 2), 50.0)
    imgs = np.full((2, 100, 100), 128, np.uint8)
    out = sample_images(imgs, lm, pos, 0.0, np.array([1.0, 2.0]))
    v = 128 / 255
    assert np.allclose(out[:, 0], [v, v ** 2], atol=1e-6)


def test_debias_landmarks_recovers_a_constant_offset():
    from facelight_torch.face.positions import LEFT_EYE, RIGHT_EYE

    rng = np.random.default_rng(1)
    base = rng.uniform(0, 1, (468, 2))
    base[list(RIGHT_EYE)] = [0.0, 0.0]
    base[list(LEFT_EYE)] = [1.0, 0.0]
    off = rng.normal(0, 0.02, (468, 2))
    off[list(RIGHT_EYE) + list(LEFT_EYE)] = 0.0
    P, D = [], []
    for i in range(30):
        s, a = rng.uniform(80, 120), rng.uniform(-0.2, 0.2)
        Rm = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        t = rng.uniform(20, 60, 2)
        P.append(base @ Rm.T * s + t)
        D.append((base + off) @ Rm.T * s + t + rng.normal(0, 0.3, (468, 2)))
    D = np.array(D)
    D[3] = np.nan  # a render where FaceMesh found nothing
    out, est = debias_landmarks(np.array(P), D)
    assert np.abs(est - off).max() < 0.01
    good = np.isfinite(D).all((1, 2))
    assert np.abs(out[good] - np.array(P)[good] - (np.array(D)[good] - np.array(P)[good])).mean() < 0.5


# --- end to end on a tiny rendered set ---------------------------------------------------------------------------


def _tiny_render_cfg(seed: int, n: int):
    from facelight_torch.synth import synthetic as syn

    cfg = syn.SyntheticConfig(seed=seed, num_images=n, images_per_identity=4, shard_size=n, detect_landmarks=False)
    return replace(cfg, render=replace(cfg.render, ao_directions=16),
                   light=replace(cfg.light, yale_prob=0.6, sphere_prob=0.2, multi_prob=0.2))


@pytest.fixture(scope="module")
def tiny_sets(sfm_dir, tmp_path_factory) -> tuple[Path, Path]:
    from facelight_torch.synth import synthetic as syn

    root = tmp_path_factory.mktemp("syn")
    syn.render_dataset(_tiny_render_cfg(11, 48), root / "train", model_dir=sfm_dir, progress=False)
    syn.render_dataset(_tiny_render_cfg(12, 12), root / "test", model_dir=sfm_dir, progress=False)
    return root / "train", root / "test"


def test_train_on_renders_only(tiny_sets, tmp_path, monkeypatch, sfm_dir):
    from facelight_torch.cli import main as cli_main
    from facelight_torch.light.model import FaceLightModel, image_to_float
    from facelight_torch.synth.synthetic import load_dataset
    from facelight_torch.light.core import angle_deg, dominant_direction, luminance

    train_dir, test_dir = tiny_sets
    cfg = {"name": "tiny-synthetic",
           "data": {"source": "synthetic", "synthetic_dir": str(train_dir), "synthetic_landmarks": "projected"},
           "positions": {"spacing": 0.08, "num_points": 80, "footprint": 0.06},
           "fit": {"degree": 2, "ridge": 0.001}, "estimator": {"solver": "single"}}
    cpath = tmp_path / "tiny.yaml"
    cpath.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "model"
    assert cli_main(["train", "--config", str(cpath), "--out", str(out), "--quiet"]) == 0
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["data"]["source"] == "synthetic" and meta["data"]["real_faces"] == 0
    assert meta["data"]["landmarks"] == "projected" and meta["data"]["images"] == 48
    assert meta["data"]["identities"] == 12 and meta["data"]["linearisation"] == "per-image gamma"
    assert meta["num_points"] == 80 and meta["sh_degree"] == 2
    m = FaceLightModel.load(out / "model.npz")
    assert m.gamma == 1.0 and m.T.shape == (80, 9) and np.isfinite(m.T).all()
    assert m.meta["training_persons"] and all(p.startswith("id") for p in m.meta["training_persons"])
    # held-out renders (other seed: new identities), single lights: the dominant direction is recovered
    d = load_dataset(test_dir)
    sh = d["sh"].astype(np.float64)
    truth = dominant_direction(luminance(sh))
    angles = []
    for i in np.flatnonzero(d["light_intensity"][:, 1] == 0):
        img = image_to_float(np.ascontiguousarray(d["images"][i, :, :, 1]), float(d["gamma"][i]))
        r = m.estimator.estimate(m.sample(img, d["landmarks_proj"][i]))
        if r.usable:
            angles.append(float(angle_deg(r.direction, truth[i])))
    assert len(angles) >= 4
    assert np.median(angles) < 30.0, angles


def test_synthetic_config_errors(tmp_path):
    from facelight_torch.config import ConfigError, load_config
    from train.config import TrainConfig

    p = tmp_path / "bad.yaml"
    p.write_text("data: {source: synthetic}\n")
    with pytest.raises(ConfigError, match="synthetic_dir"):
        load_config(TrainConfig, p)
    p.write_text("data: {source: synthetic, synthetic_dir: /nonexistent, synthetic_landmarks: exact}\n")
    with pytest.raises(ConfigError, match="synthetic_landmarks"):
        load_config(TrainConfig, p)


def test_fit_tolerates_noise_free_black_renders():
    """A noise-free render lit from the side is exactly 0 at most positions (median 0): the noise calibration
    skips it instead of dividing by zero."""
    import torch

    from facelight_torch.face.positions import SamplePositions
    from facelight_torch.light.sh import sh_basis
    from train.fit import FitOptions, fit_model

    rng = np.random.default_rng(2)
    J, N = 40, 120
    normals = rng.normal(size=(J, 3))
    normals[:, 2] = np.abs(normals[:, 2]) + 0.5
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    dirs = rng.normal(size=(N, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    I = np.clip(dirs @ normals.T, 0, None) / np.pi + 0.05
    I[:10, :25] = 0.0  # grazing light, no ambient, no noise: most positions exactly black
    I[:10, 25:] = 0.5
    Y = sh_basis(torch.from_numpy(dirs), 2).numpy()
    Y[:, 0] += 0.05 * np.sqrt(4 * np.pi) / np.pi
    pos = SamplePositions(np.tile([0, 1, 2], (J, 1)), np.full((J, 3), 1 / 3), rng.uniform(-1, 1, (J, 2)))
    obs = Observations(I, Y, np.array([f"id{i // 4}" for i in range(N)]), np.zeros(N, bool), dirs,
                       [str(i) for i in range(N)], np.ones(N))
    m = fit_model(obs, pos, FitOptions(num_points=30, degree=2))
    assert np.isfinite(m.settings.noise_sigma) and m.settings.noise_sigma > 0


def _split_into_shards(src: Path, dst: Path, size: int) -> None:
    """The render set ``src`` rewritten as shards of ``size`` images (same images, new manifest)."""
    from facelight_torch.synth.shards import load_dataset, sha256_file, shard_name, write_npz_deterministic

    d = load_dataset(src)
    m = json.loads((src / "manifest.json").read_text())
    n = len(d["index"])
    dst.mkdir()
    m["shard_size"], m["shards"] = size, []
    for k, first in enumerate(range(0, n, size)):
        p = dst / shard_name(k)
        write_npz_deterministic(p, {a: v[first:first + size] for a, v in d.items()})
        m["shards"].append({"file": p.name, "index": k, "first": first, "count": min(size, n - first),
                            "sha256": sha256_file(p), "seconds": 0.0})
    (dst / "manifest.json").write_text(json.dumps(m))


def test_training_streams_shards_like_memory(tiny_sets, tmp_path):
    """Sampled shard by shard into blocks (5 shards), the observations, candidate positions and fitted model are
    those of sampling the whole data set in memory (load_dataset + sample_images)."""
    from facelight_torch.light.core import luminance
    from facelight_torch.synth.shards import load_dataset
    from train.config import TrainConfig
    from train.fit import ObservationBlocks, dense_positions
    from train.pipeline import candidate_positions, fit_fold, load_training_data

    train_dir, _ = tiny_sets
    split = tmp_path / "split"
    _split_into_shards(train_dir, split, 10)
    cfg = TrainConfig()
    cfg.data = replace(cfg.data, source="synthetic", synthetic_dir=split, synthetic_landmarks="projected")
    cfg.positions = replace(cfg.positions, spacing=0.08, num_points=80, footprint=0.06)
    cfg.fit = replace(cfg.fit, degree=2)
    lm, observations, person, desc = load_training_data(cfg, progress=False)
    everyone = np.ones(len(person), bool)
    pos = candidate_positions(cfg, lm, everyone)
    d = load_dataset(train_dir)
    ref_pos = dense_positions(d["landmarks_proj"], 0.08)
    np.testing.assert_allclose(pos.eye_uv, ref_pos.eye_uv, atol=1e-12)
    np.testing.assert_array_equal(pos.triangles, ref_pos.triangles)
    obs = observations(pos)
    assert isinstance(obs, ObservationBlocks) and len(obs) == 48 and len(list(obs.blocks())) == 5
    mem = obs.to_memory()
    ref = sample_images(np.ascontiguousarray(d["images"][..., 1]), d["landmarks_proj"], pos, 0.06,
                      d["gamma"].astype(np.float64))
    ref[ref >= cfg.data.saturation] = np.nan
    np.testing.assert_array_equal(mem.intensities, ref)
    np.testing.assert_allclose(mem.lights, luminance(d["sh"].astype(np.float64)))
    model, _ = fit_fold(cfg, lm, observations, person, everyone, {})
    ref_model, _ = fit_fold(cfg, lm, lambda p: observations(p).to_memory(), person, everyone, {})
    assert model.meta["columns"] == ref_model.meta["columns"]
    np.testing.assert_allclose(model.T, ref_model.T, rtol=0, atol=1e-10 * np.abs(ref_model.T).max())
