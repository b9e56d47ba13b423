"""Whole-light scores (facelight_torch.light.scoring): checked against physics, not against the code's formulas."""
from __future__ import annotations

import math

import numpy as np
import pytest

from facelight_torch.errors import InputError
from facelight_torch.light.scoring import (LightScorer, best_scale, colour_error_deg, directional_irradiance, relative_rms,
                                           sh_irradiance, sphere_normals)
from facelight_torch.light.sh import sh_basis_np


def _mc_irradiance(normals, radiance_fn, n=200_000, seed=0):
    """Monte Carlo irradiance: integral of L(w) max(n.w, 0) dw over uniform directions (independent reference)."""
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(n, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    L = radiance_fn(w)
    return np.array([4 * math.pi * np.mean(L * np.maximum(w @ nn, 0)) for nn in normals])


def test_uniform_radiance_gives_pi_times_radiance():
    n = sphere_normals(50, facing_camera=False)
    sh = np.zeros((1, 9))
    sh[0, 0] = 2.0  # radiance 2 * Y00 everywhere
    E = sh_irradiance(n, sh)[:, 0]
    assert np.allclose(E, math.pi * 2.0 * 0.5 / math.sqrt(math.pi), rtol=1e-9)


def test_sh_irradiance_matches_monte_carlo_for_a_smooth_light():
    rng = np.random.default_rng(3)
    sh = rng.normal(size=(1, 9)) * 0.3
    sh[0, 0] = 3.0
    n = sphere_normals(12, facing_camera=False)
    ref = _mc_irradiance(n, lambda w: sh_basis_np(w, 2) @ sh[0])
    assert np.allclose(sh_irradiance(n, sh)[:, 0], ref, rtol=0.02, atol=0.02)


def test_directional_irradiance_cosine_law():
    n = np.array([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0]])
    d = np.array([[0, math.sin(math.radians(30)), math.cos(math.radians(30))]])
    E = directional_irradiance(n, d, np.array([[2.0, 1.0, 0.0]]))
    assert np.allclose(E[0], [2 * math.cos(math.radians(30)), math.cos(math.radians(30)), 0])
    assert np.allclose(E[1:], 0)


def test_scorer_exact_light_scores_near_zero_and_is_scale_free():
    rng = np.random.default_rng(1)
    dirs = rng.normal(size=(5, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    rgb = rng.uniform(0.2, 1.0, (5, 3))
    sh = rgb.T @ sh_basis_np(dirs, 4)  # the lights' own SH to degree 4
    sc = LightScorer()
    a, b = sc.score(sh, dirs, rgb), sc.score(7.5 * sh, dirs, rgb)
    assert a["sphere_rel_rms"] < 0.06 and a["colour_deg"] < 1.5  # only the SH truncation is left
    assert b["sphere_rel_rms"] == pytest.approx(a["sphere_rel_rms"], abs=1e-9)
    # a light from the opposite side is far worse
    wrong = rgb.T @ sh_basis_np(-dirs, 4)
    assert sc.score(wrong, dirs, rgb)["sphere_rel_rms"] > 5 * a["sphere_rel_rms"]


def test_scorer_objects_prt_of_an_unoccluded_surface():
    # an unoccluded vertex with normal n has PRT_lm = A_l Y_lm(n) (CONVENTIONS.md): its irradiance is the sphere's
    n = sphere_normals(100)
    A = np.repeat([math.pi, 2 * math.pi / 3, math.pi / 4], [1, 3, 5])
    prt = sh_basis_np(n, 2) * A
    d = np.array([[0.0, 0.6, 0.8]])
    rgb = np.ones((1, 3))
    est = sh_basis_np(np.array([[0.0, 0.0, 1.0]]), 2).repeat(3, 0)
    r = LightScorer(normals=n, objects={"disc": (prt, n)}).score(est, d, rgb)
    truth2 = np.repeat(sh_basis_np(d, 2), 3, 0)
    ref = relative_rms(r["scale"] * (prt @ est.T), prt @ truth2.T)
    assert r["disc_rel_rms"] == pytest.approx(ref)


def test_colour_error():
    assert colour_error_deg(np.ones((4, 3)), 2 * np.ones((4, 3))) == pytest.approx(0.0, abs=1e-6)
    assert colour_error_deg(np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]])) == pytest.approx(90.0)


def test_bad_input_is_a_clear_error():
    with pytest.raises(InputError, match="normals"):
        directional_irradiance(np.ones((3, 2)), np.ones((1, 3)), np.ones((1, 3)))
    with pytest.raises(InputError, match="rgb has"):
        directional_irradiance(np.ones((3, 3)), np.ones((2, 3)), np.ones((1, 3)))
    with pytest.raises(InputError, match="sh"):
        LightScorer().score(np.ones((2, 9)), np.ones((1, 3)), np.ones((1, 3)))


def test_scale_and_rms_name_mismatched_shapes():
    with pytest.raises(InputError, match=r"one shape, got \(2,\) and \(3,\)"):
        best_scale(np.ones(2), np.ones(3))
    with pytest.raises(InputError, match=r"one shape, got \(4, 3\) and \(3, 4\)"):
        relative_rms(np.ones((4, 3)), np.ones((3, 4)))
