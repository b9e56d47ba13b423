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
from facelight_torch.light.model import sample_images

from .config import TrainConfig
from .fit import FitOptions, ObservationBlocks, Observations, evaluate_observations, fit_model, score_estimates

__all__ = ["train", "load_training_data", "fit_fold", "cross_validate", "debias_landmarks", "ensure_rendered",
           "known_head_frame", "landmark_noise", "ShardLandmarks", "candidate_positions", "rescore_cv", "format_cv", "cv_folds",
           "fit_landmark_pull", "evaluate_images", "add_landmark_pull"]


def load_training_data(cfg: TrainConfig, progress: bool = True):
    """(landmarks (N, 468, >=2), a function positions -> Observations, persons (N,), description dict)."""
    if cfg.data.source == "yale":
        return _yale_data(cfg, progress)
    if cfg.data.source == "mixed":
        return _mixed_data(cfg, progress)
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
    lm = lm_image = detect_landmarks(ds, progress=progress)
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
    lights = sh_basis(torch.from_numpy(dirs), cfg.fit.degree).numpy()
    frontal = np.array([im.azimuth == 0 and im.elevation == 0 for im in ds.images])
    names = [im.path.name for im in ds.images]
    desc = {"source": "yale", "root": str(root), "subjects": ds.subjects(), "images": len(images),
            "skipped": len(ds.skipped), "head_pose": cfg.data.head_pose}
    if desc_pose is not None:
        desc["head_pose_stats"] = desc_pose
    gamma = cfg.fit.runtime_gamma

    def observations(positions, per_image: bool = False, landmarks: np.ndarray | None = None,
                     select: np.ndarray | None = None) -> Observations:
        """Samples at ``positions``; ``per_image``: with every image's own landmarks (what a tracker gives when
        the light changes), whatever ``data.landmarks`` says; ``landmarks`` (n, 468, >=2): these, for the images
        of ``select`` (N,) bool (default all)."""
        sel = np.ones(len(images), bool) if select is None else np.asarray(select, bool)
        src = landmarks if landmarks is not None else (lm_image if per_image else lm)[sel]
        I = sample_images([im for im, k in zip(images, sel) if k], src, positions, cfg.positions.footprint, gamma)
        return Observations(I, lights[sel], person[sel], frontal[sel], dirs[sel], [n for n, k in zip(names, sel) if k])

    # for the landmark pull (face/landmark_pull.py, fit_landmark_pull, cross_validate's per_image_pull): both
    # landmark sets, the lights, the images (the second pass runs the product's FaceLightModel.estimate_image)
    observations.images = images
    observations.image_landmarks = lm_image
    observations.pooled_landmarks = lm if cfg.data.landmarks == "subject" else subject_landmarks(ds, lm_image)
    observations.light_keys = np.array([f"{im.azimuth:+04.0f}_{im.elevation:+03.0f}" for im in ds.images])
    observations.directions = dirs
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
    from facelight_torch.face.landmark_pull import eye_frame_offsets
    from facelight_torch.face.positions import _eye_frame

    P = np.asarray(projected, np.float64)[..., :2]
    D = np.asarray(detected, np.float64)[..., :2]
    if P.shape != D.shape or P.ndim != 3:
        raise ValueError(f"projected {P.shape} and detected {D.shape} landmarks must both be (N, 468, 2)")
    _, ex, ey = _eye_frame(P)
    uv = eye_frame_offsets(D, P)  # (N, 468, 2) in the projected landmarks' eye frame
    u, v = uv[..., 0], uv[..., 1]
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


