"""EstimatorSettings.min_light_response: the directional search keeps only light directions the face can see.

The face here is independent of the filter's own rule: Lambertian positions (irradiance transfer A_l Y_lm(n)) whose
normals n_j cover a 60-degree cap around +z, so a light direction d is seen by a position where n_j . d > 0 and
by none where every n_j . d <= 0 (more than 150 degrees from +z). The checks use that geometry, the brute-force
reference solver and the other solver paths, never the response formula.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from facelight_torch.errors import ConfigError
from facelight_torch.light.core import angle_deg
from facelight_torch.light.estimator import LightEstimator
from facelight_torch.light.reference import reference_single
from facelight_torch.light.sh import clamped_cosine_bands, fibonacci_sphere, sh_basis_np

L = 4


@pytest.fixture(scope="module")
def face():
    n = fibonacci_sphere(2000, torch.float64).numpy()
    n = n[n[:, 2] > np.cos(np.radians(60))][:300]
    band = np.array([l for l in range(L + 1) for _ in range(2 * l + 1)])
    T = sh_basis_np(n, L) * clamped_cosine_bands(L).numpy()[band] * np.random.default_rng(0).uniform(0.2, 0.4, (len(n), 1))
    return T, n


def _seen(d: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """The largest cosine between a direction (..., 3) and any position's normal."""
    return (np.atleast_2d(d) @ normals.T).max(axis=1)


def _light(d, s=1.0, ambient=0.3):
    d = np.asarray(d, float) / np.linalg.norm(d)
    e = s * sh_basis_np(d, L)
    e[0] += ambient
    return e


def test_off_searches_the_whole_sphere(face):
    T, _ = face
    est = LightEstimator(T, solver="single", min_light_response=0.0)
    assert len(est.dirs) == 512 and len(est.fine_dirs) == 16 * 512


def test_candidates_are_the_directions_some_position_sees(face):
    T, n = face
    est = LightEstimator(T, solver="single", min_light_response=0.1)
    every = np.concatenate([est.dirs, est.fine_dirs])
    assert 100 < len(est.dirs) < 512
    assert _seen(every, n).min() > 0.25  # nothing that no position faces (nothing from behind the head)
    off = LightEstimator(T, solver="single", min_light_response=0.0)
    whole = np.concatenate([off.dirs, off.fine_dirs])
    kept = {tuple(d) for d in every}
    dropped = np.array([d for d in whole if tuple(d) not in kept])
    assert _seen(dropped, n).max() < 0.5  # nothing that a position sees within 60 degrees of its normal
    assert np.degrees(np.arccos(est.dirs[:, 2])).max() < 150


def test_flat_face_is_not_explained_by_a_light_from_behind(face):
    """The failure mode on the video model: a flat, frontally lit face taken for ambient + an unseen light."""
    T, n = face
    rng = np.random.default_rng(1)
    flips = 0
    for _ in range(4):
        I = 0.5 + rng.normal(0, 0.02, len(T))
        off = LightEstimator(T, solver="single", min_light_response=0.0).estimate(I)
        on = LightEstimator(T, solver="single", min_light_response=0.1).estimate(I)
        flips += _seen(off.direction, n)[0] < 0.25
        assert on.usable and _seen(on.direction, n)[0] > 0.25
    assert flips > 0, "the whole-sphere search never chose an unseen light: the case does not exercise the filter"


@pytest.mark.parametrize("d,ambient", [([0, 0, 1], 0.3), ([0.8, 0.3, 0.6], 0.1), ([-0.6, -0.5, 0.5], 0.5),
                                       ([0.2, 0.9, 0.3], 0.2), ([0.3, 0.2, -1.0], 0.4)])
def test_search_finds_the_optimum_of_its_candidates_on_every_path(face, d, ambient):
    """The compiled, generic and torch (exported) paths agree with a brute force over the same candidate set; a
    seen light is found within the fine grid's resolution; the ONNX graph's table holds the same candidates."""
    from facelight_torch.light.fast_single import FastSingleEstimator
    from facelight_torch.light.torch_estimator import TorchLightEstimator

    T, n = face
    d = np.asarray(d, float) / np.linalg.norm(d)
    I = T @ _light(d, ambient=ambient)
    est = LightEstimator(T, solver="single", min_light_response=0.1)
    ref = reference_single(T, I, directions=np.concatenate([est.dirs, est.fine_dirs]))
    fast = est.estimate(I)
    est.use_kernel = False
    generic = est.estimate(I)
    with torch.no_grad():
        tor = TorchLightEstimator(T, est.settings, dtype=torch.float64).solve(torch.from_numpy(I[None, :, None]))
    assert int(tor["status"][0]) == 0 and angle_deg(tor["direction"][0].numpy(), ref.direction) < 0.5
    for r in (fast, generic):
        assert r.usable and angle_deg(r.direction, ref.direction) < 0.5
    if _seen(d, n)[0] > 0.5:
        assert angle_deg(fast.direction, d) < 2.0
    else:  # a light no position sees well: whatever is estimated is a direction the face sees
        assert _seen(fast.direction, n)[0] > 0.25
    graph = FastSingleEstimator(T, est.settings)
    assert np.allclose(graph.dirs_all.numpy(), np.concatenate([est.dirs, est.fine_dirs]), atol=1e-6)


def test_bad_settings_are_clear_errors(face):
    T, _ = face
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ConfigError, match="min_light_response"):
            LightEstimator(T, solver="single", min_light_response=bad)
    with pytest.raises(ConfigError, match="min_light_response"):
        LightEstimator(T[:, :4] * 0 + np.array([1.0, 0, 0, 1.0]), solver="single", min_light_response=0.9999)
