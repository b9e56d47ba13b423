"""The training pipeline: training data (Yale B photographs or synthetic renders), one fold's fit (closed form, then
refinement when the config asks), subject-disjoint cross-validation and the whole ``train`` run.

The command line (:mod:`train.cli`) and the refinement experiment (:mod:`train.refine_study`) call it.

Example:
    >>> from train.config import TrainConfig
    >>> callable(train) and callable(fit_fold)
    True
"""
from __future__ import annotations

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
from .fit import (FitOptions, ObservationBlocks, Observations, _sample_all, dense_positions, evaluate_observations,
                  fit_model)

__all__ = ["train", "load_training_data", "fit_fold", "cross_validate", "debias_landmarks", "ensure_rendered",
           "ShardLandmarks", "candidate_positions"]


def load_training_data(cfg: TrainConfig, progress: bool = True):
    """(landmarks (N, 468, >=2), a function positions -> Observations, persons (N,), description dict)."""
    if cfg.data.source == "yale":
        return _yale_data(cfg, progress)
    return _synthetic_data(cfg, progress)


def _yale_data(cfg: TrainConfig, progress: bool):
    """Cropped Yale B: per-subject median landmarks, unit directional lights, the frontal-image albedo rule."""
    import torch

    from facelight_torch.light.sh import sh_basis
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
    person = np.array([im.subject for im in ds.images])
    desc_pose = None
    if cfg.data.head_pose == "tracked":
        from train.head_pose import yale_head_rotations

        R, desc_pose = yale_head_rotations(lm, person)
        dirs = np.einsum("nji,nj->ni", R, dirs)  # head frame: R^T d
    lights = sh_basis(torch.from_numpy(dirs), 4).numpy()
    frontal = np.array([im.azimuth == 0 and im.elevation == 0 for im in ds.images])
    names = [im.path.name for im in ds.images]
    desc = {"source": "yale", "root": str(root), "subjects": ds.subjects(), "images": len(images),
            "skipped": len(ds.skipped), "head_pose": cfg.data.head_pose}
    if desc_pose is not None:
        desc["head_pose_stats"] = desc_pose
    gamma = cfg.fit.runtime_gamma

    def observations(positions) -> Observations:
        I = _sample_all(images, lm, positions, cfg.positions.footprint, gamma)
        return Observations(I, lights, person, frontal, dirs, names)

    return lm, observations, person, desc