def known_head_frame(lights: np.ndarray, rotations: np.ndarray, pose_frame: str = "head") -> tuple[np.ndarray, dict]:
    """Renders' lights (N, K) turned from the camera frame into each face's head frame with its known pose.

    ``rotations`` (N, 3, 3) are the shards' SFM-frame poses (SFM -> camera); the head-frame pose is
    ``R_sfm @ head_from_sfm()^T`` (:mod:`facelight_torch.face.head_frame`; ``pose_frame`` "head": the pose the
    tracker reads on the render, "sfm": the mesh's own frame as the head frame, an ablation), and the light is ``E_head(w) = E_cam(R_head w)``,
    the inverse of the run-time ``E_cam = rotate_sh(E_head, R_head)``.

    Example:
        >>> from facelight_torch.light.sh_numpy import sh_basis_np
        >>> from facelight_torch.face.head_frame import sfm_pose
        >>> d = np.array([0.0, 0.0, 1.0]); R = sfm_pose(np.eye(3))[None]   # a frontal head, light from the camera
        >>> out, _ = known_head_frame(sh_basis_np(d, 2)[None], R)
        >>> bool(np.allclose(out, sh_basis_np(d, 2)[None]))                  # head frame = camera frame
        True
    """
    from facelight_torch.camera import euler_angles
    from facelight_torch.face.head_frame import head_from_sfm
    from facelight_torch.light.sh_numpy import rotate_sh_np

    lights = np.asarray(lights, np.float64)
    Rs = np.asarray(rotations, np.float64)
    if Rs.shape != (len(lights), 3, 3):
        raise FacelightError(f"rotations must be (N, 3, 3) with N = {len(lights)}, got {Rs.shape}")
    if pose_frame not in ("head", "sfm"):
        raise FacelightError(f"pose_frame must be 'head' or 'sfm', got {pose_frame!r}")
    M = head_from_sfm() if pose_frame == "head" else np.eye(3)
    out = np.empty_like(lights)
    eul = np.empty((len(Rs), 3))
    for i, R in enumerate(Rs):
        Rh = R @ M.T
        out[i] = rotate_sh_np(lights[i], Rh.T)
        eul[i] = euler_angles(Rh)
    stats = {"frame": f"known render pose, head frame of pose frame {pose_frame!r}",
             "yaw_pitch_roll_abs_max_deg": np.abs(eul).max(0).round(1).tolist(),
             "yaw_pitch_roll_mean_deg": eul.mean(0).round(2).tolist()}
    return out, stats


def landmark_noise(landmarks: np.ndarray, sigma: float, seed: int, first: int = 0) -> np.ndarray:
    """Landmarks (N, 468, >=2) plus tracker-like noise: per image one shift and per landmark an offset, both
    Gaussian with std ``sigma`` eye distances (deterministic in ``seed`` and ``first``, the index of the first
    image: training adds it one shard at a time)."""
    from facelight_torch.face.positions import eye_centres

    lm = np.array(landmarks, np.float32, copy=True)
    a, b = eye_centres(lm)
    eye = np.linalg.norm(b - a, axis=-1)[:, None, None]  # (N, 1, 1)
    rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(7, int(first))))
    N = len(lm)
    noise = rng.standard_normal((N, 1, 2)) + rng.standard_normal((N, lm.shape[1], 2))
    lm[..., :2] += (sigma * eye * noise).astype(np.float32)
    return lm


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
        """(468, 2) canonical landmark layout (running mean) of the images selected by ``mask`` (N,) bool."""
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
    """The dense candidate positions of the images in ``mask`` (N,) bool (landmarks (N, 468, >=2) in memory or
    :class:`ShardLandmarks`); with ``positions.outline`` the face outline's triangles too (cheek and jaw edges,
    where rim light lands)."""
    from facelight_torch.face.positions import EXCLUDED_LANDMARKS, SamplePositions

    from .fit import canonical_landmarks

    canon = lm.canonical(mask) if isinstance(lm, ShardLandmarks) else canonical_landmarks(lm[mask])
    if cfg.positions.outline:
        from facelight_torch.face.landmarks import FACE_OVAL

        return SamplePositions.dense(canon, cfg.positions.spacing, cfg.positions.frame,
                                     exclude=EXCLUDED_LANDMARKS - frozenset(FACE_OVAL))
    return SamplePositions.dense(canon, spacing=cfg.positions.spacing, frame=cfg.positions.frame)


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
    small = ("sh", "albedo", "identity", "index", "gamma") + (("rotation",) if cfg.data.head_pose == "known" else ())
    parts: dict[str, list] = {k: [] for k in ("lights",) + small[1:]}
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
    pose_desc = None
    if cfg.data.head_pose == "known":
        lights, pose_desc = known_head_frame(lights, d.pop("rotation"), cfg.data.render_pose_frame)
    dirs = dominant_direction(lights)
    albedo = d["albedo"].astype(np.float64)
    person = np.array([f"id{int(i)}" for i in d["identity"]])
    frontal = np.zeros(len(person), bool)
    names = [f"render_{int(i)}" for i in d["index"]]
    noise = cfg.data.synthetic_landmark_noise
    if noise > 0 and not isinstance(lm, ShardLandmarks):
        lm = landmark_noise(lm, noise, cfg.seed)
    desc = {"source": "synthetic", "root": str(folder), "images": int(len(person)),
            "identities": int(len(np.unique(person))), "landmarks": mode, "images_with_landmarks": int(have.sum()),
            "real_faces": 0, "normalisation": "known identity albedo (light in camera units: exposure included)",
            "linearisation": "per-image gamma" if cfg.data.linearise else "none", "saturation": cfg.data.saturation,
            "head_pose": cfg.data.head_pose, "use_mask": cfg.data.use_mask,
            "landmark_noise": cfg.data.synthetic_landmark_noise}
    if pose_desc is not None:
        desc["head_pose_stats"] = pose_desc
    sat = cfg.data.saturation
    from tqdm import tqdm

    def observations(positions, per_image: bool = False) -> ObservationBlocks:
        if per_image:
            raise FacelightError("refine.landmarks: image needs Yale B data (renders have one landmark set each)")

        def blocks():
            first = 0
            want = ["images"] + ([array] if array else []) + (["mask"] if cfg.data.use_mask else [])
            for _, arrays in tqdm(iter_dataset(folder, names=want, verify=False), total=len(shards),
                                  desc="sampling shards", disable=not progress, leave=False):
                imgs = arrays.pop("images")
                if grey:  # grey renders store 3 equal channels
                    imgs = np.ascontiguousarray(imgs[..., 1])
                n = len(imgs)
                if array:  # this shard's landmarks (+ its tracker-like noise)
                    lm_b = arrays[array] if noise <= 0 else landmark_noise(arrays[array], noise, cfg.seed, first)
                else:
                    lm_b = lm[first:first + n]
                I = sample_images(imgs, lm_b, positions, cfg.positions.footprint, gamma[first:first + n],
                                  arrays.get("mask"))
                I[I >= sat] = np.nan
                first += n
                yield I

        return ObservationBlocks.from_blocks(blocks(), lights, person, frontal, dirs, names, albedo)

    return lm, observations, person, desc


