"""The float32 screen of the fused kernel's direction searches (light/kernels.py ``_screened_best``,
``_screened_best_full``) against the exact float64 searches it stands in for (the previous kernel's BLAS ``Y G``
search ``_best_of_rows`` and the two-call path's ``search_single``, both unchanged) and against the brute-force
non-negative pair fit of :func:`facelight_torch.light.reference.nonneg_pair` on the rows themselves.

The screen keeps every candidate whose rigorous float32 lower bound reaches the screen's upper bound of the
minimum and re-scores those exactly, so it must return the exact search's winner, with its objective (to the
last bits of a BLAS product), on every metric: frames with missing positions, near-ties built on purpose, and flat
objectives (many survivors: the exact search takes over).
"""
from __future__ import annotations

import numpy as np
import pytest

from facelight_torch.light import kernels as KK
from facelight_torch.light.model import FaceLightModel, default_model_path
from facelight_torch.light.reference import nonneg_pair


def _fused(ff):
    m = FaceLightModel.load(default_model_path()).with_settings(landmark_pull=False, fine_factor=ff)
    e = m.estimator
    f = KK.FusedSingle(e, m.positions.triangles, m.positions.barycentric, 0.06)
    d = f.dims
    D, K, NB, NBP, F = d[KK._D], d[KK._K], d[KK._NB], d[KK._NBP], d[KK._F]
    assert NBP > 0  # the default model's blocks fit
    v = {"D": D, "K": K, "NB": NB, "F": F, "e": e,
         "Yfine": f.cf[d[KK._oYF]:d[KK._oYF] + F * K].reshape(F, K),
         "Ydirs": f.cf[d[KK._oY]:d[KK._oY] + D * K].reshape(D, K),
         "blocks": f.cs[d[KK._oFB]:d[KK._oFB] + D * K * NBP].reshape(D, K, NBP),
         "YdT32": f.cs[d[KK._oYD32]:d[KK._oYD32] + K * D].reshape(K, D),
         "dmax": f.cf[d[KK._oDM]:d[KK._oDM] + D], "fq": f.cf[d[KK._oFQ]:d[KK._oFQ] + D * 2 * NBP].reshape(D, 2, NBP),
         "nb": f.ci[d[KK._oNB]:d[KK._oNB] + D * NB].reshape(D, NB), "cnt": f.ci[d[KK._oCNT]:d[KK._oCNT] + D],
         "ymax": f.cf[d[KK._oPA] + 9]}
    return v


@pytest.fixture(scope="module", params=[16, 64], ids=["ff16", "ff64"])
def grid(request):
    return _fused(request.param)


def _scratch(g, n):
    K = g["K"]
    return (np.zeros((K, K), np.float32), np.zeros((3, K), np.float32), np.zeros((6, n), np.float32), np.zeros(n),
            np.zeros(K), np.zeros((24, K)), np.zeros((24, K)))


def _problems(g, rng, n):
    """(valid mask, b, coarse index) triples like frames: a random valid subset of the model's rows, the
    luminance of an ambient + one light (random direction near the face's front, or a near-tie between two fine
    candidates of one coarse direction), noise."""
    T = g["e"].T
    J, K = T.shape
    for i in range(n):
        valid = rng.random(J) > rng.choice([0.03, 0.1, 0.3, 0.6])
        c = int(rng.integers(g["D"]))
        cand = g["nb"][c, :g["cnt"][c]]
        if i % 3 == 2:  # halfway between two neighbouring candidates: their objectives nearly tie
            y = 0.5 * (g["Yfine"][cand[0]] + g["Yfine"][cand[1]])
        else:
            y = g["Yfine"][cand[int(rng.integers(len(cand)))]]
        light = rng.uniform(0.1, 2.0) * np.eye(K)[0] + rng.uniform(0.2, 3.0) * y
        Tv = T[valid]
        yv = Tv @ light + rng.normal(0, rng.choice([1e-4, 0.01, 0.1]), len(Tv))
        yield valid, Tv, yv, c


def test_screen_finds_the_exact_fine_winner(grid):
    """Frames with missing positions: the fine candidates of a coarse direction, screened, against the exact
    BLAS search and the brute-force fit on the rows."""
    g = grid
    rng = np.random.default_rng(0)
    Gp, W3, sc, flo, gy, Ys, GYs = _scratch(g, g["NB"])
    n_screened = 0
    for valid, Tv, yv, c in _problems(g, rng, 90):
        G = Tv.T @ Tv
        b = Tv.T @ yv
        nb, cnt = g["nb"][c], int(g["cnt"][c])
        r, f, a, s, n = KK._screened_best(g["blocks"][c], g["Ydirs"][c], g["dmax"][c], g["Yfine"], nb, cnt, False, G,
                                          b, g["ymax"], Gp, W3, sc, flo, gy, Ys, GYs, 24)
        Yc = np.ascontiguousarray(g["Yfine"][nb[:cnt]])
        i, fe, ae, se = KK._best_of_rows(Yc, Yc @ G, cnt, b, G[0, 0])
        if r == -2:  # too many survivors: the caller runs the exact search
            continue
        n_screened += 1
        assert r == nb[i], (c, n)
        np.testing.assert_allclose([f, a, s], [fe, ae, se], rtol=1e-12)  # (BLAS rounding of a 1-row Y G)
        # the brute-force fit on the rows: the winner's residual is the smallest (to rounding)
        ra, rs, res = nonneg_pair(Tv[:, 0], Tv @ Yc.T, yv)
        assert res[i] <= res.min() * (1 + 1e-9) + 1e-12 * (yv @ yv)
        assert n < cnt  # the screen excluded candidates
    assert n_screened >= 80


