"""Synthetic face renderer: analytic shading on a sphere, determinism, resume, shard format, landmarks, errors."""
from __future__ import annotations

import math
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from facelight_torch.camera import Camera  # noqa: E402
from facelight_torch.synth import synthetic as syn  # noqa: E402
from facelight_torch.config import ConfigError, load_config  # noqa: E402
from facelight_torch.errors import InputError  # noqa: E402


def _tiny_cfg(seed: int = 3, n: int = 6) -> syn.SyntheticConfig:
    cfg = syn.SyntheticConfig(seed=seed, num_images=n, images_per_identity=2, shard_size=3)
    return replace(cfg, render=replace(cfg.render, ao_directions=16))


@pytest.fixture(scope="module")
def tiny_dataset(sfm_dir, tmp_path_factory) -> tuple[syn.SyntheticConfig, Path]:
    cfg = _tiny_cfg()
    out = tmp_path_factory.mktemp("faces") / "a"
    syn.render_dataset(cfg, out, workers=1, model_dir=sfm_dir, progress=False)
    return cfg, out


# --- analytic shading (no face model needed) --------------------------------------------------------------------


def test_numpy_sh_matches_scipy_spherical_harmonics():
    """The renderer's SH against scipy's complex Y_l^m (an outside implementation, with the Condon-Shortley phase):
    real Y_lm = sqrt(2) (-1)^m Re Y_l^m for m > 0, sqrt(2) (-1)^m Im Y_l^|m| for m < 0, Y_l^0 for m = 0."""
    from scipy.special import sph_harm_y

    d = np.random.default_rng(0).standard_normal((50, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    azimuth, polar = np.arctan2(d[:, 1], d[:, 0]), np.arccos(np.clip(d[:, 2], -1, 1))
    cols = []
    for l in range(5):
        for m in range(-l, l + 1):
            y = sph_harm_y(l, abs(m), polar, azimuth)
            cols.append(y.real if m == 0 else np.sqrt(2) * (-1) ** m * (y.real if m > 0 else y.imag))
    np.testing.assert_allclose(syn.sh_basis_np(d, 4), np.stack(cols, 1), atol=1e-10)


def test_sphere_matches_analytic_lambert():
    """A rendered unit-albedo sphere, linear response: pixel = E(n) / pi with E from the light's SH."""
    import trimesh

    from facelight_torch.light.sh import clamped_cosine_bands

    W, H, f = 160, 160, 400.0
    cam = Camera.for_frame(W, H, f)
    radius, dist = 1.0, 6.0
    sph = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    V = np.asarray(sph.vertices, np.float64)
    N = V / np.linalg.norm(V, axis=1, keepdims=True)
    P = V + np.array([0.0, 0.0, -dist])
    ldir = np.array([0.5, 0.4, 0.75])
    ldir /= np.linalg.norm(ldir)
    I = 2.5
    # shadow rays on a convex sphere: everything facing the light is visible (no acne)
    vis = syn.ray_visibility(P, sph.faces, P, N, ldir[None], offset=1e-3)
    assert vis[(N @ ldir) > 0.02].min() == 1.0
    # the environment part is band-limited (degree 2): its irradiance E_lm = A_l L_lm is exact
    env = np.zeros((3, 25))
    env[:, :9] = 0.15 * syn.lobe_sh(np.array([0.0, 1.0, 0.0]))[None]
    env[:, 0] += 0.3
    rgb_l = np.full((1, 3), I)
    lin = syn.shade_vertices(P, N, np.ones_like(P), ldir[None], rgb_l, visibility=vis, env_sh=env[:, :9])
    with syn.Rasterizer(W, H) as r:
        img, alpha = r.render(cam, P, sph.faces, syn.apply_response(lin, 1.0))
    # analytic normal per pixel from the ray-sphere intersection
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = cam.ray(np.stack([u, v], -1))
    c = np.array([0.0, 0.0, -dist])
    b = d @ c
    disc = b * b - (c @ c - radius ** 2)
    t = b - np.sqrt(np.clip(disc, 0, None))
    n = d * t[..., None] - c
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    # inside the mask, away from the grazing rim where the faceted silhouette differs from the true sphere
    inside = (disc > 0) & (alpha > 0.999) & (n[..., 2] > 0.4)
    exact = I * np.clip(n @ ldir, 0, None) / np.pi + syn.irradiance_sh(env[:1, :9], n.reshape(-1, 3))[:, 0].reshape(H, W) / np.pi
    err = np.abs(img[..., 1] - exact)[inside]
    print(f"sphere vs analytic Lambert: max {err.max():.4f}, mean {err.mean():.5f} (peak {exact[inside].max():.3f})")
    assert inside.sum() > 0.7 * math.pi * (f * radius / dist) ** 2
    assert err.mean() < 0.003 and err.max() < 0.015
    # the stored ground truth (degree 4: light intensity * Y(w) + env) predicts the same shading up to the
    # SH truncation of the clamped cosine (A_3 = 0, A_4 = -pi/24)
    sh = env.copy()
    sh += rgb_l.T @ syn.sh_basis_np(ldir[None], 4)
    A = clamped_cosine_bands(4).numpy()
    assert np.isclose(syn.clamped_cosine_np(4)[0], math.pi) and np.isclose(A[1], 2 * math.pi / 3) and np.isclose(A[2], math.pi / 4)
    pred = syn.irradiance_sh(sh[:1], n.reshape(-1, 3))[:, 0].reshape(H, W) / np.pi
    err_sh = np.abs(img[..., 1] - pred)[inside]
    print(f"sphere vs degree-4 SH irradiance: max {err_sh.max():.4f}, mean {err_sh.mean():.4f}")
    assert err_sh.mean() < 0.02 * I and err_sh.max() < 0.06 * I


# --- dataset -----------------------------------------------------------------------------------------------------


def test_shard_format_and_ground_truth(tiny_dataset):
    cfg, out = tiny_dataset
    d = syn.load_dataset(out)
    n, H, W = 6, cfg.camera.height, cfg.camera.width
    expect = {"images": ((n, H, W, 3), np.uint8), "sh": ((n, 3, 25), np.float32),
              "landmarks": ((n, 468, 2), np.float32), "landmarks_proj": ((n, 468, 2), np.float32),
              "mask": ((n, H, W), np.uint8), "identity": ((n,), np.int32), "albedo": ((n,), np.float32),
              "rotation": ((n, 3, 3), np.float32), "light_dirs": ((n, 3, 3), np.float32),
              "light_intensity": ((n, 3), np.float32)}
    for k, (shape, dtype) in expect.items():
        assert d[k].shape == shape and d[k].dtype == dtype, k
    assert np.array_equal(d["identity"], np.arange(n) // 2)
    assert np.array_equal(d["index"], np.arange(n))
    # grey mode: equal channels; the ground truth is the lights' exact projection plus the environment
    assert np.array_equal(d["images"][..., 0], d["images"][..., 2])
    for i in range(n):
        dirs, rgb = d["light_dirs"][i], d["light_rgb"][i]
        used = np.linalg.norm(dirs, axis=1) > 0
        sh = d["env_sh"][i] + rgb[used].T @ syn.sh_basis_np(dirs[used], 4)
        assert np.allclose(sh, d["sh"][i], atol=1e-5)
        R = d["rotation"][i].astype(np.float64)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-5)
    assert np.all(np.isfinite(d["landmarks_proj"]))
    assert (d["mask"].mean(axis=(1, 2)) > 0.6).all()
    assert ((d["albedo"] > 0.01) & (d["albedo"] < 0.9)).all()


def test_deterministic_regardless_of_workers(tiny_dataset, sfm_dir, tmp_path):
    cfg, out = tiny_dataset
    out2 = tmp_path / "b"
    syn.render_dataset(cfg, out2, workers=2, model_dir=sfm_dir, progress=False)
    for s in ("shard_00000.npz", "shard_00001.npz"):
        assert (out / s).read_bytes() == (out2 / s).read_bytes(), s
    # a different seed gives different images
    with syn.FaceRenderer(replace(cfg, seed=cfg.seed + 1), sfm_dir) as r:
        other = r.render(0)["image"]
    assert not np.array_equal(other, syn.load_dataset(out)["images"][0])


def test_resume_renders_only_missing_shards(tiny_dataset, sfm_dir, tmp_path, monkeypatch):
    import json
    import shutil

    cfg, src = tiny_dataset
    out = tmp_path / "c"
    shutil.copytree(src, out)
    before = json.loads((out / "manifest.json").read_text())
    # simulate an interrupted run: the last shard never finished and its temp file was left behind
    (out / "shard_00001.npz").unlink()
    (out / ".shard_00001.npz.abc123.tmp.npz").write_bytes(b"partial")
    with pytest.raises(InputError, match="shard_00001.npz"):
        syn.load_dataset(out)
    from facelight_torch.synth import worker

    calls = []
    real = worker.render_shard
    monkeypatch.setattr(worker, "render_shard", lambda r, s, *a, **k: calls.append(s) or real(r, s, *a, **k))
    syn.render_dataset(cfg, out, workers=1, model_dir=sfm_dir, progress=False)
    assert calls == [1]
    after = json.loads((out / "manifest.json").read_text())
    key = lambda m: [(e["file"], e["first"], e["count"], e["sha256"]) for e in m["shards"]]  # noqa: E731
    assert after["complete"] and key(after) == key(before)  # the re-rendered shard has the same bytes
    assert not list(out.glob(".*.tmp*"))
    assert syn.load_dataset(out)["images"].shape[0] == 6
    # a complete dataset is not re-rendered at all
    calls.clear()
    syn.render_dataset(cfg, out, workers=1, model_dir=sfm_dir, progress=False)
    assert calls == []
    # a corrupt shard is named and re-rendered on resume
    p = out / "shard_00000.npz"
    p.write_bytes(p.read_bytes()[:-100])
    with pytest.raises(InputError, match="shard_00000.npz.*corrupt"):
        syn.load_dataset(out)
    syn.render_dataset(cfg, out, workers=1, model_dir=sfm_dir, progress=False)
    assert calls == [0] and syn.load_dataset(out)["sh"].shape == (6, 3, 25)
    # another config in the same folder is refused, naming the key
    with pytest.raises(Exception, match="face.yaw_deg"):
        syn.render_dataset(replace(cfg, face=replace(cfg.face, yaw_deg=1.0)), out, model_dir=sfm_dir, progress=False)


def test_projected_and_detected_landmarks_agree(sfm_dir):
    """Renders with a moderate light (the detector is not the thing under test): median and 95th percentile."""
    from facelight_torch.light.sh import azel_to_direction

    cfg = syn.SyntheticConfig(seed=11, images_per_identity=1)
    errs, found = [], 0
    rng = np.random.default_rng(0)
    with syn.FaceRenderer(cfg, sfm_dir) as r:
        for i in range(10):
            sc = r.sample_scene(i)
            sc.light_dirs = azel_to_direction(float(rng.uniform(-35, 35)), float(rng.uniform(-10, 30))).numpy().reshape(1, 3)
            sc.light_rgb = np.ones((1, 3))
            sc.env_sh[:] = 0
            sc.env_sh[:, 0] = 0.3 / np.pi * np.sqrt(4 * np.pi)
            o = r.render(sc)
            if np.isfinite(o["landmarks"]).all():
                found += 1
                errs.append(np.linalg.norm(o["landmarks"] - o["landmarks_proj"], axis=1))
    e = np.stack(errs)
    med, p95 = float(np.median(e)), float(np.percentile(e, 95))
    print(f"landmarks projected vs detected on {found}/10 renders: median {med:.2f} px, 95th {p95:.2f} px")
    assert found >= 8
    assert med < 5.0 and p95 < 15.0


# --- errors ------------------------------------------------------------------------------------------------------


def test_missing_face_model_names_the_path(tmp_path, capsys):
    from facelight_torch.cli import main
    from facelight_torch.synth.facemodel import FaceModelError

    missing = tmp_path / "no-sfm"
    with pytest.raises(FaceModelError, match="no-sfm.*sfm_shape_3448.bin.*eos"):
        syn.FaceRenderer(_tiny_cfg(), missing)
    cfgf = tmp_path / "c.yaml"
    cfgf.write_text("num_images: 2\nshard_size: 2\n")
    rc = main(["render-faces", "--config", str(cfgf), "--out", str(tmp_path / "o"), "--model-dir", str(missing),
               "--no-progress"])
    assert rc == 2
    assert "no-sfm" in capsys.readouterr().err


def test_unknown_config_key_is_named(tmp_path, capsys):
    from facelight_torch.cli import main

    p = tmp_path / "bad.yaml"
    p.write_text("camera:\n  hieght: 100\n")
    with pytest.raises(ConfigError, match="hieght"):
        load_config(syn.SyntheticConfig, p)
    p2 = tmp_path / "bad2.yaml"
    p2.write_text("light:\n  yale_prob: -1\n")
    with pytest.raises(ConfigError, match="yale_prob"):
        load_config(syn.SyntheticConfig, p2)
    assert main(["render-faces", "--config", str(p), "--out", str(tmp_path / "o")]) == 2
    assert "hieght" in capsys.readouterr().err


def test_bundled_configs_load():
    root = Path(__file__).resolve().parent.parent / "configs"
    assert load_config(syn.SyntheticConfig, root / "synthetic.yaml") == syn.SyntheticConfig()
    small = load_config(syn.SyntheticConfig, root / "synthetic-small.yaml")
    assert small.camera.colour and small.num_images == 512


def test_closing_a_rasterizer_leaves_other_renderers_working():
    # pyrender's OffscreenRenderer.delete() terminates the process-wide EGL display; closing one rasterizer
    # must not break another live one (the demo recorder and the compositor share a process)
    import trimesh

    sph = trimesh.creation.icosphere(subdivisions=2, radius=40.0)
    P = np.asarray(sph.vertices, np.float32)
    P[:, 2] -= 400.0
    cam = Camera(64, 64, 300.0, 32.0, 32.0)
    colours = np.full_like(P, 0.5)
    with syn.Rasterizer(64, 64) as keep:
        a = syn.Rasterizer(64, 64)
        a.render(cam, P, sph.faces, colours)
        a.close()
        img, alpha = keep.render(cam, P, sph.faces, colours)
    assert alpha.max() > 0.9 and np.isfinite(img).all()


def test_streamed_dataset_equals_loaded(tiny_dataset):
    from facelight_torch.synth.shards import ShardImages, iter_dataset

    cfg, out = tiny_dataset
    d = syn.load_dataset(out)
    small = syn.load_dataset(out, exclude=("images", "mask"))
    assert "images" not in small and "mask" not in small
    assert all(np.array_equal(small[k], d[k], equal_nan=True) for k in small)
    firsts = [e["first"] for e, a in iter_dataset(out, names=["index"])]
    assert firsts == [0, 3]
    bgr, grey = ShardImages(out), ShardImages(out, channel=1)
    assert len(bgr) == len(grey) == 6
    for i in range(6):
        assert np.array_equal(bgr[i], d["images"][i]) and np.array_equal(grey[i], d["images"][i, :, :, 1])
    assert grey._cur[1].shape[0] == 3  # one shard held, not the data set
    assert np.array_equal(bgr[-1], d["images"][5])
    with pytest.raises(IndexError):
        bgr[6]


def test_rasterizer_picture_equals_plain_pyrender():
    """The raw-GL rasteriser against the reference it replaced: pyrender FLAT | RGBA with the default material
    (vertex colours, 4x MSAA, back faces culled), bit for bit, on a coloured sphere seen partly from behind."""
    import pyrender
    import trimesh

    from facelight_torch.render.compositor import release_offscreen

    sph = trimesh.creation.icosphere(subdivisions=3, radius=40.0)
    P = np.asarray(sph.vertices, np.float32) @ np.array([[1, 0, 0], [0, 0.8, -0.6], [0, 0.6, 0.8]], np.float32)
    P[:, 2] -= 300.0
    rng = np.random.default_rng(0)
    colours = rng.uniform(0.0, 1.0, P.shape).astype(np.float32)
    cam = Camera(96, 80, 300.0, 45.5, 41.0)
    faces = np.asarray(sph.faces)[: 3 * len(sph.faces) // 4]  # an open mesh: some back faces show (culled)
    with syn.Rasterizer(96, 80) as r:
        rgb, alpha = r.render(cam, P, faces, colours)
    zmin, zmax = float(-P[:, 2].max()), float(-P[:, 2].min())
    scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 0.0], ambient_light=[0.0, 0.0, 0.0])
    scene.add(pyrender.IntrinsicsCamera(300.0, 300.0, 45.5, 41.0, znear=zmin * 0.5, zfar=zmax * 2.0), pose=np.eye(4))
    col = np.concatenate([colours, np.ones((len(P), 1), np.float32)], axis=1)
    scene.add(pyrender.Mesh([pyrender.Primitive(positions=P, indices=faces.astype(np.int32), color_0=col, mode=4)]))
    ren = pyrender.OffscreenRenderer(96, 80)
    try:
        c, _ = ren.render(scene, flags=pyrender.RenderFlags.FLAT | pyrender.RenderFlags.RGBA)
    finally:
        release_offscreen(ren)
    ref = c.astype(np.float32) / 255.0
    assert alpha.max() == 1.0 and 0.0 < (alpha > 0).mean() < 1.0
    assert np.array_equal(rgb, ref[..., :3]) and np.array_equal(alpha, ref[..., 3])