def _mixed_data(cfg: TrainConfig, progress: bool):
    """Renders plus Yale B photographs in one fit, the photographs put on the renders' intensity scale.

    Renders are normalised by their known albedo with lights in camera units, Yale B by each subject's frontally
    lit image with unit lights; the two differ by one factor, the median over positions of ``T . Y(frontal)``
    of a fit on the renders alone (so a unit frontal light gives the same normalised intensities in both).
    """
    from dataclasses import replace

    from facelight_torch.light.rtf import fit_rtf, person_albedo

    from .fit import normalised

    yale_pose = "tracked" if cfg.data.head_pose == "known" else "none"
    lm_y, obs_y, person_y, desc_y = _yale_data(replace(cfg, data=replace(cfg.data, source="yale", head_pose=yale_pose)),
                                               progress)
    lm_s, obs_s, person_s, desc_s = _synthetic_data(replace(cfg, data=replace(cfg.data, source="synthetic")), progress)
    if isinstance(lm_s, ShardLandmarks):  # mixed data holds the renders' landmarks and samples in memory
        lm_s = np.concatenate([b for _, b in lm_s.blocks()])
    w = cfg.data.yale_weight
    lm = np.concatenate([np.repeat(np.asarray(lm_y, np.float32)[..., :2], w, axis=0), np.asarray(lm_s, np.float32)[..., :2]])
    person = np.concatenate([np.repeat(person_y, w), person_s])
    black, ridge = cfg.fit.black_level, cfg.fit.ridge
    K = (cfg.fit.degree + 1) ** 2
    scale_log: list[float] = []

    def observations(positions, per_image: bool = False) -> Observations:
        if per_image:
            raise FacelightError("refine.landmarks: image needs Yale B data alone (data.source: yale)")
        oy, os_ = obs_y(positions), obs_s(positions)
        if isinstance(os_, ObservationBlocks):
            os_ = os_.to_memory()
        In_s, ok_s = normalised(os_, black)
        T_s = fit_rtf(In_s[ok_s], os_.lights[ok_s][:, :K], ridge=ridge).numpy()
        from facelight_torch.light.sh_numpy import sh_basis_np

        m = float(np.median(T_s @ sh_basis_np(np.array([0.0, 0.0, 1.0]), cfg.fit.degree)))
        scale_log.append(m)
        albedo_y = np.full(len(oy.person), np.nan)
        ok_y = np.isfinite(oy.intensities).any(1)
        for p in np.unique(oy.person):
            idx = np.flatnonzero(oy.person == p)
            fr = idx[oy.frontal[idx]]
            a = person_albedo(oy.intensities[idx], oy.intensities[fr[0]] if len(fr) else None)
            albedo_y[idx] = a / m if a > 0 and m > 0 else np.nan
        albedo_y[~ok_y] = np.nan
        rep = lambda a: np.repeat(a, w, axis=0)  # noqa: E731  (the Yale rows' weight)
        if os_.lights.shape[1] < K:
            raise FacelightError(f"the renders' lights have {os_.lights.shape[1]} SH coefficients, fit.degree "
                                 f"{cfg.fit.degree} needs {K}: render them again at that degree or lower fit.degree")
        return Observations(np.concatenate([rep(oy.intensities), os_.intensities]),
                            np.concatenate([rep(oy.lights[:, :K]), os_.lights[:, :K]]), person,
                            np.concatenate([rep(oy.frontal), os_.frontal]),
                            np.concatenate([rep(oy.directions), os_.directions]),
                            [n for n in oy.names for _ in range(w)] + list(os_.names),
                            np.concatenate([rep(albedo_y), os_.albedo]))

    desc = {"source": "mixed", "yale": desc_y, "synthetic": desc_s, "images": int(len(person)),
            "cv_persons": sorted(map(str, np.unique(person_y))), "yale_scale": scale_log}
    return lm, observations, person, desc