def debias_landmarks(projected: np.ndarray, detected: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projected landmarks plus FaceMesh's mean offset from them, measured in each face's eye frame.

    The offset ``detected - projected`` of every landmark is expressed in the eye frame of the projected
    landmarks (origin between the eyes, unit = eye distance) and averaged over the faces where FaceMesh found
    one (a robust median); adding it back gives landmarks with FaceMesh's systematic placement (what real images
    are registered by) but without its per-image noise under harsh light.

    Args:
        projected: (N, 468, 2) exact landmarks projected from the mesh.
        detected: (N, 468, 2) FaceMesh detections, NaN rows where none.

    Returns:
        (N, 468, 2) debiased landmarks and the mean offset (468, 2) in eye-frame units.
    """
    from facelight_torch.face.positions import _eye_frame

    P = np.asarray(projected, np.float64)[..., :2]
    D = np.asarray(detected, np.float64)[..., :2]
    if P.shape != D.shape or P.ndim != 3:
        raise ValueError(f"projected {P.shape} and detected {D.shape} landmarks must both be (N, 468, 2)")
    _, ex, ey = _eye_frame(P)
    n2 = (ex ** 2).sum(-1)[:, None]
    d = D - P
    u = (d * ex[:, None]).sum(-1) / n2
    v = (d * ey[:, None]).sum(-1) / n2
    good = np.isfinite(u).all(1) & np.isfinite(v).all(1) & np.isfinite(P).all((1, 2))
    if good.sum() < 10:
        raise FacelightError(f"debiased landmarks need FaceMesh detections on >= 10 renders, found {int(good.sum())}")
    off = np.stack([np.median(u[good], 0), np.median(v[good], 0)], -1)  # (468, 2)
    out = P + off[None, :, 0:1] * ex[:, None] + off[None, :, 1:2] * ey[:, None]
    return out.astype(np.float32), off


def ensure_rendered(cfg: TrainConfig, progress: bool = True) -> Path:
    """The synthetic data folder, rendered first from ``data.render_config`` when it is missing or unfinished."""
    folder = Path(cfg.data.synthetic_dir)  # type: ignore[arg-type]
    manifest = folder / "manifest.json"
    complete = False
    if manifest.is_file():
        try:
            complete = bool(json.loads(manifest.read_text()).get("complete"))
        except (OSError, ValueError):
            complete = False
    if complete or cfg.data.render_config is None:
        return folder
    from facelight_torch.synth.config import SyntheticConfig
    from facelight_torch.synth.driver import render_dataset

    rcfg = load_config(SyntheticConfig, cfg.data.render_config)
    print(f"rendering {rcfg.num_images} faces from {cfg.data.render_config} into {folder} "
          f"({cfg.data.render_workers} workers)", file=sys.stderr)
    render_dataset(rcfg, folder, workers=cfg.data.render_workers, progress=progress)
    return folder


class ShardLandmarks:
    """The landmarks of a rendered data set (one shard array, e.g. ``landmarks_proj``) read one shard at a time.

    ``blocks()`` yields ``(first image, (n, 468, 2) landmarks)`` per shard; :meth:`canonical` is
    :func:`~train.fit.canonical_landmarks` of the selected images, as a running mean.
    """

    def __init__(self, folder: Path, name: str, shards: list[dict]) -> None:
        self.folder, self.name, self.shards = folder, name, shards
        self._starts = np.cumsum([0] + [int(e["count"]) for e in shards])

    def __len__(self) -> int:
        return int(self._starts[-1])

    def blocks(self):
        from facelight_torch.synth.shards import read_shard

        for k, e in enumerate(self.shards):
            yield int(self._starts[k]), read_shard(self.folder, e, [self.name], verify=False)[self.name]

    def canonical(self, mask: np.ndarray) -> np.ndarray:
        from facelight_torch.face.positions import canonicalise

        total, n = np.zeros((468, 2)), 0
        for first, lm in self.blocks():
            lm = lm[mask[first:first + len(lm)]]
            lm = lm[np.isfinite(lm[:, :, :2]).all((1, 2))]
            if len(lm):
                total += canonicalise(lm).sum(0)
                n += len(lm)
        if not n:
            raise FacelightError(f"{self.folder}: no render with {self.name} to build the canonical layout from")
        return total / n


def candidate_positions(cfg: TrainConfig, lm, mask: np.ndarray):
    """The dense candidate positions of the images in ``mask`` (landmarks in memory or :class:`ShardLandmarks`)."""
    if isinstance(lm, ShardLandmarks):
        from facelight_torch.face.positions import SamplePositions

        return SamplePositions.dense(lm.canonical(mask), spacing=cfg.positions.spacing, frame=cfg.positions.frame)
    return dense_positions(lm[mask], cfg.positions.spacing, cfg.positions.frame)


def _synthetic_data(cfg: TrainConfig, progress: bool):
    """Renders: per-image gamma linearisation, the known identity albedo, the light's luminance SH.

    The stored ``sh`` is in linear camera units (exposure already applied), so a render's linear intensities
    divided by its identity's mean albedo are ``T . luminance(sh)``: the albedo is the whole per-image factor
    (equivalently: scene-unit light ``sh / exposure`` and the factor ``albedo x exposure``). Samples at or above
    ``data.saturation`` (clipped) are missing, as the estimator treats them at run time.

    Memory does not grow with the images: in memory are the per-image lights, albedo, gamma and persons (about
    300 bytes per render); images and landmarks are read one shard at a time, and the sampled intensities go to
    :class:`~train.fit.ObservationBlocks` (temporary files, one block per shard). ``synthetic_landmarks:
    debiased`` holds all landmarks (its offset is a median over all renders).
    """
    from facelight_torch.light.core import dominant_direction, luminance
    from facelight_torch.synth.shards import dataset_shards, iter_dataset, load_dataset

    folder = ensure_rendered(cfg, progress)
    manifest, shards = dataset_shards(folder)
    small = ("sh", "albedo", "identity", "index", "gamma")
    parts: dict[str, list] = {k: [] for k in ("lights", "albedo", "identity", "index", "gamma")}
    for _, a in iter_dataset(folder, names=small):  # checks every shard's sha256
        parts["lights"].append(luminance(a.pop("sh").astype(np.float64)))  # (n, 25): luminance of RGB, camera units
        for k, v in a.items():
            parts[k].append(v)
    d = {k: np.concatenate(v) for k, v in parts.items()}
    del parts
    mode = cfg.data.synthetic_landmarks
    array = {"detected": "landmarks", "projected": "landmarks_proj"}.get(mode)
    if array is None:
        both = load_dataset(folder, names=("landmarks", "landmarks_proj"), verify=False)
        lm, _ = debias_landmarks(both["landmarks_proj"], both["landmarks"])
        del both
        have = np.isfinite(lm[:, :, :2]).all((1, 2))
    else:
        lm = ShardLandmarks(folder, array, shards)
        have = np.concatenate([np.isfinite(b[:, :, :2]).all((1, 2)) for _, b in lm.blocks()])
    if not have.any():
        raise FacelightError(f"{folder}: no render has {mode} landmarks (rendered without detection or without the "
                             f"SFM-FaceMesh correspondence?)")
    grey = not manifest.get("config", {}).get("camera", {}).get("colour", False)
    gamma = d["gamma"].astype(np.float64) if cfg.data.linearise else np.ones(len(d["gamma"]))
    lights = d.pop("lights")
    dirs = dominant_direction(lights)
    albedo = d["albedo"].astype(np.float64)
    person = np.array([f"id{int(i)}" for i in d["identity"]])
    frontal = np.zeros(len(person), bool)
    names = [f"render_{int(i)}" for i in d["index"]]
    desc = {"source": "synthetic", "root": str(folder), "images": int(len(person)),
            "identities": int(len(np.unique(person))), "landmarks": mode, "images_with_landmarks": int(have.sum()),
            "real_faces": 0, "normalisation": "known identity albedo (light in camera units: exposure included)",
            "linearisation": "per-image gamma" if cfg.data.linearise else "none", "saturation": cfg.data.saturation}
    sat = cfg.data.saturation
    from tqdm import tqdm

    def observations(positions) -> ObservationBlocks:
        def blocks():
            first = 0
            want = ["images"] + ([array] if array else [])
            for _, arrays in tqdm(iter_dataset(folder, names=want, verify=False), total=len(shards),
                                  desc="sampling shards", disable=not progress, leave=False):
                imgs = arrays.pop("images")
                if grey:  # grey renders store 3 equal channels
                    imgs = np.ascontiguousarray(imgs[..., 1])
                n = len(imgs)
                lm_b = arrays[array] if array else lm[first:first + n]
                I = _sample_all(imgs, lm_b, positions, cfg.positions.footprint, gamma[first:first + n])
                I[I >= sat] = np.nan
                first += n
                yield I

        return ObservationBlocks.from_blocks(blocks(), lights, person, frontal, dirs, names, albedo)

    return lm, observations, person, desc


def fit_fold(cfg: TrainConfig, lm, observations, person, train_mask, meta) -> tuple:
    pos = candidate_positions(cfg, lm, train_mask)
    obs = observations(pos)
    opts = FitOptions(num_points=cfg.positions.num_points, degree=cfg.fit.degree, ridge_fit=cfg.fit.ridge,
                      black_level=cfg.fit.black_level, settings=cfg.estimator,
                      weight_positions=cfg.fit.weight_positions)
    labelled = train_mask
    unlabelled = cfg.refine.enabled and bool(cfg.refine.unlabeled_subjects)
    if unlabelled:  # those persons' light labels are withheld from the closed-form fit too
        labelled = train_mask & ~np.isin(person, cfg.refine.unlabeled_subjects)
    model = fit_model(obs.subset(labelled), pos, opts, meta=meta, footprint=cfg.positions.footprint,
                      gamma=cfg.fit.runtime_gamma)
    if cfg.refine.enabled:
        # end-to-end refinement from the closed-form fit, on the training faces only (every CV fold too)
        from .refine import refine_model

        train_obs = obs.subset(train_mask).columns(np.array(model.meta["columns"]))
        lab = labelled[train_mask] if unlabelled else None
        n = int(train_mask.sum())
        if n > cfg.refine.max_faces:  # a bounded uniform sample of the training faces, in memory
            pick = np.sort(np.random.default_rng(cfg.seed).choice(n, size=cfg.refine.max_faces, replace=False))
            train_obs = train_obs.subset(pick)
            lab = None if lab is None else lab[pick]
        if isinstance(train_obs, ObservationBlocks):
            train_obs = train_obs.to_memory()
        model = refine_model(model, cfg, train_obs, labeled=lab, progress=False)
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
        model, obs = fit_fold(cfg, lm, observations, person, ~te, {})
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
    model, _ = fit_fold(cfg, lm, observations, person, np.ones(len(person), bool), meta)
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
