"""The per-subject frame of the Yale B CV (issue 13): how much of the held-out error one rotation per subject
would remove, and whether a head pose from a face-shape fit predicts that rotation.

Every held-out image's estimate (head frame) is turned into the camera frame with its subject's relative head
pose (``train/head_pose.py``: the subject's pooled landmarks, PnP against the tracker template, relative to the
mean subject) and compared with the Yale label; the CV's angle is exactly this camera-frame error. Two questions:

* **the oracle**: one best rotation per held-out subject (:func:`best_rotation` of its estimates onto its labels,
  chosen with the labels: a bound, not a method) shows how large the per-subject frame is;
* **other poses**: the same estimates turned by each subject's pose from another pose estimate of the same
  pooled landmarks (:data:`POSE_METHODS`: PnP on the SFM mean's landmark points instead of the canonical face, or
  a joint fit of SFM shape coefficients and pose, :func:`fit_shape_pose`), and how their change of pose
  correlates with the oracle's, axis by axis. A pose method that knew the subject's true pose better would
  lower the error and correlate with the oracle (without re-fitting T; the fold models were trained with the
  tracked poses).

The same pose methods are checked on real photographs with known camera moves (``yaleB-poses``: one subject,
cameras P01..P04 about 12 deg from the frontal P00, the same light): :func:`pose_frames` prints the P0k vs P00
rotation each method reads.

``python -m train.subject_frames --folds runs/cv-folds-h16f/folds --config configs/refine-headpose.yaml
[--set fine_factor=64] [--crop-offsets]`` (the saved fold models of ``facelight train``; about 1 min).
``--crop-offsets`` adds :func:`crop_offsets`: where each crop sits in its camera's full frame (the subjects whose
ambient frame is the full 640 x 480 one), against the oracle's turn.

Example:
    >>> from facelight_torch.camera import rotation_from_euler
    >>> Q = rotation_from_euler(5.0, -3.0, 2.0)
    >>> v = np.random.default_rng(0).normal(size=(20, 3))
    >>> bool(np.allclose(best_rotation(v, v @ Q.T), Q))
    True
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from facelight_torch.errors import FacelightError, InputError, one_line_errors

__all__ = ["POSE_METHODS", "best_rotation", "fit_shape_pose", "subject_frames", "crop_offsets", "pose_frames"]

#: Pose methods compared with the tracker's (name -> (template, shape components, prior weight)): "canonical"
#: is the tracker's PnP (MediaPipe's canonical face placed on the SFM mean); "sfm-mean" PnP on the SFM mean's
#: points of the FaceMesh landmarks; "sfm-shape-K" a joint fit of K SFM shape coefficients (prior N(0, 1), the
#: weight against squared pixel residuals) and the pose.
POSE_METHODS = {"canonical": ("canonical", 0, 0.0), "sfm-mean": ("sfm", 0, 0.0), "sfm-shape-20": ("sfm", 20, 1.0),
                "sfm-shape-63": ("sfm", 63, 1.0)}


def best_rotation(estimates: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The rotation Q (3, 3) that best turns ``estimates`` (N, 3) onto ``truth`` (N, 3) (least squares on the
    vectors, scipy's ``Rotation.align_vectors``): ``truth ~ estimates @ Q.T``."""
    from scipy.spatial.transform import Rotation

    a, b = np.asarray(estimates, np.float64), np.asarray(truth, np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape != b.shape or len(a) < 2:
        raise InputError(f"estimates and truth must be (N >= 2, 3) alike, got {a.shape} and {b.shape}")
    rot, _ = Rotation.align_vectors(b, a)
    return rot.as_matrix()


def _landmark_basis(components: int) -> tuple[np.ndarray, np.ndarray]:
    """The SFM mean's points of the 468 FaceMesh landmarks (468, 3) mm, SFM frame, and the first ``components``
    shape components at the same points (468, 3, S)."""
    from facelight_torch.synth.correspondence import load_correspondence
    from facelight_torch.synth.facemodel import FaceModel

    fm, c = FaceModel.load(), load_correspondence()
    basis = fm.basis.reshape(fm.num_vertices, 3, -1)[:, :, :components]
    comp = np.stack([c.points(basis[:, :, s], fm.triangles) for s in range(basis.shape[2])], axis=-1) \
        if components else np.zeros((468, 3, 0))
    return c.points(fm.mean, fm.triangles), comp


def fit_shape_pose(landmarks: np.ndarray, camera, template: np.ndarray, basis: np.ndarray, prior: float = 1.0,
                   points: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """One face shape and a pose per frame from 2D landmarks of several frames of the same face.

    The model point of landmark k is ``template[k] + basis[k] @ a`` (mm); frame i sees it at
    ``camera.project(X @ R_i.T + t_i)``. Minimises the squared pixel residuals plus ``prior * |a|^2`` (Gauss-Newton
    / Levenberg-Marquardt, scipy ``least_squares``), started from each frame's PnP on ``template``.

    Args:
        landmarks: (M, N, 2) pixel landmarks of M frames (N = 468; ``points`` picks the ones fitted).
        camera: a :class:`facelight_torch.camera.Camera`.
        template: (N, 3) mm; basis: (N, 3, S) shape components at the same points (S may be 0: pose only).
        prior: weight of ``|a|^2``; points: (P,) landmark indices (default
            :data:`facelight_torch.face.tracking.PNP_LANDMARKS`).

    Returns:
        rotations (M, 3, 3) template -> camera (facelight's camera frame), coefficients (S,), RMS residual (px).
    """
    from scipy.optimize import least_squares
    from scipy.spatial.transform import Rotation

    from facelight_torch.face.tracking import PNP_LANDMARKS, solve_pose

    lm = np.asarray(landmarks, np.float64)
    tpl, B = np.asarray(template, np.float64), np.asarray(basis, np.float64)
    if lm.ndim != 3 or lm.shape[2] < 2 or tpl.shape != (lm.shape[1], 3) or B.shape[:2] != tpl.shape:
        raise InputError(f"landmarks (M, N, 2), template (N, 3) and basis (N, 3, S) must agree, got {lm.shape}, "
                         f"{tpl.shape}, {B.shape}")
    idx = PNP_LANDMARKS if points is None else np.asarray(points)
    uv, P0, Bi = lm[:, idx, :2], tpl[idx], B[idx]
    m, s = len(lm), B.shape[2]
    x0 = []
    for i in range(m):
        R, t, _ = solve_pose(uv[i], P0, camera)
        x0 += [Rotation.from_matrix(R).as_rotvec(), t]
    x0 = np.concatenate(x0 + [np.zeros(s)])

    def residuals(x: np.ndarray) -> np.ndarray:
        X = P0 + Bi @ x[6 * m:]
        r = [camera.project(X @ Rotation.from_rotvec(x[6 * i:6 * i + 3]).as_matrix().T + x[6 * i + 3:6 * i + 6])
             - uv[i] for i in range(m)]
        return np.concatenate([np.concatenate(r).ravel(), np.sqrt(prior) * x[6 * m:]])

    sol = least_squares(residuals, x0, method="trf", x_scale="jac")
    px = residuals(sol.x)[:2 * m * len(idx)].reshape(-1, 2)
    rots = np.stack([Rotation.from_rotvec(sol.x[6 * i:6 * i + 3]).as_matrix() for i in range(m)])
    return rots, sol.x[6 * m:], float(np.sqrt((px ** 2).sum(1).mean()))


def _method_parts(method: str, cache: dict) -> tuple[np.ndarray, np.ndarray, float]:
    """(template (468, 3), basis (468, 3, S), prior) of a :data:`POSE_METHODS` entry, in the head frame."""
    from facelight_torch.face.head_frame import head_from_sfm, head_points
    from facelight_torch.face.tracking import load_template

    which, s, prior = POSE_METHODS[method]
    if which == "canonical":
        return head_points(load_template()), np.zeros((468, 3, 0)), prior
    if "sfm" not in cache:
        cache["sfm"] = _landmark_basis(63)
    mean, comp = cache["sfm"]
    comp = comp[:, :, :s]
    return head_points(mean), np.einsum("ij,kjs->kis", head_from_sfm(), comp), prior


def _angles(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


def subject_frames(cfg, fold_dir: Path, overrides: dict | None = None, progress: bool = False) -> dict:
    """The held-out estimates of the saved folds (as ``train.pipeline --rescore``), scored in the camera frame
    with each :data:`POSE_METHODS` pose and with the oracle rotation per subject. Returns a dict of the figures:
    ``mean_deg`` / ``median_deg`` per method (``tracked``: the CV's own figure), per-axis (yaw, pitch, roll)
    std of each method's pose change from the tracked pose and its correlation with the oracle's."""
    from facelight_torch.camera import euler_angles
    from facelight_torch.face.tracking import Camera
    from facelight_torch.light.model import FaceLightModel
    from facelight_torch.yale import YALE_FOCAL_PX, mean_rotation

    from .fit import evaluate_observations
    from .head_pose import yale_head_rotations
    from .pipeline import load_training_data

    files = sorted(Path(fold_dir).glob("fold_*.npz"))
    if not files:
        raise FacelightError(f"{fold_dir}: no fold_K.npz (run facelight train with cv.folds >= 2 first)")
    lm, observations, person, _ = load_training_data(cfg, progress)
    R_track, _ = yale_head_rotations(lm, person)
    dirs_head = observations.directions
    truth = np.einsum("nij,nj->ni", R_track, dirs_head)  # the Yale labels (camera frame)
    est = np.full_like(truth, np.nan)
    usable = np.zeros(len(person), bool)
    for f in files:
        model = FaceLightModel.load(f)
        if overrides:
            model = model.with_settings(**overrides)
        te = np.isin(person, model.meta.get("cv_test", []))
        r = evaluate_observations(model, observations(model.positions).subset(te))
        est[te], usable[te] = r["direction"], ~r["flagged"]
    subjects = [s for s in dict.fromkeys(person.tolist()) if np.any(usable & (person == s))]

    def score(poses: dict) -> tuple[float, float]:
        Rs = np.stack([poses.get(s, np.eye(3)) for s in person])
        a = _angles(np.einsum("nij,nj->ni", Rs[usable], est[usable]), truth[usable])
        return float(a.mean()), float(np.median(a))

    tracked = {s: R_track[np.flatnonzero(person == s)[0]] for s in subjects}
    oracle = {}
    for s in subjects:
        i = usable & (person == s)
        oracle[s] = best_rotation(est[i] @ tracked[s].T, truth[i]) @ tracked[s]
    d_oracle = np.array([euler_angles(oracle[s] @ tracked[s].T) for s in subjects])
    out = {"subjects": len(subjects), "images": int(usable.sum()), "methods": {}}
    out["methods"]["tracked"] = dict(zip(("mean_deg", "median_deg"), score(tracked)))
    out["methods"]["oracle"] = dict(zip(("mean_deg", "median_deg"), score(oracle)),
                                    change_std_deg=d_oracle.std(0).tolist())
    out["oracle_change_deg"] = {s: d.tolist() for s, d in zip(subjects, d_oracle)}  # (yaw, pitch, roll) each
    out["pooled_landmarks"] = {s: lm[np.flatnonzero(person == s)[0], :, :2].tolist() for s in subjects}
    cam = Camera.for_frame(168, 192, YALE_FOCAL_PX)
    cache: dict = {}
    for method in POSE_METHODS:
        tpl, basis, prior = _method_parts(method, cache)
        absolute = {s: fit_shape_pose(lm[np.flatnonzero(person == s)[:1], :, :2], cam, tpl, basis, prior)[0][0]
                    for s in subjects}  # one pooled landmark set per subject
        M = mean_rotation(np.stack(list(absolute.values())))
        rel = {s: R @ M.T for s, R in absolute.items()}
        d = np.array([euler_angles(rel[s] @ tracked[s].T) for s in subjects])
        corr = [float(np.corrcoef(d[:, k], d_oracle[:, k])[0, 1]) if d[:, k].std() > 1e-9 else 0.0
                for k in range(3)]
        out["methods"][method] = dict(zip(("mean_deg", "median_deg"), score(rel)), change_std_deg=d.std(0).tolist(),
                                      corr_with_oracle=corr)
    return out


def crop_offsets(pooled: dict, root: Path | None = None) -> dict:
    """Where each subject's 168 x 192 crop sits in its camera's 640 x 480 frame: the subjects whose
    ``*_P00_Ambient.pgm`` is the full frame (yaleB11 on; room light only, so tone-mapped before FaceMesh), the
    similarity without rotation that maps the subject's pooled crop landmarks ``pooled[s]`` (468, 2) onto the
    frame's. Returns {subject: (scale, crop centre x, y in frame pixels, RMS px of the fit)}; subjects whose frame
    is a crop, or where no face is found, are left out.

    A crop away from the frame's centre is seen off the camera's axis, so a pose read in the crop (principal
    point at its centre) is off by about the angle of that offset: this is what the per-subject frame would
    follow if it were the cropping's."""
    import cv2

    from facelight_torch.config import shared_dir
    from facelight_torch.face.finder import FaceFinder
    from facelight_torch.yale import YALE_SIZE

    root = Path(root) if root is not None else shared_dir() / "data" / "CroppedYale"
    out = {}
    with FaceFinder(static_image_mode=True) as ff:
        for s, crop in pooled.items():
            img = cv2.imread(str(root / s / f"{s}_P00_Ambient.pgm"), cv2.IMREAD_GRAYSCALE)
            if img is None or img.shape != (480, 640):
                continue
            # lit by the room alone (face values ~5-15 of 255): the exposure is scaled up before FaceFinder's own
            # tone-mapped retries, which alone find 7 of the 18 full frames' faces (this: 8)
            f = img.astype(np.float64)
            g = np.clip((f / max(1.0, np.percentile(f, 99.5))) ** 0.5 * 255, 0, 255).astype(np.uint8)
            ff.reset()
            found = ff.find(g)
            if found is None:
                continue
            full, c = found.landmarks[:, :2].astype(np.float64), np.asarray(crop, np.float64)
            A = np.concatenate([c.reshape(-1, 1), np.tile(np.eye(2), (len(c), 1))], 1)
            (a, tx, ty), *_ = np.linalg.lstsq(A, full.reshape(-1), rcond=None)
            rms = float(np.sqrt(np.mean(((a * c + [tx, ty]) - full) ** 2) * 2))
            h, w = YALE_SIZE
            out[s] = (float(a), float(a * w / 2 + tx), float(a * h / 2 + ty), rms)
    return out


def pose_frames(folder: Path | None = None) -> dict:
    """Each :data:`POSE_METHODS` pose on the real ``yaleB-poses`` frames (one subject, static FaceMesh, the
    tracker's default focal; the shape fits take one shape for all frames): the rotation angle (deg) of every
    P0k frame against the P00 frame under the same light. Returns {method: {"P0k light": deg}}."""
    import cv2

    from facelight_torch.camera import rotation_angle_deg
    from facelight_torch.config import shared_dir
    from facelight_torch.face.landmarks import FaceLandmarker
    from facelight_torch.face.tracking import Camera

    root = Path(folder) if folder is not None else shared_dir() / "data" / "yaleB-poses"
    files = sorted(root.glob("*_P0*.pgm"))
    if not files:
        raise InputError(f"{root}: no yaleB-poses frames (*_P0k*.pgm)")
    found, size = {}, None
    with FaceLandmarker(static_image_mode=True) as det:
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise InputError(f"{f}: cannot read the image")
            pts = det.detect(img)
            if pts is not None:
                found[f.stem.split("_")[1]] = pts[:, :2]
                size = img.shape[1], img.shape[0]
    if not found:
        raise InputError(f"{root}: no face found in any frame")
    keys = sorted(found)
    cam = Camera.for_frame(*size)
    cache: dict = {}
    out = {}
    for method in POSE_METHODS:
        tpl, basis, prior = _method_parts(method, cache)
        R, _, _ = fit_shape_pose(np.stack([found[k] for k in keys]), cam, tpl, basis, prior)
        Rk = dict(zip(keys, R))
        out[method] = {f"{k[:3]} {k[3:]}": rotation_angle_deg(Rk[k] @ Rk["P00" + k[3:]].T)
                       for k in keys if not k.startswith("P00") and "P00" + k[3:] in Rk}
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m train.subject_frames --folds DIR --config C [--set KEY=VALUE ...] [--no-poses]``."""
    from facelight_torch.config import load_config

    from .config import TrainConfig
    from .pipeline import _parse_overrides

    ap = argparse.ArgumentParser(prog="python -m train.subject_frames", description=__doc__.splitlines()[0])
    ap.add_argument("--folds", type=Path, required=True, help="the fold_K.npz of a facelight train run (RUN/folds)")
    ap.add_argument("--config", type=Path, required=True, help="that run's training config")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="estimator settings (as --rescore)")
    ap.add_argument("--no-poses", action="store_true", help="skip the yaleB-poses check")
    ap.add_argument("--crop-offsets", action="store_true",
                    help="also: each subject's crop position in its full ambient frame against the oracle's turn")
    a = ap.parse_args(argv)
    os.environ.setdefault("GLOG_minloglevel", "2")
    with one_line_errors("python -m train.subject_frames"):
        r = subject_frames(load_config(TrainConfig, a.config), a.folds, _parse_overrides(a.set))
        poses = None if a.no_poses else pose_frames()
        crops = crop_offsets(r["pooled_landmarks"]) if a.crop_offsets else None
    print(f"{r['images']} held-out images of {r['subjects']} subjects, camera-frame error with each subject's pose")
    print(f"{'pose':14s} {'mean':>6s} {'median':>7s}   change from tracked, std (yaw, pitch, roll) / corr with oracle")
    for name, m in r["methods"].items():
        extra = ""
        if "change_std_deg" in m:
            extra = "  std " + " ".join(f"{v:4.2f}" for v in m["change_std_deg"])
        if "corr_with_oracle" in m:
            extra += "  corr " + " ".join(f"{v:+.2f}" for v in m["corr_with_oracle"])
        print(f"{name:14s} {m['mean_deg']:6.3f} {m['median_deg']:7.3f} {extra}")
    if crops:
        print(f"crop centre in the 640 x 480 frame (from {len(crops)} full ambient frames with a face found) and the "
              "oracle's turn (yaw, pitch, roll deg):")
        rows = []
        for s, (sc, cx, cy, rms) in crops.items():
            o = r["oracle_change_deg"][s]
            rows.append([cx, cy, *o])
            print(f"  {s}  scale {sc:.3f}  centre {cx:6.1f} {cy:6.1f}  (fit {rms:.1f} px)  oracle "
                  + " ".join(f"{v:+5.2f}" for v in o))
        if len(rows) >= 3:
            m = np.array(rows)
            print("  corr of the crop's x / y offset with the oracle's yaw, pitch, roll: "
                  + ", ".join(f"{np.corrcoef(m[:, 0], m[:, 2 + k])[0, 1]:+.2f} / {np.corrcoef(m[:, 1], m[:, 2 + k])[0, 1]:+.2f}"
                              for k in range(3)))
    if poses:
        print("yaleB-poses, P0k vs P00 (deg; the cameras are about 12 deg apart):")
        for name, rel in poses.items():
            print(f"  {name:14s} " + "  ".join(f"{k} {v:4.1f}" for k, v in rel.items()))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