def fit_fold(cfg: TrainConfig, lm, observations, person, train_mask, meta) -> tuple:
    """Fit one model on the images of ``train_mask`` (N,) bool: candidate positions from their landmarks ``lm``
    (N, 468, >=2, or :class:`ShardLandmarks`), ``observations(positions) -> Observations`` (or
    :class:`~train.fit.ObservationBlocks`), ``person`` (N,) labels; returns (model, obs)."""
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

        # the refinement sees the samples of every image's own landmarks when refine.landmarks is "image": T learns
        # what landmark jitter between lights does to the samples (the closed form keeps data.landmarks)
        src = observations(pos, per_image=True) if cfg.refine.landmarks == "image" else obs
        train_obs = src.subset(train_mask).columns(np.array(model.meta["columns"]))
        lab = labelled[train_mask] if unlabelled else None
        n = int(train_mask.sum())
        if n > cfg.refine.max_faces:  # a bounded uniform sample of the training faces, in memory
            pick = np.sort(np.random.default_rng(cfg.seed).choice(n, size=cfg.refine.max_faces, replace=False))
            train_obs = train_obs.subset(pick)
            lab = None if lab is None else lab[pick]
        if isinstance(train_obs, ObservationBlocks):
            train_obs = train_obs.to_memory()
        model = refine_model(model, cfg, train_obs, labeled=lab, progress=False)
    if cfg.fit.directionless_prior:
        # the direction reported for nearly all-ambient faces, from the labelled training images only
        from .fit import directionless_direction

        d = directionless_direction(model, obs.subset(labelled), np.array(model.meta["columns"]))
        model = model.with_settings(directionless_direction=d)
        model.meta["directionless_direction"] = d
    pull = fit_landmark_pull(cfg, observations, labelled)
    if pull is not None:
        model = model.with_pull(pull)
        model.meta["landmark_pull"] = {"degree": pull.degree, "ridge": cfg.landmark_pull.ridge,
                                       "min_images": cfg.landmark_pull.min_images}
    return model, obs


def fit_landmark_pull(cfg: TrainConfig, observations, train_mask: np.ndarray):
    """The light's pull on per-image landmarks (:class:`~facelight_torch.face.landmark_pull.LandmarkPull`, config
    ``landmark_pull``) fitted on the images of ``train_mask`` (N,) bool: each image's own landmarks against its
    subject's median, the head-frame true light, medians per Yale B light. None when disabled, when the data have
    no per-image landmarks (renders) or when too few training lights have faces (tiny subject sets)."""
    from facelight_torch.face.landmark_pull import LandmarkPull

    pc = cfg.landmark_pull
    if not pc.enabled or getattr(observations, "image_landmarks", None) is None:
        return None
    m = np.asarray(train_mask, bool)
    try:
        return LandmarkPull.fit(observations.image_landmarks[m], observations.pooled_landmarks[m],
                                observations.directions[m], observations.light_keys[m], degree=pc.degree,
                                ridge=pc.ridge, min_images=pc.min_images)
    except FacelightError as e:
        print(f"warning: no landmark pull fitted ({e})", file=sys.stderr)
        return None