def test_screen_finds_the_exact_coarse_winner(grid):
    """Many positions missing: the coarse grid, screened (no reference row), against the exact BLAS search."""
    g = grid
    rng = np.random.default_rng(1)
    Gp, W3, sc, flo, gy, Ys, GYs = _scratch(g, max(g["NB"], g["D"]))
    D = g["D"]
    zero = np.zeros(g["K"])
    n_screened = 0
    for valid, Tv, yv, c in _problems(g, rng, 45):
        G = Tv.T @ Tv
        b = Tv.T @ yv
        r, f, a, s, n = KK._screened_best(g["YdT32"], zero, g["ymax"], g["Ydirs"], g["nb"][0], D, True, G, b,
                                          g["ymax"], Gp, W3, sc, flo, gy, Ys, GYs, 24)
        i, fe, ae, se = KK._best_of_rows(g["Ydirs"], g["Ydirs"] @ G, D, b, G[0, 0])
        if r == -2:
            continue
        n_screened += 1
        assert r == i
        np.testing.assert_allclose([f, a, s], [fe, ae, se], rtol=1e-12)
    assert n_screened >= 40


def test_screen_all_valid_matches_the_two_call_search(grid):
    """Every position valid: the screen of ``y . b`` with the precomputed terms against the two-call path's
    ``search_single`` over the same candidates."""
    g = grid
    e = g["e"]
    rng = np.random.default_rng(2)
    T = e.T
    sc = np.zeros((6, g["NB"]), np.float32)
    flo = np.zeros(g["NB"])
    w = np.zeros(g["K"], np.float32)
    for _, _, _, c in _problems(g, rng, 60):
        y = e.Yfine[e.fine_nb[c, int(rng.integers(4))]]
        yv = T @ (rng.uniform(0.1, 2) * np.eye(g["K"])[0] + rng.uniform(0.2, 3) * y) + rng.normal(0, 0.01, len(T))
        b = T.T @ yv
        nb, cnt = g["nb"][c], int(g["cnt"][c])
        r, f, a, s, n = KK._screened_best_full(g["blocks"][c], g["Ydirs"][c], g["dmax"][c], g["Yfine"], nb, cnt,
                                               g["fq"][c], e._G_full[0, 0], b, g["ymax"], w, sc, flo, 24)
        assert r >= 0 and n < cnt
        # the two-call path's search (original fine grid order: its candidate list for this coarse direction)
        i, fe, ae, se = KK.search_single(e.Yfine, e.fine_nb[c], e._YG0_fine, e._yGy_fine, b, e._G_full[0, 0])
        assert np.array_equal(g["Yfine"][r], e.Yfine[i]) and f == fe and (a, s) == (ae, se)


def test_flat_objective_falls_back_to_the_exact_search(grid):
    """A face lit by ambient light only, nearly noise-free: every candidate nearly ties, more survive than the
    cap, and the screen says so (-2) instead of guessing."""
    g = grid
    T = g["e"].T
    valid = np.arange(len(T)) % 7 != 0
    Tv = T[valid]
    yv = Tv[:, 0] * 1.3 + Tv @ g["Yfine"][g["nb"][5, 0]] * 1e-9
    G, b = Tv.T @ Tv, Tv.T @ yv
    Gp, W3, sc, flo, gy, Ys, GYs = _scratch(g, g["NB"])
    r, *_ , n = KK._screened_best(g["blocks"][5], g["Ydirs"][5], g["dmax"][5], g["Yfine"], g["nb"][5],
                                  int(g["cnt"][5]), False, G, b, g["ymax"], Gp, W3, sc, flo, gy, Ys, GYs, 24)
    assert r == -2 and n > 24


def test_screened_coarse_matches_the_two_call_grid_search(grid):
    """The coarse search with the all-valid metric's terms (also the imputed search of frames with a few missing
    positions), screened, against the two-call path's ``grid_single_pre``."""
    g = grid
    e = g["e"]
    rng = np.random.default_rng(3)
    T = e.T
    D, K = g["D"], g["K"]
    Y32T = np.ascontiguousarray(e.Ydirs.T, np.float32)
    YT = np.ascontiguousarray(e.Ydirs.T)
    w, A, flo = np.zeros(K, np.float32), np.zeros(D, np.float32), np.zeros(D)
    for i in range(40):
        y = e.Ydirs[int(rng.integers(D))]
        if i % 4 == 3:  # halfway between two coarse directions
            y = 0.5 * (y + e.Ydirs[int(rng.integers(D))])
        yv = T @ (rng.uniform(0.1, 2) * np.eye(K)[0] + rng.uniform(0.2, 3) * y) + rng.normal(0, 0.05, len(T))
        b = T.T @ yv
        r, f, a, s, n = KK._screened_coarse(Y32T, YT, b, e._G_full[0, 0], e._YG0_full, e._yGy_full, e._inv_det_full,
                                            e._inv_yy_full, g["ymax"], w, A, flo, 24)
        want = KK.grid_single_pre(e.Ydirs, b, e._G_full[0, 0], e._YG0_full, e._yGy_full, e._inv_det_full,
                                  e._inv_yy_full)
        assert r >= 0 and n < D
        assert r == want[0]
        np.testing.assert_allclose([f, a, s], want[1:], rtol=1e-12)
