"""The closed-form fit on observations read block by block (one block per shard) gives the model of the
all-in-memory fit: the same positions, T equal to the one-shot solver of light/rtf.py and to an independent
numpy lstsq per position, the same noise level; evaluation and CV streams agree with memory."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from facelight_torch.face.positions import SamplePositions
from facelight_torch.light.rtf import fit_rtf, position_reliability, select_positions
from facelight_torch.light.sh import sh_basis
from train.fit import FitOptions, ObservationBlocks, Observations, evaluate_observations, fit_model, normalised


def _data(seed=0, N=400, J=70, degree=2):
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(J, 3))
    normals[:, 2] = np.abs(normals[:, 2]) + 0.5
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    dirs = rng.normal(size=(N, 3))
    dirs[:, 2] = np.abs(dirs[:, 2])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    albedo = rng.uniform(0.3, 0.9, N)
    I = albedo[:, None] * (np.clip(dirs @ normals.T, 0, None) / np.pi + 0.1)
    I *= 1 + 0.03 * rng.normal(size=I.shape) * np.linspace(0.2, 3, J)  # positions of different reliability
    I[rng.random(I.shape) < 0.05] = np.nan  # scattered missing samples
    I[:, :6][rng.random((N, 6)) < 0.4] = np.nan  # positions missing in many images (coverage < 0.8)
    I[:, 6] = np.nan
    I[:20, 6] = 0.2  # seen in 20 images only: dropped before the fit
    Y = sh_basis(torch.from_numpy(dirs), degree).numpy()
    Y[:, 0] += 0.1 * np.sqrt(4 * np.pi) / np.pi
    pos = SamplePositions(np.tile([0, 1, 2], (J, 1)), np.full((J, 3), 1 / 3), rng.uniform(-1, 1, (J, 2)))
    person = np.array([f"id{i // 4}" for i in range(N)])
    obs = Observations(I.astype(np.float32), Y, person, np.zeros(N, bool), dirs, [str(i) for i in range(N)], albedo)
    return obs, pos


def _blocks(obs, cuts=(0, 97, 100, 256, 399, 400)):
    parts = [obs.intensities[a:b] for a, b in zip(cuts[:-1], cuts[1:])]
    return ObservationBlocks.from_blocks(parts, obs.lights, obs.person, obs.frontal, obs.directions, obs.names,
                                         obs.albedo)


def test_streamed_fit_is_the_in_memory_fit():
    obs, pos = _data()
    opts = FitOptions(num_points=40, degree=2, ridge_fit=1e-3, weight_positions=True)
    m_mem = fit_model(obs, pos, opts)
    m_str = fit_model(_blocks(obs), pos, opts)
    assert m_str.meta["columns"] == m_mem.meta["columns"]
    assert np.abs(m_str.T - m_mem.T).max() <= 1e-10 * np.abs(m_mem.T).max()
    assert m_str.settings.noise_sigma == pytest.approx(m_mem.settings.noise_sigma, rel=1e-10)
    np.testing.assert_allclose(m_str.position_weights, m_mem.position_weights, rtol=1e-10)
    assert m_str.meta["training_images"] == m_mem.meta["training_images"] == 400
    assert m_str.meta["training_persons"] == m_mem.meta["training_persons"]

    # the all-in-memory solution: the one-shot torch solver and the percentile rule on its residual
    In, ok = normalised(obs, opts.black_level)
    K = 9
    A, Y = In[ok], obs.lights[ok][:, :K]
    cand = np.flatnonzero(np.isfinite(A).sum(0) >= max(3 * K, 10))
    assert 6 not in cand
    T_dense = fit_rtf(A[:, cand], Y, ridge=1e-3)
    score = position_reliability(T_dense, A[:, cand], Y)
    cov = np.isfinite(A[:, cand]).mean(0)
    score = np.where(cov >= 0.8, score, score.max() + 1.0 + (1.0 - cov))
    keep = cand[select_positions(score, 40)]
    assert m_str.meta["columns"] == keep.tolist()
    T_ref = fit_rtf(A[:, keep], Y, ridge=1e-3).numpy()
    assert np.abs(m_str.T - T_ref).max() <= 1e-10 * np.abs(T_ref).max()

    # independent: numpy lstsq per position on its observed rows, the ridge as extra rows sqrt(l s) I
    for c, j in enumerate(keep):
        v = np.isfinite(A[:, j])
        s = (Y[v] ** 2).sum(0).mean()  # mean diagonal of the position's Gram matrix
        M = np.vstack([Y[v], np.sqrt(1e-3 * s) * np.eye(K)])
        t = np.linalg.lstsq(M, np.concatenate([A[v, j], np.zeros(K)]), rcond=None)[0]
        np.testing.assert_allclose(m_str.T[c], t, rtol=1e-8, atol=1e-10 * np.abs(t).max())


def test_streamed_evaluation_and_subsets_match_memory():
    obs, pos = _data(1, N=200)
    m = fit_model(obs, pos, FitOptions(num_points=30, degree=2))
    cols = np.array(m.meta["columns"])
    te = np.arange(200) % 3 == 0
    r_mem = evaluate_observations(m, obs.subset(te), cols)
    r_str = evaluate_observations(m, _blocks(obs, (0, 50, 51, 200)).subset(te), cols)
    np.testing.assert_array_equal(r_str["flagged"], r_mem["flagged"])
    np.testing.assert_allclose(r_str["angle"], r_mem["angle"], equal_nan=True)
    # a subset and a column view read back as the same numbers
    ob = _blocks(obs, (0, 50, 51, 200)).subset(~te).columns(cols)
    mem = ob.to_memory()
    np.testing.assert_array_equal(mem.intensities, obs.intensities[~te][:, cols])
    assert mem.names == [n for n, t in zip(obs.names, te) if not t] and len(ob) == int((~te).sum())


def test_blocks_need_the_albedo():
    obs, _ = _data(2, N=10, J=20)
    with pytest.raises(ValueError, match="albedo"):
        ObservationBlocks.from_blocks([obs.intensities], obs.lights, obs.person, obs.frontal, obs.directions)