def _angle_stats(results: list[dict], names: list[str] | None = None) -> dict:
    """Pooled statistics of :func:`evaluate_observations` results; ``with_direction`` leaves out the nearly
    all-ambient estimates (light.core.DIRECTIONLESS_SHARE, counted in ``n_directionless``), the rest includes them.

    ``names``: the images' file names in the results' order; Yale B names (``yaleB01_P00A+010E+00.pgm``) add
    ``by_abs_azimuth``, the mean and median per bin of the light's |azimuth| (``apps.evaluate.AZIMUTH_BINS``)."""
    from facelight_torch.light.core import DIRECTIONLESS_SHARE

    a = np.concatenate([r["angle"][~r["flagged"]] for r in results])
    d = a[np.concatenate([r["ambient_share"][~r["flagged"]] < DIRECTIONLESS_SHARE for r in results])]
    out = {"n_evaluated": int(len(a)), "n_flagged": int(sum(int(r["flagged"].sum()) for r in results)),
           "mean_deg": float(a.mean()), "median_deg": float(np.median(a)), "std_deg": float(a.std()),
           "share_over_75": float((a > 75).mean()), "n_directionless": int(len(a) - len(d)),
           "with_direction": {"n": int(len(d)), "mean_deg": float(d.mean()), "median_deg": float(np.median(d)),
                              "share_over_75": float((d > 75).mean())}}
    if names is not None:
        from facelight_torch.apps.evaluate import AZIMUTH_BINS, azimuth_bin, summarise
        from facelight_torch.yale import NAME_RE

        m = [NAME_RE.match(str(n)) for n in names]
        if m and all(m):
            az = np.array([float(x.group(2)) for x in m])
            ang = np.concatenate([r["angle"] for r in results])
            keys = np.array([azimuth_bin(v) for v in az], dtype=object)
            out["by_abs_azimuth"] = {}
            for lo, hi in AZIMUTH_BINS:
                sel = keys == f"{lo}-{hi}"
                v = ang[sel]
                out["by_abs_azimuth"][f"{lo}-{hi}"] = {**summarise(v[np.isfinite(v)]), "n_images": int(sel.sum())}
    return out


def format_cv(cv: dict) -> str:
    """The lines ``facelight train`` prints for a cross-validation result of :func:`cross_validate`."""
    lines = [f"cross-validation ({len(cv['folds'])} subject-disjoint folds): mean {cv['mean_deg']:.2f} deg, median "
             f"{cv['median_deg']:.2f} deg, over 75 deg {100 * cv['share_over_75']:.2f} %, flagged {cv['n_flagged']}; "
             f"without the {cv['n_directionless']} nearly all-ambient estimates: mean "
             f"{cv['with_direction']['mean_deg']:.2f}, median {cv['with_direction']['median_deg']:.2f}, over 75 deg "
             f"{100 * cv['with_direction']['share_over_75']:.2f} %"]
    if "per_image" in cv:
        pi = cv["per_image"]
        lines.append(f"  with every image's own landmarks: mean {pi['mean_deg']:.2f}, median {pi['median_deg']:.2f} "
                     f"deg, over 75 deg {100 * pi['share_over_75']:.2f} %, flagged {pi['n_flagged']} of "
                     f"{pi['n_evaluated'] + pi['n_flagged']}; without the {pi['n_directionless']} nearly all-ambient: "
                     f"mean {pi['with_direction']['mean_deg']:.2f}")
    if "per_image_pull" in cv:
        pp = cv["per_image_pull"]
        lines.append(f"  per-image, the light's landmark pull removed (FaceLightModel.estimate_image's two passes, "
                     f"face/landmark_pull.py, fitted on the training folds): mean {pp['mean_deg']:.2f}, median {pp['median_deg']:.2f} deg, over 75 deg "
                     f"{100 * pp['share_over_75']:.2f} %, flagged {pp['n_flagged']}")
    for label, r in (("pooled landmarks", cv), ("per-image landmarks", cv.get("per_image") or {}),
                     ("per-image, pull removed", cv.get("per_image_pull") or {})):
        bins = r.get("by_abs_azimuth")
        if bins:
            cells = " / ".join(f"{k} {b['mean_deg']:.2f} ({b['median_deg']:.2f}, n {b['n']})"
                               if b["n"] else f"{k} -" for k, b in bins.items())
            lines.append(f"  {label}, mean (median) deg by |azimuth|: {cells}")
    return "\n".join(lines)


