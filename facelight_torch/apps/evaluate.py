"""``facelight evaluate yale|poses|video`` (poses and video: see their modules). ``yale``: light-direction error of a model on the Cropped Extended Yale Face Database B.

For every labelled image: landmarks (MediaPipe FaceMesh; by default the median over the subject's images, which
share one pose, as a tracker would give on a still head; ``--landmarks image`` uses each image's own detection),
sample intensities, estimate the light, compare the dominant direction with the true one. The estimate is in the
head frame and the labels in the camera frame; ``--labels head`` (the default) turns each label into the
subject's head frame with the subject's tracked pose relative to the mean subject pose
(:func:`facelight_torch.yale.yale_head_rotations`; the P00 calibration of face/head_frame.py makes the mean Yale
head frontal), ``--labels camera`` takes every head as exactly frontal (the head frame = the camera frame). Both
figures are printed and written (``camera_labels``, ``head_labels``). Black images and faces without landmarks
are flagged unusable and excluded from the angles (but counted).

Writes ``--json OUT`` (atomically) and a PNG beside it with estimated vs. true azimuth and elevation (the
paper's Figure 6).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from facelight_torch.atomic import atomic_path, ensure_writable_dir, write_json
from facelight_torch.config import shared_dir
from facelight_torch.errors import FacelightError, InputError
from facelight_torch.light.core import load_model

__all__ = ["evaluate_yale", "configure_parser", "main", "AZIMUTH_BINS", "azimuth_bin", "summarise"]

AZIMUTH_BINS = ((0, 25), (25, 60), (60, 95), (95, 130))


def azimuth_bin(az: float) -> str | None:
    """The |azimuth| bin (``"lo-hi"`` of :data:`AZIMUTH_BINS`, the first includes 0) of a Yale B azimuth in degrees.

    Example:
        >>> azimuth_bin(-110.0), azimuth_bin(0.0), azimuth_bin(25.0), azimuth_bin(140.0)
        ('95-130', '0-25', '0-25', None)
    """
    a = abs(az)
    for lo, hi in AZIMUTH_BINS:
        if (lo == 0 and a <= hi) or (lo < a <= hi):
            return f"{lo}-{hi}"
    return None


def summarise(angles: np.ndarray) -> dict:
    """Count, mean, median and standard deviation (deg; None when empty) of errors ``angles`` (N,) in degrees.

    Example:
        >>> summarise(np.array([1.0, 2.0, 6.0]))["median_deg"]
        2.0
    """
    a = np.asarray(angles, np.float64)
    if len(a) == 0:
        return {"n": 0, "mean_deg": None, "median_deg": None, "std_deg": None}
    return {"n": int(len(a)), "mean_deg": float(a.mean()), "median_deg": float(np.median(a)),
            "std_deg": float(a.std())}


def evaluate_yale(model, data: str | Path, subjects: list[str] | None = None, landmarks_mode: str = "subject",
                  progress: bool = True, warn=None, labels: str = "head") -> dict:
    """Evaluate ``model`` on Yale B; returns the result dict (see the module docstring for the fields).
    ``labels``: "head" (each label in its subject's head frame) or "camera" (every head frontal)."""
    from facelight_torch.light.sh import direction_to_azel
    from facelight_torch.light.core import angle_deg
    from facelight_torch.yale import detect_landmarks, load_yale, subject_landmarks, yale_head_rotations

    if labels not in ("head", "camera"):
        raise InputError(f"labels must be 'head' or 'camera', got {labels!r}")
    warn = warn or (lambda msg: print(f"warning: {msg}", file=sys.stderr))
    ds = load_yale(data, subjects)
    for path, reason in ds.skipped:
        warn(f"skipped {reason}")
    t0 = time.perf_counter()
    lm_img = detect_landmarks(ds, progress=progress)
    t_lm = (time.perf_counter() - t0) / max(len(ds.images), 1)
    lm = subject_landmarks(ds, lm_img) if landmarks_mode == "subject" else lm_img
    # the light's landmark pull (a model's second pass) is for each image's own landmarks, not a subject's median
    pull_used = bool(getattr(model, "use_pull", False))
    if landmarks_mode == "subject" and pull_used:
        model, pull_used = model.one_pass(), False
    person = np.array([im.subject for im in ds.images])
    # head -> camera rotation of each image's subject (median landmarks of the subject, relative to the mean pose)
    R_head, pose_stats = yale_head_rotations(lm_img, person)
    alt = "camera" if labels == "head" else "head"
    alt_angles = []
    per_image = []
    est_dirs, true_dirs = [], []
    t_est = 0.0
    from tqdm import tqdm

    for i, im in enumerate(tqdm(ds.images, desc="estimate", unit="img", disable=not progress)):
        face = lm[i] if np.isfinite(lm[i, :, :2]).all() else None
        t1 = time.perf_counter()
        r = model.estimate_image(im.image, face)
        t_est += time.perf_counter() - t1
        rec = {"file": str(im.path.name), "subject": im.subject, "azimuth": im.azimuth, "elevation": im.elevation,
               "flagged": not r.usable, "reason": r.reason, "angle_deg": None, "confidence": float(r.confidence),
               "model": r.model, "ambient_share": float(r.ambient_share), "has_direction": bool(r.has_direction)}
        if r.usable:
            d_head = R_head[i].T @ im.direction  # the label in the subject's head frame
            a_cam, a_head = float(angle_deg(r.direction, im.direction)), float(angle_deg(r.direction, d_head))
            ang = a_head if labels == "head" else a_cam
            alt_angles.append(a_cam if labels == "head" else a_head)
            rec["angle_deg"] = ang
            rec[f"angle_{alt}_labels_deg"] = alt_angles[-1]
            rec["estimated_direction"] = [float(x) for x in r.direction]
            est_dirs.append(r.direction)
            true_dirs.append(d_head if labels == "head" else im.direction)
        per_image.append(rec)
    for path, reason in ds.skipped:
        per_image.append({"file": path.name, "subject": path.parent.name, "flagged": True, "reason": reason,
                          "angle_deg": None, "unreadable": True})
    angles = np.array([r["angle_deg"] for r in per_image if r["angle_deg"] is not None])
    s = summarise(angles)
    out = {
        "dataset": "yale",
        "data": str(Path(data)),
        "subjects": ds.subjects(),
        "landmarks": landmarks_mode,
        "landmark_pull": pull_used,
        "labels": labels,
        "subject_pose_stats": pose_stats,
        "n_images": ds.n_found,
        "n_unreadable": len(ds.skipped),
        "n_flagged": int(sum(r["flagged"] for r in per_image)),
        "n_evaluated": int(len(angles)),
        "mean_deg": s["mean_deg"],
        "median_deg": s["median_deg"],
        "std_deg": s["std_deg"],
        "share_over_75": float((angles > 75).mean()) if len(angles) else None,
    }
    # estimates whose light is nearly all ambient (light.core.DIRECTIONLESS_SHARE) report a direction that means
    # little: counted, and the angles also summarised without them (the figures above include them)
    a_dir = np.array([r["angle_deg"] for r in per_image if r["angle_deg"] is not None and r["has_direction"]])
    out[f"{labels}_labels"] = {**s, "share_over_75": out["share_over_75"]}
    aa = np.array(alt_angles)
    out[f"{alt}_labels"] = {**summarise(aa), "share_over_75": float((aa > 75).mean()) if len(aa) else None}
    out["n_directionless"] = int(len(angles) - len(a_dir))
    out["with_direction"] = {**summarise(a_dir),
                             "share_over_75": float((a_dir > 75).mean()) if len(a_dir) else None}
    if est_dirs:
        e_az, e_el = direction_to_azel(np.stack(est_dirs))
        t_az, t_el = direction_to_azel(np.stack(true_dirs))
        daz = (e_az.numpy() - t_az.numpy() + 180) % 360 - 180
        out["azimuth_mae_deg"] = float(np.abs(daz).mean())
        out["elevation_mae_deg"] = float(np.abs(e_el.numpy() - t_el.numpy()).mean())
    else:
        out["azimuth_mae_deg"] = out["elevation_mae_deg"] = None
    bins = {}
    for lo, hi in AZIMUTH_BINS:
        key = f"{lo}-{hi}"
        a = [r["angle_deg"] for r in per_image if r.get("angle_deg") is not None and azimuth_bin(r["azimuth"]) == key]
        n_all = sum(1 for r in per_image if "azimuth" in r and azimuth_bin(r["azimuth"]) == key)
        bins[key] = {**summarise(np.array(a)), "n_images": n_all}
    out["by_abs_azimuth"] = bins
    out["seconds_per_image"] = t_est / max(len(ds.images), 1)
    out["landmark_seconds_per_image"] = t_lm
    out["model"] = getattr(model, "meta", {}).get("name") if hasattr(model, "meta") else None
    out["per_image"] = per_image
    return out


def plot_figure6(result: dict, path: Path) -> None:
    """Estimated vs. true azimuth and elevation, like the paper's Figure 6."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from facelight_torch.light.sh import direction_to_azel

    rows = [r for r in result["per_image"] if r.get("angle_deg") is not None]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4.6))
    if rows:
        est = np.array([r["estimated_direction"] for r in rows])
        e_az, e_el = (t.numpy() for t in direction_to_azel(est))
        t_az = np.array([r["azimuth"] for r in rows])
        t_el = np.array([r["elevation"] for r in rows])
        for a, t, e, name in ((ax[0], t_az, e_az, "azimuth"), (ax[1], t_el, e_el, "elevation")):
            a.scatter(t + np.random.default_rng(0).uniform(-1.5, 1.5, len(t)), e, s=6, alpha=0.35)
            lim = (-135, 135) if name == "azimuth" else (-45, 95)
            a.plot(lim, lim, "k--", lw=1)
            for tv in np.unique(t):
                sel = t == tv
                a.plot(tv, np.median(e[sel]), "r_", ms=10, mew=2)
            a.set_xlim(*lim)
            a.set_xlabel(f"true {name} (deg)")
            a.set_ylabel(f"estimated {name} (deg)")
            a.grid(alpha=0.3)
    fig.suptitle(f"Yale B: {result['n_evaluated']} images, mean {result['mean_deg']:.1f} deg, median "
                 f"{result['median_deg']:.1f} deg (red: median per true angle)" if rows else "no estimates")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)


def print_table(r: dict, file=sys.stdout) -> None:
    def f(v):
        return "-" if v is None else f"{v:.2f}"

    pull = ", the light's landmark pull removed (second pass)" if r.get("landmark_pull") else ""
    print(f"Yale B ({len(r['subjects'])} subjects, landmarks per {r['landmarks']}{pull}, labels in the "
          f"{r['labels']} frame)", file=file)
    print(f"  images found {r['n_images']}, flagged {r['n_flagged']} (unreadable {r['n_unreadable']}), "
          f"evaluated {r['n_evaluated']}", file=file)
    print(f"  angle error: mean {f(r['mean_deg'])}  median {f(r['median_deg'])}  std {f(r['std_deg'])}  "
          f"over 75 deg {f(100 * r['share_over_75'] if r['share_over_75'] is not None else None)} %", file=file)
    alt = "camera" if r["labels"] == "head" else "head"
    a = r[f"{alt}_labels"]
    print(f"  against {alt}-frame labels: mean {f(a['mean_deg'])}  median {f(a['median_deg'])}", file=file)
    wd = r["with_direction"]
    print(f"  without the {r['n_directionless']} nearly all-ambient estimates (no direction): mean {f(wd['mean_deg'])}  "
          f"median {f(wd['median_deg'])}  over 75 deg "
          f"{f(100 * wd['share_over_75'] if wd['share_over_75'] is not None else None)} %", file=file)
    print(f"  azimuth MAE {f(r['azimuth_mae_deg'])}  elevation MAE {f(r['elevation_mae_deg'])}", file=file)
    print("  |azimuth|   n    mean  median", file=file)
    for k, b in r["by_abs_azimuth"].items():
        print(f"  {k:>8s} {b['n']:4d}  {f(b['mean_deg']):>6s}  {f(b['median_deg']):>6s}", file=file)
    print(f"  estimate {1e6 * r['seconds_per_image']:.0f} us/image (sampling + solve); landmarks "
          f"{1e3 * r['landmark_seconds_per_image']:.1f} ms/image (0 when cached)", file=file)


def configure_parser(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", choices=["yale", "poses", "video"],
                   help="yale: Yale B photographs; poses: an independent pose x light render grid "
                   "(facelight_torch.apps.evaluate_poses); video: the light's spread on a static-light clip "
                   "(facelight_torch.apps.evaluate_video)")
    p.add_argument("input", nargs="?", default=None, help="video: the clip (or a lighting.jsonl of a run)")
    p.add_argument("--out", default=None, help="poses / video: write the report into this folder")
    p.add_argument("--identities", type=int, default=1, help="poses: the SFM mean + (n - 1) new identities")
    p.add_argument("--static", action="store_true", help="video: the clip's light does not change")
    p.add_argument("--visibility", action="store_true",
                   help="poses / video: drop the positions the pose turns away (facelight_torch.face.visibility)")
    p.add_argument("--shadows", action="store_true",
                   help="poses: the plain renders' light casts shadows (pyrender's directional shadow map, with its "
                   "speckle on lit surfaces; off: pyrender's default, no shadows)")
    p.add_argument("--gamma", type=float, default=2.2, help="video: camera gamma (default 2.2, as facelight run)")
    p.add_argument("--data", default=None, help="the CroppedYale folder (default: $FACELIGHT_SHARED/data/CroppedYale)")
    p.add_argument("--subjects", default=None, help="comma-separated subjects, e.g. yaleB01,yaleB02 (default all)")
    p.add_argument("--model", default=None, help="model file (.npz or .onnx; default: the bundled model)")
    p.add_argument("--json", default=None, help="write the result JSON here (and a PNG beside it)")
    p.add_argument("--labels", choices=["head", "camera"], default="head",
                   help="yale: compare with each label turned into its subject's head frame (default) or with the "
                        "camera-frame label (every head frontal)")
    p.add_argument("--landmarks", choices=["subject", "image"], default="subject",
                   help="landmarks per subject (median, default) or per image")
    p.add_argument("--solver", default=None, help="override the model's solver (ls, ridge, nonneg, single, double, "
                   "sh1, sh2, auto)")
    p.add_argument("--robust", action="store_true", help="robust down-weighting of disagreeing positions")
    p.add_argument("--no-pull", action="store_true",
                   help="yale --landmarks image: one pass, without removing the light's landmark pull (a model "
                        "with a pull removes it by default; --landmarks subject never does)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def main(args: argparse.Namespace) -> int:
    if args.dataset == "poses":
        from facelight_torch.apps.evaluate_poses import run

        return run(args)
    if args.dataset == "video":
        from facelight_torch.apps.evaluate_video import run

        return run(args)
    data = Path(args.data) if args.data else shared_dir() / "data" / "CroppedYale"
    json_path = Path(args.json) if args.json else None
    if json_path is not None:
        if json_path.is_dir():
            raise InputError(f"--json {json_path}: is a folder, give a file name")
        try:
            ensure_writable_dir(json_path.parent if str(json_path.parent) else Path("."))
        except OSError as e:
            raise FacelightError(f"--json {json_path}: {e}") from None
    subjects = [s.strip() for s in args.subjects.split(",") if s.strip()] if args.subjects else None
    model = load_model(args.model)
    if args.solver or args.robust:
        kw = {}
        if args.solver:
            from facelight_torch.light.estimator import SOLVERS

            if args.solver not in SOLVERS:
                raise InputError(f"--solver {args.solver!r}: not one of {', '.join(SOLVERS)}")
            kw["solver"] = args.solver
        if args.robust:
            kw["robust"] = True
        if not hasattr(model, "with_settings"):
            raise InputError("--solver/--robust need an .npz model (an ONNX model has its solver built in)")
        model = model.with_settings(**kw)
    if getattr(args, "no_pull", False):
        model = model.one_pass()
    result = evaluate_yale(model, data, subjects, args.landmarks, progress=not args.quiet, labels=args.labels)
    result["model_path"] = str(args.model) if args.model else "bundled default"
    print_table(result)
    if result["n_evaluated"] == 0:
        print(f"facelight evaluate: error: no usable image in {data}", file=sys.stderr)
        return 1
    if json_path is not None:
        write_json(json_path, result)
        png = json_path.with_suffix(".png")
        plot_figure6(result, png)
        print(f"wrote {json_path} and {png}")
    return 0
