"""``facelight train --config configs/NAME.yaml --out DIR``: fit a model, optionally cross-validate it.

Writes ``DIR/model.npz`` (the checkpoint), ``DIR/metadata.json`` (data, J, L, solver, version, config) and,
with ``cv.folds >= 2``, ``DIR/cv.json`` (subject-disjoint cross-validation: every fold re-builds the candidate
positions and fits on the other subjects only). Each file is written to a temporary name and renamed.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from facelight_torch import __version__
from facelight_torch.atomic import ensure_writable_dir, write_json
from facelight_torch.config import load_config, shared_dir, to_dict
from facelight_torch.errors import FacelightError

from .config import TrainConfig
from .fit import FitOptions, Observations, dense_positions, evaluate_observations, fit_model

__all__ = ["configure_parser", "main", "train", "load_training_data", "cross_validate"]


def load_training_data(cfg: TrainConfig, progress: bool = True):
    """(landmarks (N, 468, >=2), a function positions -> Observations, description dict)."""
    from facelight_torch.train.fit import _sample_all
    from facelight_torch.sh import sh_basis
    import torch

    if cfg.data.source == "yale":
        from facelight_torch.yale import detect_landmarks, load_yale, subject_landmarks

        root = cfg.data.yale_dir or shared_dir() / "data" / "CroppedYale"
        ds = load_yale(root, cfg.data.subjects)
        for _, reason in ds.skipped:
            print(f"warning: skipped {reason}", file=sys.stderr)
        lm = detect_landmarks(ds, progress=progress)
        if cfg.data.landmarks == "subject":
            lm = subject_landmarks(ds, lm)
        images = [im.image for im in ds.images]
        dirs = np.stack([im.direction for im in ds.images])
        lights = sh_basis(torch.from_numpy(dirs), 4).numpy()
        person = np.array([im.subject for im in ds.images])
        frontal = np.array([im.azimuth == 0 and im.elevation == 0 for im in ds.images])
        names = [im.path.name for im in ds.images]
        desc = {"source": "yale", "root": str(root), "subjects": ds.subjects(), "images": len(images),
                "skipped": len(ds.skipped)}
    else:
        from facelight_torch.synthetic import load_dataset

        if cfg.data.synthetic_dir is None:
            raise FacelightError("data.synthetic_dir: required for data.source 'synthetic'")
        d = load_dataset(cfg.data.synthetic_dir)
        key = "landmarks_proj" if cfg.data.synthetic_landmarks == "projected" else "landmarks"
        lm = d[key]
        images = list(d["images"])
        sh = d["sh"]  # (N, 3, 25) RGB
        lights = (0.2126 * sh[:, 0] + 0.7152 * sh[:, 1] + 0.0722 * sh[:, 2])
        from facelight_torch.sh import optimal_linear_direction

        dirs = optimal_linear_direction(torch.from_numpy(lights.astype(np.float64))).numpy()
        person = np.array([f"id{int(i)}" for i in d["identity"]])
        # the renderer knows each identity's albedo: use it as the per-person factor (frontal=None path)
        frontal = np.zeros(len(images), bool)
        names = [f"synthetic_{i}" for i in range(len(images))]
        desc = {"source": "synthetic", "root": str(cfg.data.synthetic_dir), "images": len(images),
                "identities": int(len(np.unique(person)))}

    def observations(positions) -> Observations:
        I = _sample_all(images, lm, positions, cfg.positions.footprint)
        return Observations(I, lights, person, frontal, dirs, names)

    return lm, observations, person, desc


def _fit(cfg: TrainConfig, lm, observations, person, train_mask, meta) -> tuple:
    pos = dense_positions(lm[train_mask], cfg.positions.spacing, cfg.positions.frame)
    obs = observations(pos)
    opts = FitOptions(num_points=cfg.positions.num_points, degree=cfg.fit.degree, ridge_fit=cfg.fit.ridge,
                      black_level=cfg.fit.black_level, settings=cfg.estimator,
                      weight_positions=cfg.fit.weight_positions)
    model = fit_model(obs.subset(train_mask), pos, opts, meta=meta, footprint=cfg.positions.footprint)
    return model, obs


def cross_validate(cfg: TrainConfig, lm, observations, person, progress: bool = True) -> dict:
    """Subject-disjoint K-fold CV; returns per-fold and pooled angle statistics."""
    from tqdm import tqdm

    subjects = sorted(np.unique(person))
    k = cfg.cv.folds
    if len(subjects) < k:
        raise FacelightError(f"cv.folds={k} but only {len(subjects)} subjects")
    folds = [subjects[i::k] for i in range(k)]
    angles, flagged, rows = [], [], []
    for f in tqdm(folds, desc="cv folds", disable=not progress):
        te = np.isin(person, f)
        model, obs = _fit(cfg, lm, observations, person, ~te, {})
        r = evaluate_observations(model, obs.subset(te), np.array(model.meta["columns"]))
        a = r["angle"][~r["flagged"]]
        angles.append(a)
        flagged.append(r["flagged"])
        rows.append({"test_subjects": list(map(str, f)), "n": int(len(a)), "mean_deg": float(a.mean()),
                     "median_deg": float(np.median(a)), "flagged": int(r["flagged"].sum())})
    a = np.concatenate(angles)
    return {"folds": rows, "n_evaluated": int(len(a)), "n_flagged": int(np.concatenate(flagged).sum()),
            "mean_deg": float(a.mean()), "median_deg": float(np.median(a)), "std_deg": float(a.std()),
            "share_over_75": float((a > 75).mean())}


def train(cfg: TrainConfig, out: Path, progress: bool = True) -> dict:
    out = ensure_writable_dir(out)
    t0 = time.time()
    lm, observations, person, desc = load_training_data(cfg, progress)
    meta = {"name": cfg.name, "data": desc, "solver": cfg.estimator.solver, "config": to_dict(cfg),
            "trained": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    model, _ = _fit(cfg, lm, observations, person, np.ones(len(person), bool), meta)
    model.save(out / "model.npz")
    info = {"facelight_version": __version__, "name": cfg.name, "data": desc, "num_points": model.num_points,
            "sh_degree": model.degree, "solver": model.settings.solver, "settings": asdict(model.settings),
            "config": to_dict(cfg), "seconds": round(time.time() - t0, 1)}
    if cfg.cv.folds >= 2:
        cv = cross_validate(cfg, lm, observations, person, progress)
        write_json(out / "cv.json", cv)
        info["cv"] = {k: v for k, v in cv.items() if k != "folds"}
        print(f"cross-validation ({cfg.cv.folds} subject-disjoint folds): mean {cv['mean_deg']:.2f} deg, median "
              f"{cv['median_deg']:.2f} deg, over 75 deg {100 * cv['share_over_75']:.2f} %, "
              f"flagged {cv['n_flagged']}")
    write_json(out / "metadata.json", info)
    print(f"wrote {out / 'model.npz'} (J={model.num_points}, L={model.degree}, solver={model.settings.solver})")
    return info


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, help="YAML config (see configs/)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--quiet", action="store_true")


def main(args: argparse.Namespace) -> int:
    cfg = load_config(TrainConfig, args.config)
    train(cfg, Path(args.out), progress=not args.quiet)
    return 0