def cv_folds(cfg: TrainConfig, person: np.ndarray, cv_persons: list[str] | None = None) -> list[list[str]]:
    """The subject-disjoint folds of ``cfg.cv.folds`` over the labels ``person`` (N,): fold i holds every k-th of
    the sorted subjects (or ``cv_persons``) from i on."""
    subjects = sorted(np.unique(person)) if cv_persons is None else sorted(cv_persons)
    k = cfg.cv.folds
    if len(subjects) < k:
        raise FacelightError(f"cv.folds={k} but only {len(subjects)} subjects")
    return [subjects[i::k] for i in range(k)]


class _CvScores:
    """What :func:`cross_validate` and :func:`rescore_cv` collect per fold (Yale B: also every image's own
    landmarks and the light's landmark pull removed) and the statistics they return."""

    def __init__(self, yale: bool, cfg: TrainConfig, per_image: bool = True) -> None:
        self.yale, self.cfg, self.per_image = yale, cfg, per_image
        self.results, self.image, self.pull, self.rows, self.names = [], [], [], [], []

    def add(self, model, test, r: dict, observations, te: np.ndarray, subjects) -> None:
        self.results.append(r)
        self.names.extend(test.names if isinstance(test, Observations) else [])
        if self.yale and self.per_image:
            ri = evaluate_observations(model, observations(model.positions, per_image=True).subset(te))
            self.image.append(ri)
            self.pull.append(_pull_pass(self.cfg, model, observations, te))
        a = r["angle"][~r["flagged"]]
        self.rows.append({"test_subjects": list(map(str, subjects)), "n": int(len(a)), "mean_deg": float(a.mean()),
                          "median_deg": float(np.median(a)), "flagged": int(r["flagged"].sum())})

    def summary(self) -> dict:
        nm = self.names if self.yale else None
        out = {"folds": self.rows, **_angle_stats(self.results, nm)}
        if self.image:
            out["per_image"] = _angle_stats(self.image, nm)
            if all(r is not None for r in self.pull):
                out["per_image_pull"] = _angle_stats(self.pull, nm)
        return out


def cross_validate(cfg: TrainConfig, lm, observations, person, progress: bool = True,
                   cv_persons: list[str] | None = None, save_dir: Path | None = None,
                   only: int | None = None, per_image: bool = True) -> dict:
    """Subject-disjoint K-fold CV over landmarks ``lm`` (N, 468, >=2) and ``person`` (N,) labels (see
    :func:`fit_fold`); returns per-fold and pooled angle statistics.

    ``cv_persons``: the persons the folds are made of (default all); the others are always trained on (mixed
    data: the folds are over the Yale B subjects, the renders are in every fold's training set).

    Yale B: also ``per_image``, the same held-out models evaluated on samples from every image's own landmarks
    (what a tracker gives when the light changes between frames), whatever ``data.landmarks`` is, and both
    results by |azimuth| (``by_abs_azimuth``); ``per_image=False`` skips that second evaluation (the pooled
    figures alone, e.g. for :mod:`train.nested_cv`'s inner folds).

    ``save_dir``: each fold's model is written there as ``fold_K.npz`` (its test subjects in ``meta["cv_test"]``),
    so that :func:`rescore_cv` can re-run the estimator on them without fitting again. ``only``: fit and score
    fold ``only`` alone (``python -m train.pipeline --cv-fold K``: folds on separate processes; :func:`rescore_cv`
    without overrides then gives the whole CV from the saved folds, the figures ``facelight train`` prints).
    """
    from tqdm import tqdm

    folds = cv_folds(cfg, person, cv_persons)
    scores = _CvScores(cfg.data.source == "yale", cfg, per_image)
    todo = range(len(folds)) if only is None else [only]
    for k_fold in tqdm(todo, desc="cv folds", disable=not progress):
        f = folds[k_fold]
        te = np.isin(person, f)
        model, obs = fit_fold(cfg, lm, observations, person, ~te, {})
        if save_dir is not None:
            model.meta["cv_test"] = list(map(str, f))
            model.save(ensure_writable_dir(Path(save_dir)) / f"fold_{k_fold}.npz")
        test = obs.subset(te)
        r = evaluate_observations(model, test, np.array(model.meta["columns"]))
        scores.add(model, test, r, observations, te, f)
    return scores.summary()


