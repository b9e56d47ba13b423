"""Refinement: does not increase the loss on a tiny synthetic problem, keeps T near T0, gradients reach T."""
import math

import numpy as np
import pytest
import torch

from facelight_torch.light.estimator import EstimatorSettings
from facelight_torch.light.sh import clamped_cosine_bands, band_of_index, sh_basis
from facelight_torch.light.torch_estimator import TorchLightEstimator


def _problem(J=80, N=60, L=2, seed=0):
    rng = np.random.default_rng(seed)
    n = rng.standard_normal((J, 3))
    n[:, 2] = np.abs(n[:, 2]) + 0.5
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    A = clamped_cosine_bands(L)[band_of_index(L)].numpy()
    T = sh_basis(torch.from_numpy(n), L).numpy() * A / math.pi  # a lit sphere patch
    d = rng.standard_normal((N, 3))
    d[:, 2] = np.abs(d[:, 2]) + 0.3
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    E = 0.3 * np.eye(1, (L + 1) ** 2)[0] + sh_basis(torch.from_numpy(d), L).numpy()
    I = (E @ T.T) * rng.uniform(0.5, 1.5, (N, 1)) + 0.01 * rng.standard_normal((N, J))
    T_noisy = T * (1 + 0.1 * rng.standard_normal(T.shape))  # an imperfect "closed-form" starting point
    return T_noisy, I.clip(0, 0.95), d


def test_refinement_does_not_increase_loss_and_stays_anchored():
    from train.config import RefineConfig
    from train.refine import refine_T

    torch.set_num_threads(1)
    T0, I, d = _problem()
    est = TorchLightEstimator(T0, EstimatorSettings(solver="single", directions=64, noise_sigma=0.05))
    cfg = RefineConfig(enabled=True, steps=25, lr=2e-3, anchor=10.0, light_weight=1.0, photometric_weight=0.1,
                       batch_size=32)
    lab = np.ones(len(I), bool)
    lab[::3] = False
    r = refine_T(est, I, d, lab, cfg, seed=0)
    assert r["after"]["total"] <= r["before"]["total"] + 1e-9
    T1 = est.T.detach().numpy()
    assert np.linalg.norm(T1 - T0) / np.linalg.norm(T0) < 0.1
    assert np.isfinite(T1).all()


@pytest.mark.parametrize("solver", ["single", "ls", "ridge"])
def test_gradients_reach_T(solver):
    T0, I, _ = _problem(J=40, N=4)
    est = TorchLightEstimator(T0, EstimatorSettings(solver=solver, directions=32))
    nrm = est.normalise(torch.tensor(I, dtype=torch.float32)[..., None])
    out = est.solve_normalised(nrm["y4"], nrm["ok"], soft_temperature=0.05)
    loss = out["E"].square().sum() + (out["soft_direction"].sum() if "soft_direction" in out else 0)
    loss.backward()
    g = est.rtf.weight.grad
    assert g is not None and torch.isfinite(g).all() and g.abs().sum() > 0


def test_refine_model_and_config(tmp_path):
    from facelight_torch.config import ConfigError, load_config
    from facelight_torch.light.model import FaceLightModel, default_model_path
    from facelight_torch.face.positions import SamplePositions
    from train.config import RefineConfig, TrainConfig
    from train.fit import Observations
    from train.refine import refine_model

    base = FaceLightModel.load(default_model_path())
    T0, I, d = _problem(J=40, N=30, L=4)
    pos = base.positions.subset(np.arange(40))
    m = FaceLightModel(pos, T0, EstimatorSettings(solver="single", directions=32), meta={"name": "tiny"})
    obs = Observations(I, np.zeros((30, 25)), np.array(["p"] * 30), np.zeros(30, bool), d, [])
    m2 = refine_model(m, RefineConfig(steps=5, batch_size=8), obs, progress=False)
    assert m2.T.shape == m.T.shape and "refine" in m2.meta
    assert m2.meta["refine"]["after"]["total"] <= m2.meta["refine"]["before"]["total"] + 1e-6
    p = tmp_path / "c.yaml"
    p.write_text("refine: {enabled: true, stpes: 3}\n")
    with pytest.raises(ConfigError, match="stpes"):
        load_config(TrainConfig, p)
    p.write_text("refine: {enabled: true, temperature: 0}\n")
    with pytest.raises(ConfigError, match="temperature"):
        load_config(TrainConfig, p)
