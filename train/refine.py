"""End-to-end refinement of the RTF layer (after the closed-form fit), with kornia photometric losses.

For every training face the pipeline is: sampled intensities -> :class:`TorchLightEstimator` (median
normalisation, normal equations, direction search, 2x2 non-negative solve) -> light E(T) -> shading
``T E`` (:func:`facelight_torch.light.shading.sh_shading`) -> re-rendered sample intensities, compared with the
observed ones. The sampling does not depend on T, so faces are sampled once (the :class:`Observations` the
closed-form fit uses) and the graph from there on is differentiable in T:

- photometric loss (all faces; labelled ones weighted by ``photometric_weight``, unlabeled by
  ``unlabeled_weight``): ``kornia.losses.charbonnier_loss`` of re-rendered vs observed normalised intensities,
  in units of the model's noise level (robust to beards, hair, highlights); the light is the estimator's own
  (ambient + one directional light at the chosen direction, amplitudes differentiable in T);
- light loss (labelled faces): ``1 - cos`` between the true direction and the estimator's soft-argmin direction
  over the direction grid (weights ``softmax(-(RSS_d - RSS_min) / (t RSS_min))``, differentiable in T);
- anchor ``anchor * ||T - T0||^2 / ||T0||^2`` keeps T near the closed-form fit so the light keeps its meaning.

``refine_model(model, cfg, obs)`` returns a new :class:`FaceLightModel` (same positions and settings, refined
T, ``meta["refine"]`` with the losses before and after). ``python -m train.refine_study --evaluate``
runs the subject-disjoint before/after experiment on Yale B.

Example (40 positions of the default model, 30 faces rendered from its own T under random lights):
    >>> from train.config import RefineConfig
    >>> from train.fit import Observations
    >>> from facelight_torch.light.estimator import EstimatorSettings
    >>> from facelight_torch.light.model import FaceLightModel
    >>> from facelight_torch.light.sh import sh_basis_np
    >>> rng = np.random.default_rng(0)
    >>> d = rng.normal(size=(30, 3)) + [0, 0, 2]; d /= np.linalg.norm(d, axis=1, keepdims=True)
    >>> small = FaceLightModel(model.positions.subset(np.arange(40)), model.T[:40],
    ...                        EstimatorSettings(solver="single", directions=32))
    >>> lights = sh_basis_np(d, 4) + 0.3 * np.eye(25)[0]                            # (30, 25) known lights
    >>> I = lights @ small.T.T; I *= 0.4 / np.median(I)                               # (30, 40) intensities
    >>> obs = Observations(I, lights, np.array(["p"] * 30), np.zeros(30, bool), d, [])
    >>> refined = refine_model(small, RefineConfig(steps=3, batch_size=8), obs, progress=False)
    >>> refined.T.shape, "refine" in refined.meta
    ((40, 25), True)
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from facelight_torch.errors import FacelightError

__all__ = ["refine_model", "refine_T"]


def _losses(est, y4, ok, dirs, labeled, cfg, T0, noise):
    """Total loss and its parts for one batch (tensors)."""
    import kornia

    from facelight_torch.light.shading import sh_shading

    out = est.solve_normalised(y4, ok, soft_temperature=cfg.temperature)
    Tw = est._Tw()
    pred = sh_shading(Tw, out["E"][:, None, :])[..., 0]  # (B, J): re-rendered normalised intensities
    y = y4[..., 0]
    per = kornia.losses.charbonnier_loss(pred / noise, y / noise, reduction="none") * ok  # (B, J)
    photo = per.sum(-1) / torch.clamp_min(ok.sum(-1), 1.0)  # (B,)
    lab = labeled.to(photo.dtype)
    unl = 1.0 - lab
    n_l = torch.clamp_min(lab.sum(), 1.0)
    n_u = torch.clamp_min(unl.sum(), 1.0)
    photo_l = (photo * lab).sum() / n_l
    photo_u = (photo * unl).sum() / n_u
    if "soft_direction" in out:
        cosang = (out["soft_direction"] * dirs).sum(-1)
    else:
        cosang = (out["direction"] * dirs).sum(-1)
    light = ((1.0 - cosang) * lab).sum() / n_l
    anchor = ((est.T - T0) ** 2).sum() / (T0 ** 2).sum()
    total = (cfg.photometric_weight * photo_l + cfg.unlabeled_weight * photo_u + cfg.light_weight * light
             + cfg.anchor * anchor)
    parts = {"total": total, "photometric": photo_l, "photometric_unlabeled": photo_u, "light": light,
             "anchor": anchor}
    return total, {k: float(v.detach()) for k, v in parts.items()}


def refine_T(est, I: np.ndarray, directions: np.ndarray, labeled: np.ndarray, cfg, seed: int = 0,
             progress: bool = False) -> dict:
    """Refine ``est.T`` (a :class:`TorchLightEstimator`) in place on raw intensities.

    Args:
        est: the estimator (its ``rtf.weight`` is trained).
        I: (N, J) raw luminance (NaN = missing) or (N, J, 3) RGB.
        directions: (N, 3) true light directions (rows of unlabeled faces are ignored).
        labeled: (N,) bool, which faces' directions may be used.
        cfg: a :class:`~train.config.RefineConfig`.

    Returns:
        dict with ``before`` and ``after`` losses on all usable faces, ``n_labeled``, ``n_unlabeled``, ``steps``.
    """
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    It = torch.as_tensor(np.asarray(I, np.float32))
    if It.ndim == 2:
        It = It[..., None]
    with torch.no_grad():
        nrm = est.normalise(It)
    good = (nrm["status"] == 0).numpy()
    if good.sum() == 0:
        raise FacelightError("refinement: no usable training faces")
    y4 = nrm["y4"][good][..., :1].detach()
    ok = nrm["ok"][good].detach()
    dirs = torch.as_tensor(np.asarray(directions, np.float64)[good], dtype=y4.dtype)
    lab = torch.as_tensor(np.asarray(labeled, bool)[good])
    T0 = est.T.detach().clone()
    noise = float(est.settings.noise_sigma)
    params = [est.rtf.weight]
    opt = torch.optim.Adam(params, lr=cfg.lr)
    N = y4.shape[0]

    def full_loss() -> dict:
        with torch.no_grad():
            parts = []
            for s in range(0, N, 512):
                sl = slice(s, s + 512)
                _, p = _losses(est, y4[sl], ok[sl], dirs[sl], lab[sl], cfg, T0, noise)
                parts.append((min(512, N - s), p))
        tot = {k: sum(n * p[k] for n, p in parts) / N for k in parts[0][1]}
        return tot

    before = full_loss()
    from tqdm import tqdm

    for step in tqdm(range(cfg.steps), desc="refine", disable=not progress):
        idx = torch.from_numpy(rng.choice(N, size=min(cfg.batch_size, N), replace=False))
        loss, _ = _losses(est, y4[idx], ok[idx], dirs[idx], lab[idx], cfg, T0, noise)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = full_loss()
    return {"before": before, "after": after, "n_labeled": int(lab.sum()), "n_unlabeled": int((~lab).sum()),
            "steps": cfg.steps}


def refine_model(model, cfg, obs, labeled: np.ndarray | None = None, progress: bool = True):
    """Refine a closed-form :class:`~facelight_torch.light.model.FaceLightModel` end to end; returns a new model.

    Args:
        model: the closed-form model (solver single, ls or ridge).
        cfg: a :class:`~train.config.TrainConfig` (its ``refine`` and ``seed``) or a RefineConfig.
        obs: :class:`~train.fit.Observations` sampled at ``model.positions`` (N, J).
        labeled: (N,) bool; default: all faces except those of ``cfg.refine.unlabeled_subjects``.

    Returns:
        a new FaceLightModel, T (J, K) refined, ``meta["refine"]`` the losses before and after (see the module
        docstring for a runnable example).
    """
    from facelight_torch.light.model import FaceLightModel
    from facelight_torch.light.torch_estimator import TorchLightEstimator

    rcfg = getattr(cfg, "refine", cfg)
    seed = int(getattr(cfg, "seed", 0))
    if obs.intensities.shape[1] != model.num_points:
        raise FacelightError(f"refinement: observations have {obs.intensities.shape[1]} positions, the model "
                             f"{model.num_points} (sample them at model.positions)")
    if labeled is None:
        labeled = np.ones(len(obs.person), bool)
        if rcfg.unlabeled_subjects:
            labeled &= ~np.isin(obs.person, list(rcfg.unlabeled_subjects))
    # the numpy-only sub-grid step (settings.polish) is a run-time option: the refinement's soft-argmin has its own
    est = TorchLightEstimator.from_model(model.with_settings(polish=False) if model.settings.polish else model)
    t0 = time.time()
    r = refine_T(est, obs.intensities, obs.directions, labeled, rcfg, seed, progress)
    T = est.T.detach().double().numpy()
    meta = dict(model.meta)
    meta["refine"] = {**r, "seconds": round(time.time() - t0, 1), "lr": rcfg.lr, "anchor": rcfg.anchor,
                      "unlabeled_weight": rcfg.unlabeled_weight, "light_weight": rcfg.light_weight,
                      "photometric_weight": rcfg.photometric_weight, "temperature": rcfg.temperature,
                      "relative_change": float(np.linalg.norm(T - model.T) / np.linalg.norm(model.T))}
    if progress:
        b, a = r["before"], r["after"]
        print(f"refine: {r['steps']} steps on {r['n_labeled']} labelled + {r['n_unlabeled']} unlabeled faces; "
              f"loss {b['total']:.4f} -> {a['total']:.4f} (light {b['light']:.4f} -> {a['light']:.4f}, "
              f"photometric {b['photometric']:.4f} -> {a['photometric']:.4f}), "
              f"|T - T0| / |T0| = {meta['refine']['relative_change']:.4f}")
    return FaceLightModel(model.positions, T, replace(model.settings), model.gamma, model.footprint, meta,
                          model.position_weights, model.eye_per_spread)