def _pull_pass(cfg: TrainConfig, model, observations, te: np.ndarray) -> dict | None:
    """Per-image landmarks through the product's two-pass path: every test image (``te`` (N,) bool) estimated by
    :meth:`~facelight_torch.light.model.FaceLightModel.estimate_image` from its own landmarks with the light's
    landmark pull removed in a second pass. The pull is the model's own (fitted on its training subjects by
    :func:`fit_fold`) or, for a fold model without one (saved before the pull was stored), fitted here by
    :func:`fit_landmark_pull` on the images outside ``te`` (the fold's training subjects). Returns what
    :func:`evaluate_observations` returns; None when no pull can be fitted."""
    pull = model.pull if model.pull is not None else fit_landmark_pull(cfg, observations, ~te)
    if pull is None:
        return None
    return evaluate_images(model.with_pull(pull).with_settings(landmark_pull=True), observations, te)


def evaluate_images(model, observations, select: np.ndarray) -> dict:
    """Run ``model.estimate_image`` (the product's per-image path: sampling, estimate, the landmark pull's second
    pass when the model has one and its setting is on) on the images of ``select`` (N,) bool with their own
    landmarks; returns what :func:`evaluate_observations` returns (angles against the head-frame labels)."""
    lm = observations.image_landmarks
    idx = np.flatnonzero(select)
    results = [model.estimate_image(observations.images[i], lm[i] if np.isfinite(lm[i, :, :2]).all() else None)
               for i in idx]
    return score_estimates(results, observations.directions[idx])


def rescore_cv(cfg: TrainConfig, fold_dir: Path, overrides: dict | None = None, progress: bool = True) -> dict:
    """Re-run the estimator of saved fold models (``fold_dir/fold_K.npz`` of :func:`cross_validate`) on their
    held-out subjects, with ``overrides`` of :class:`~facelight_torch.light.estimator.EstimatorSettings`; no
    fitting. Returns what :func:`cross_validate` returns (Yale B: ``per_image`` and ``by_abs_azimuth`` too).

    ``python -m train.pipeline --rescore RUN/folds --config C [--set robust=true ...]`` (the run of ``facelight
    train --config C --out RUN``): the cheap way to measure a run-time estimator change in the same CV.
    """
    from facelight_torch.light.model import FaceLightModel

    files = sorted(Path(fold_dir).glob("fold_*.npz"), key=lambda p: int(p.stem.split("_")[1]))
    if not files:
        raise FacelightError(f"{fold_dir}: no fold_K.npz (run facelight train with cv.folds >= 2 first)")
    lm, observations, person, _ = load_training_data(cfg, progress)
    scores = _CvScores(cfg.data.source == "yale", cfg)
    for f in files:
        model = FaceLightModel.load(f)
        if overrides:
            model = model.with_settings(**overrides)
        subj = model.meta.get("cv_test")
        if not subj:
            raise FacelightError(f"{f}: no meta['cv_test'] (not written by cross_validate)")
        te = np.isin(person, subj)
        test = observations(model.positions).subset(te)
        r = evaluate_observations(model, test)
        scores.add(model, test, r, observations, te, subj)
    return scores.summary()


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
        cv = cross_validate(cfg, lm, observations, person, progress, desc.get("cv_persons"), save_dir=out / "folds")
        write_json(out / "cv.json", cv)
        info["cv"] = {k: v for k, v in cv.items() if k != "folds"}
        print(format_cv(cv))
    write_json(out / "metadata.json", info)
    print(f"wrote {out / 'model.npz'} (J={model.num_points}, L={model.degree}, solver={model.settings.solver})")
    return info


def add_directionless_prior(model_path: Path, config: Path, out: Path) -> list[float] | None:
    """Give an existing model the direction it reports for nearly all-ambient faces
    (:func:`train.fit.directionless_direction`), fitted on the training data of ``config`` sampled at the model's
    positions (its own training data: the model's T is unchanged); writes the model to ``out``.

    ``python -m train.pipeline --add-directionless-prior MODEL --config C --out OUT`` (the bundled default got its
    prior this way, from ``configs/refine-headpose.yaml``).
    """
    from facelight_torch.light.model import FaceLightModel

    from .fit import directionless_direction

    cfg = load_config(TrainConfig, config)
    model = FaceLightModel.load(model_path)
    if model.settings.directionless_direction is not None:
        model = model.with_settings(directionless_direction=None)
    lm, observations, person, _ = load_training_data(cfg, progress=True)
    d = directionless_direction(model, observations(model.positions))
    model = model.with_settings(directionless_direction=d)
    model.meta["directionless_direction"] = d
    model.save(out)
    print(f"directionless direction {d}; wrote {out}")
    return d


