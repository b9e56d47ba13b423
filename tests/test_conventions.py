"""CONVENTIONS.md on real data: the axes of Yale B lights, images and estimates agree."""
import numpy as np

from facelight_torch.light.model import FaceLightModel, default_model_path
from facelight_torch.face.sampling import sample_bilinear
from facelight_torch.yale import detect_landmarks, load_yale, subject_landmarks


def test_pixel_origin_is_the_top_left_corner_in_every_sampler():
    """Pixel (i, j) is read exactly at (i + 0.5, j + 0.5) by the numpy, compiled, torch and exported samplers."""
    import torch

    from facelight_torch.face.sampling import sample_bilinear_torch, sample_image
    from facelight_torch.light.torch_estimator import TorchLightEstimator

    img = np.arange(12, dtype=np.float32).reshape(3, 4)  # value = 4 row + column
    pts = np.array([[0.5, 0.5], [3.5, 2.5], [2.0, 1.0], [1.5, 0.5]])
    want = [0.0, 11.0, (1 + 2 + 5 + 6) / 4, 1.0]  # centres of (0, 0) and (3, 2); the corner of four; (1, 0)
    np.testing.assert_allclose(sample_bilinear(img, pts), want)
    assert np.isnan(sample_bilinear(img, np.array([[0.49, 1.0], [3.51, 1.0]]))).all()  # beyond the outer centres
    v, ok = sample_bilinear_torch(torch.from_numpy(img)[None], torch.from_numpy(pts))
    np.testing.assert_allclose(v[:, 0].numpy(), want, rtol=1e-6)
    assert bool(ok.all())
    u8 = np.zeros((5, 6), np.uint8)
    u8[3, 4] = 255  # one bright pixel: column 4, row 3
    on = np.array([[4.5, 3.5], [4.0, 3.0]])
    np.testing.assert_allclose(sample_image(u8, on, 0.0), [1.0, 0.25], atol=1e-6)
    est = TorchLightEstimator(np.ones((2, 4)))
    est.footprint = 0.0
    vals, ok = est.sample(torch.from_numpy(np.repeat(u8[:, :, None], 3, 2)), torch.from_numpy(on).float())
    np.testing.assert_allclose(vals[:, 0].numpy(), [1.0, 0.25], atol=1e-6)


def test_a_projected_point_lands_on_its_pixel_in_a_plain_pyrender(tmp_path):
    """Camera.project and a default-material pyrender agree on the pixel origin: a point projected to the centre of
    pixel (column 20, row 10) is drawn centred on that pixel (a plain pyrender render, not the project's rasterizer)."""
    import os

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyrender
    import trimesh

    from facelight_torch.camera import Camera
    from facelight_torch.render.compositor import release_offscreen

    cam = Camera.for_frame(64, 48, focal=100.0)
    z = -200.0
    target = np.array([20.5, 10.5])
    P = cam.ray(target) * (z / cam.ray(target)[2])  # the 3D point on that pixel's ray at depth 200
    np.testing.assert_allclose(cam.project(P), target)
    half = 1.3 * (-z) / cam.focal  # a square 2.6 px wide around the point: covers 3 x 3 pixel centres
    quad = trimesh.Trimesh(P + np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]]),
                           [[0, 1, 2], [0, 2, 3]], process=False)
    scene = pyrender.Scene(bg_color=[0, 0, 0, 1], ambient_light=[1.0, 1.0, 1.0])
    scene.add(pyrender.Mesh.from_trimesh(quad, smooth=False))
    scene.add(cam.pyrender_camera(znear=1.0, zfar=1e4))
    r = pyrender.OffscreenRenderer(cam.width, cam.height)
    try:
        colour, _ = r.render(scene, flags=pyrender.RenderFlags.FLAT)
    finally:
        release_offscreen(r)
    rows, cols = np.nonzero(colour[..., 0] > 0)
    # with a half-pixel error the square would cover 2 x 2 or 2 x 3 centres around a pixel corner instead
    assert len(rows) == 9 and rows.mean() == 10 and cols.mean() == 20


def test_yale_light_on_subjects_right_is_image_left_and_minus_x(yale_dir):
    ds = load_yale(yale_dir, ["yaleB01"])
    by_name = {im.path.name: im for im in ds.images}
    left_lit = by_name["yaleB01_P00A+070E+00.pgm"]  # positive azimuth: the subject's right = image left
    img = left_lit.image.astype(float)
    assert img[:, :84].mean() > 1.5 * img[:, 84:].mean()
    assert left_lit.direction[0] < -0.9
    # the bundled model estimates a light from -x (image left), and from +y for a light above
    lm = subject_landmarks(ds, detect_landmarks(ds))
    model = FaceLightModel.load(default_model_path())
    i = ds.images.index(left_lit)
    r = model.estimate_image(left_lit.image, lm[i])
    assert r.usable and r.direction[0] < -0.8
    above = by_name["yaleB01_P00A+000E+45.pgm"]
    r = model.estimate_image(above.image, lm[ds.images.index(above)])
    assert r.usable and r.direction[1] > 0.5 and r.direction[2] > 0.4


def test_compiled_bgr_sampling_matches_the_numpy_footprint():
    """The compiled 3-channel path (linear table) against the plain numpy footprint on image / 255: same missing
    positions (taps outside the span of pixel centres, NaN points), same values."""
    from facelight_torch.face.sampling import sample_footprint, sample_image

    rng = np.random.default_rng(0)
    for H, W in ((48, 64), (5, 7), (2, 2)):
        img = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        pts = np.stack([rng.uniform(-1, W + 1, 300), rng.uniform(-1, H + 1, 300)], 1)
        pts[:5] = np.nan
        pts[5], pts[6] = [0.5, 0.5], [W - 0.5, H - 0.5]
        for r in (0.0, 0.3, 1.5):
            got = sample_image(img, pts, r)
            want = sample_footprint(img.astype(np.float64) / 255.0, pts, r)
            assert np.array_equal(np.isnan(got).any(1), np.isnan(want).any(1)), (H, W, r)
            ok = ~np.isnan(want).any(1)
            assert ok.sum() > 10 or H == 2
            np.testing.assert_allclose(got[ok], want[ok], atol=2e-6)


def test_camera_functions_name_bad_shapes():
    import pytest

    from facelight_torch.camera import Camera, directional_light_pose, euler_angles
    from facelight_torch.errors import InputError

    cam = Camera.for_frame(64, 48)
    with pytest.raises(InputError, match=r"points must be camera-frame \(\.\.\., 3\), got shape \(4, 2\)"):
        cam.project(np.zeros((4, 2)))
    with pytest.raises(InputError, match=r"pixels must be \(\.\.\., 2\), got shape \(3,\)"):
        cam.ray(np.zeros(3))
    with pytest.raises(InputError, match=r"rotation must be \(3, 3\), got shape \(9,\)"):
        euler_angles(np.eye(3).ravel())
    with pytest.raises(InputError, match=r"light direction must be a finite non-zero \(3,\) vector, got \[0.0, 0.0, 0.0\]"):
        directional_light_pose([0.0, 0.0, 0.0])
