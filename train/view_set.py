"""View sets from fitted models (:mod:`facelight_torch.light.view_set`): their range from the near member's
training faces, a subject-disjoint CV, and the manifest of an all-subject pair.

The range is fixed by a rule, not by any evaluation: the near member alone up to the median viewing angle of the
subjects it was trained on, none beyond the largest (:meth:`~facelight_torch.light.view_set.ViewRange.
from_training_views`). On Cropped Yale B a subject's view is its tracked head pose relative to the mean subject
(:func:`~facelight_torch.yale.yale_head_rotations`, the pose training puts each label into the head frame with).

``python -m train.view_set cv --near-folds N --far-folds F --config C [--set fine_factor=64] [--out JSON]``: the
fold models of two CVs of the same folds (``facelight train`` / ``train.pipeline --cv-fold`` / ``train.nested_cv``
runs' ``folds``), each fold's view set scored on its held-out subjects at their own views; prints the pooled, the
per-image and the per-image-with-pull-removed figures beside the far members' alone.

``python -m train.view_set build --near M --far M --config C --out DIR/NAME.json``: the manifest of two
all-subject models, its range from the config's subjects.

Example:
    >>> views = subject_views(np.stack([np.eye(3), np.eye(3)]), np.array(["a", "a"]))
    >>> views
    {'a': 0.0}
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from facelight_torch.errors import FacelightError, one_line_errors

__all__ = ["subject_views", "yale_views", "view_set_cv", "build_view_set", "main"]


def subject_views(rotations: np.ndarray, person: np.ndarray) -> dict[str, float]:
    """Each subject's viewing angle (deg) from per-image head rotations (N, 3, 3) and labels (N,) (the first
    image's: Yale B has one pose per subject)."""
    from facelight_torch.camera import view_angle_deg

    R = np.asarray(rotations, np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or len(R) != len(person):
        raise FacelightError(f"rotations must be (N, 3, 3) with N = {len(person)}, got {R.shape}")
    out: dict[str, float] = {}
    for s, r in zip(np.asarray(person).tolist(), R):
        if s not in out:
            out[str(s)] = float(view_angle_deg(r))
    return out


def yale_views(cfg, lm: np.ndarray, person: np.ndarray) -> tuple[np.ndarray, dict[str, float]]:
    """(N, 3, 3) head rotations and each subject's viewing angle for the Yale B data of ``cfg`` (``lm`` and
    ``person`` of :func:`~train.pipeline.load_training_data`), as training tracks them."""
    from facelight_torch.yale import yale_head_rotations

    if cfg.data.source != "yale" or cfg.data.head_pose != "tracked":
        raise FacelightError("view sets are ranged on Yale B faces with tracked head poses (data.source: yale, "
                             f"data.head_pose: tracked), got {cfg.data.source} / {cfg.data.head_pose}")
    R, _ = yale_head_rotations(lm, person)
    return R, subject_views(R, person)


def _fold_files(folder: Path) -> list[Path]:
    files = sorted(Path(folder).glob("fold_*.npz"), key=lambda p: int(p.stem.split("_")[1]))
    if not files:
        raise FacelightError(f"{folder}: no fold_K.npz (the folds of a facelight train / train.nested_cv run)")
    return files


def view_set_cv(cfg, near_dir: Path, far_dir: Path, overrides: dict | None = None, progress: bool = True) -> dict:
    """Score the view sets of two CVs' fold models on their held-out subjects (see the module doc). Returns
    {"view_set": stats, "far": stats, "near": stats, "folds": [{test_subjects, full_deg, zero_deg}], "weights":
    {subject: near weight}}, each stats with ``pooled``, ``per_image`` and ``per_image_pull`` (what
    :func:`~train.pipeline.cross_validate` reports)."""
    from tqdm import tqdm

    from facelight_torch.light.model import FaceLightModel
    from facelight_torch.light.view_set import ViewRange, ViewSetModel, estimate_at_pose

    from .fit import score_estimates
    from .pipeline import _angle_stats, fit_landmark_pull, load_training_data

    near_files, far_files = _fold_files(near_dir), _fold_files(far_dir)
    if len(near_files) != len(far_files):
        raise FacelightError(f"{near_dir} has {len(near_files)} folds, {far_dir} {len(far_files)}")
    pairs = []
    for fn, ff in zip(near_files, far_files):
        near, far = FaceLightModel.load(fn), FaceLightModel.load(ff)
        subj = near.meta.get("cv_test")
        if not subj or sorted(subj) != sorted(far.meta.get("cv_test") or []):
            raise FacelightError(f"{fn} and {ff} hold out different subjects ({subj} / {far.meta.get('cv_test')})")
        if overrides:
            near, far = near.with_settings(**overrides), far.with_settings(**overrides)
        pairs.append((near, far, subj))
    lm, observations, person, _ = load_training_data(cfg, progress)
    R, views = yale_views(cfg, lm, person)
    acc = {k: {"pooled": [], "per_image": [], "per_image_pull": []} for k in ("view_set", "far", "near")}
    all_names: list[str] = []
    folds, weights = [], {}
    for near, far, subj in tqdm(pairs, desc="view-set folds", disable=not progress):
        te = np.isin(person, subj)
        rng = ViewRange.from_training_views(np.array([v for s, v in views.items() if s not in subj]))
        vs = ViewSetModel(near, far, rng)
        folds.append({"test_subjects": list(map(str, subj)), "full_deg": rng.full_deg, "zero_deg": rng.zero_deg})
        w = np.array([rng.weight(views[str(s)]) for s in person[te]])
        weights.update({str(s): rng.weight(views[str(s)]) for s in subj})
        idx = np.flatnonzero(te)
        for key, per_image in (("pooled", False), ("per_image", True)):
            Of = observations(far.positions, per_image=per_image).subset(te)
            On = Of if vs.positions is not None else observations(near.positions, per_image=per_image).subset(te)
            en = [near.estimator.estimate(On.intensities[i]) for i in range(len(idx))]
            ef = [far.estimator.estimate(Of.intensities[i]) for i in range(len(idx))]
            eb = [vs.blend(a, b, wi) for a, b, wi in zip(en, ef, w)]
            for name, res in (("view_set", eb), ("far", ef), ("near", en)):
                acc[name][key].append(score_estimates(res, Of.directions))
            if key == "pooled":
                all_names.extend(Of.names)
        # the product's per-image path: each member's own two passes (the light's landmark pull removed)
        pulled = []
        for m in (near, far):
            pull = m.pull if m.pull is not None else fit_landmark_pull(cfg, observations, ~te)
            pulled.append(m.with_pull(pull).with_settings(landmark_pull=True))
        vs_pull = ViewSetModel(pulled[0], pulled[1], rng)
        ilm = observations.image_landmarks
        for name, model in (("view_set", vs_pull), ("far", pulled[1]), ("near", pulled[0])):
            res = [estimate_at_pose(model, observations.images[i],
                                    ilm[i] if np.isfinite(ilm[i, :, :2]).all() else None, R[i]) for i in idx]
            acc[name]["per_image_pull"].append(score_estimates(res, observations.directions[idx]))
    out = {name: {k: _angle_stats(v, all_names) for k, v in parts.items()} for name, parts in acc.items()}
    return {**out, "folds": folds, "weights": weights}


def build_view_set(cfg, near_path: Path, far_path: Path, out: Path, progress: bool = True) -> Path:
    """Write the manifest ``out`` of all-subject models ``near_path`` and ``far_path``, its range from the views
    of the config's subjects (the near member's training faces: they must be the subjects it was fitted on)."""
    from facelight_torch.light.model import FaceLightModel
    from facelight_torch.light.view_set import ViewRange, ViewSetModel

    from .pipeline import load_training_data

    near, far = FaceLightModel.load(near_path), FaceLightModel.load(far_path)
    trained = near.meta.get("training_persons") or (near.meta.get("data") or {}).get("subjects")
    lm, _, person, _ = load_training_data(cfg, progress)
    _, views = yale_views(cfg, lm, person)
    if trained and sorted(map(str, trained)) != sorted(views):
        raise FacelightError(f"{near_path} was trained on {len(trained)} subjects, the config has {len(views)}: "
                             "the range must come from the near member's own training faces")
    rng = ViewRange.from_training_views(np.array(list(views.values())))
    meta = {"rule": "near alone up to the median viewing angle of its training subjects, none beyond the largest",
            "training_views_deg": {k: round(v, 3) for k, v in views.items()}, "config": str(cfg.name)}
    vs = ViewSetModel(near, far, rng, meta)
    return vs.save(out, near_path, far_path)


def main(argv: list[str] | None = None) -> int:
    from facelight_torch.atomic import write_json
    from facelight_torch.config import load_config
    from train.config import TrainConfig

    from .pipeline import _parse_overrides

    ap = argparse.ArgumentParser(prog="python -m train.view_set", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("cv", help="score two CVs' fold models as view sets on their held-out subjects")
    c.add_argument("--near-folds", type=Path, required=True)
    c.add_argument("--far-folds", type=Path, required=True)
    c.add_argument("--config", type=Path, required=True)
    c.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="estimator settings for both")
    c.add_argument("--out", type=Path, help="write the figures as JSON")
    b = sub.add_parser("build", help="write the manifest of two all-subject models")
    b.add_argument("--near", type=Path, required=True)
    b.add_argument("--far", type=Path, required=True)
    b.add_argument("--config", type=Path, required=True)
    b.add_argument("--out", type=Path, required=True)
    a = ap.parse_args(argv)
    with one_line_errors("python -m train.view_set"):
        cfg = load_config(TrainConfig, a.config)
        if a.cmd == "build":
            p = build_view_set(cfg, a.near, a.far, a.out)
            print(f"wrote {p}")
            return 0
        r = view_set_cv(cfg, a.near_folds, a.far_folds, _parse_overrides(a.set))
        if a.out is not None:
            write_json(a.out, r)
        for f in r["folds"]:
            print(f"fold {', '.join(f['test_subjects'])}: near alone <= {f['full_deg']:.2f}, none >= "
                  f"{f['zero_deg']:.2f} deg")
        print(f"{'':10s} {'pooled mean / median / >75 %':>30s} {'per-image':>18s} {'pull removed':>18s} "
              f"{'95-130 (pull removed)':>22s}")
        for name in ("far", "near", "view_set"):
            s = r[name]
            p, i, q = s["pooled"], s["per_image"], s["per_image_pull"]
            print(f"{name:10s} {p['mean_deg']:9.3f} / {p['median_deg']:6.3f} / {100 * p['share_over_75']:5.2f} "
                  f"{i['mean_deg']:11.3f} / {i['median_deg']:5.2f} {q['mean_deg']:11.3f} / {q['median_deg']:5.2f} "
                  f"{q['by_abs_azimuth']['95-130']['mean_deg']:14.2f}")
        w = np.array(list(r["weights"].values()))
        print(f"near weight over the held-out subjects: {int((w >= 1).sum())} alone, {int(((w > 0) & (w < 1)).sum())}"
              f" blended, {int((w <= 0).sum())} far alone")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