def add_landmark_pull(model_path: Path, config: Path, out: Path) -> None:
    """Give an existing model the light's landmark pull (:func:`fit_landmark_pull`, config ``landmark_pull``)
    fitted on the training data of ``config`` (every subject: the model's own training data; T and settings
    unchanged); writes the model to ``out``.

    ``python -m train.pipeline --add-landmark-pull MODEL --config C --out OUT`` (the bundled default got its pull
    this way, from ``configs/refine-headpose.yaml``).
    """
    from facelight_torch.light.model import FaceLightModel

    cfg = load_config(TrainConfig, config)
    model = FaceLightModel.load(model_path)
    lm, observations, person, _ = load_training_data(cfg, progress=True)
    pull = fit_landmark_pull(cfg, observations, np.ones(len(person), bool))
    if pull is None:
        raise FacelightError(f"{config}: no landmark pull could be fitted (landmark_pull.enabled, Yale B data)")
    model = model.with_pull(pull)
    model.meta["landmark_pull"] = {"degree": pull.degree, "ridge": cfg.landmark_pull.ridge,
                                   "min_images": cfg.landmark_pull.min_images, "config": str(config)}
    model.save(out)
    print(f"landmark pull of degree {pull.degree} (largest limit {pull.limit.max():.3f} eye distances); wrote {out}")


def _parse_overrides(items: list[str]) -> dict:
    """``KEY=VALUE`` strings -> EstimatorSettings overrides (values parsed as YAML: numbers, true/false, lists)."""
    import yaml

    from facelight_torch.errors import ConfigError
    from facelight_torch.light.estimator import EstimatorSettings

    fields = set(EstimatorSettings.__dataclass_fields__)
    out = {}
    for it in items:
        k, sep, v = it.partition("=")
        if not sep or k not in fields:
            raise ConfigError(f"--set {it!r}: expected KEY=VALUE with KEY an EstimatorSettings field")
        out[k] = yaml.safe_load(v)
    return out


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(prog="python -m train.pipeline")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--add-directionless-prior", metavar="MODEL", type=Path,
                   help="fit the directionless direction on the config's data and write MODEL with it to OUT")
    g.add_argument("--add-landmark-pull", metavar="MODEL", type=Path,
                   help="fit the light's landmark pull on the config's data and write MODEL with it to OUT")
    g.add_argument("--cv-fold", metavar="K", type=int,
                   help="fit CV fold K of the config alone and save it as OUT/fold_K.npz (then --rescore OUT)")
    g.add_argument("--rescore", metavar="FOLD_DIR", type=Path,
                   help="re-run the estimator of the fold models of a `facelight train` run (RUN/folds) on their "
                        "held-out subjects, no fitting")
    ap.add_argument("--config", type=Path, required=True)
    ap.add_argument("--out", type=Path, help="model file (--add-directionless-prior) or cv JSON (--rescore)")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="--rescore: estimator settings")
    a = ap.parse_args()
    from facelight_torch.errors import one_line_errors

    with one_line_errors("python -m train.pipeline"):  # an expected failure (bad file, config, folder): one line
        if a.add_directionless_prior is not None:
            if a.out is None:
                ap.error("--add-directionless-prior needs --out")
            add_directionless_prior(a.add_directionless_prior, a.config, a.out)
        elif a.add_landmark_pull is not None:
            if a.out is None:
                ap.error("--add-landmark-pull needs --out")
            add_landmark_pull(a.add_landmark_pull, a.config, a.out)
        elif a.cv_fold is not None:
            if a.out is None:
                ap.error("--cv-fold needs --out (the folder of the fold models)")
            cfg = load_config(TrainConfig, a.config)
            lm, observations, person, desc = load_training_data(cfg, progress=True)
            cv = cross_validate(cfg, lm, observations, person, True, desc.get("cv_persons"), save_dir=a.out,
                                only=a.cv_fold)
            print(format_cv(cv))
        else:
            cv = rescore_cv(load_config(TrainConfig, a.config), a.rescore, _parse_overrides(a.set))
            print(format_cv(cv))
            if a.out is not None:
                write_json(a.out, cv)
