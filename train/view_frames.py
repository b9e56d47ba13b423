"""The light estimate on real photographs from cameras off the face's axis: the ``yaleB-poses`` frames.

The 15 uncropped 640 x 480 frames of yaleB11 come from the frontal camera P00 and four cameras P01..P04 about
12 deg off the axis, with the lights fixed to the subject: the light in the face's own (head) frame is the same
for every camera, the Yale label. Each frame goes through the product's per-image path (FaceMesh landmarks by
:class:`~facelight_torch.face.finder.FaceFinder`, ``model.estimate_image``: the light in the head frame), and the
estimate is compared with the label and, for P01..P04, with the P00 estimate under the same light (no label
needed). A fold model that held yaleB11 out (``meta["cv_test"]``) sees both the subject and the views for the
first time; a model trained on all subjects has seen the subject from the front only.

``python -m train.view_frames NAME=MODEL [NAME=MODEL ...]`` prints, per model, the mean angle to the label of
the P00 and the P01..P04 frames, the P01..P04 frames' angle to their P00 estimate, and every frame's figures.
Real photographs with a known light: truth the project did not make; one subject and 15 frames, so a difference
of a degree between two models is within what these frames can tell apart.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from facelight_torch.errors import InputError, one_line_errors

__all__ = ["view_frames", "score_views"]


def view_frames(folder: Path | None = None
                ) -> list[tuple[str, int, int, np.ndarray, np.ndarray | None, np.ndarray | None]]:
    """The frames of ``folder`` (default ``$FACELIGHT_SHARED/data/yaleB-poses``): a list of (camera "P0k",
    azimuth, elevation, (480, 640, 3) uint8 BGR image, (468, 2) landmarks and (3, 3) head pose, both None where
    no face was found). The pose is the tracker's (:func:`~facelight_torch.face.tracking.solve_pose` on the
    tracker template, ``Camera.for_frame(640, 480)``), for a view set (the head pose decides its members' say)."""
    import cv2

    from facelight_torch.camera import Camera
    from facelight_torch.config import shared_dir
    from facelight_torch.face.finder import FaceFinder
    from facelight_torch.face.tracking import PNP_LANDMARKS, solve_pose, tracker_template
    from facelight_torch.yale import POSE_NAME_RE

    root = Path(folder) if folder is not None else shared_dir() / "data" / "yaleB-poses"
    files = sorted(f for f in root.glob("*.pgm") if POSE_NAME_RE.match(f.name))
    if not files:
        raise InputError(f"{root}: no yaleB-poses frames (yaleBNN_P0kA+aaaE+ee.pgm)")
    out = []
    tpl = tracker_template()[PNP_LANDMARKS]
    with FaceFinder(static_image_mode=True) as ff:
        for f in files:
            g = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            if g is None:
                raise InputError(f"{f}: cannot read the image")
            img = np.ascontiguousarray(np.repeat(g[:, :, None], 3, axis=2))
            ff.reset()
            found = ff.find(img)
            _, cam, az, el = POSE_NAME_RE.match(f.name).groups()
            lm = None if found is None else found.landmarks[:, :2].astype(np.float64)
            R = None if lm is None else solve_pose(lm[PNP_LANDMARKS], tpl,
                                                   Camera.for_frame(img.shape[1], img.shape[0]))[0]
            out.append((cam, int(az), int(el), img, lm, R))
    return out


def score_views(model, frames) -> dict:
    """Per frame (camera, azimuth, elevation, angle to the label, angle to the P00 estimate of the same light or
    NaN) for every frame with a face and an estimate with a direction, and the means: {"rows": [...], "p00": deg,
    "off_axis": deg, "off_axis_vs_p00": deg}."""
    from facelight_torch.light.core import angle_deg
    from facelight_torch.light.view_set import estimate_at_pose
    from facelight_torch.yale import yale_direction

    est = {}
    for cam, A, E, img, lm, R in frames:
        if lm is None:
            continue
        d = estimate_at_pose(model, img, lm, R).direction
        if np.all(np.isfinite(d)) and np.linalg.norm(d) > 0:  # a flagged estimate (too dark) has no direction
            est[(cam, A, E)] = d / np.linalg.norm(d)
    rows = []
    for (cam, A, E), d in sorted(est.items()):
        ref = est.get(("P00", A, E))
        rows.append((cam, A, E, float(angle_deg(d, yale_direction(A, E))),
                     float(angle_deg(d, ref)) if ref is not None and cam != "P00" else float("nan")))
    front = [r[3] for r in rows if r[0] == "P00"]
    off = [r for r in rows if r[0] != "P00"]
    pair = [r[4] for r in off if np.isfinite(r[4])]
    return {"rows": rows, "p00": float(np.mean(front)) if front else float("nan"),
            "off_axis": float(np.mean([r[3] for r in off])) if off else float("nan"),
            "off_axis_vs_p00": float(np.mean(pair)) if pair else float("nan")}


def main(argv: list[str] | None = None) -> int:
    """``python -m train.view_frames NAME=MODEL [NAME=MODEL ...]``."""
    from facelight_torch.light.core import load_model

    ap = argparse.ArgumentParser(prog="python -m train.view_frames", description=__doc__.splitlines()[0])
    ap.add_argument("models", nargs="+", metavar="NAME=MODEL", help="a name and a model file (.npz, .onnx or a "
                    "view set's .json)")
    a = ap.parse_args(argv)
    os.environ.setdefault("GLOG_minloglevel", "2")
    with one_line_errors("python -m train.view_frames"):
        pairs = []
        for item in a.models:
            name, sep, path = item.partition("=")
            if not sep or not name or not path:
                raise InputError(f"{item!r}: expected NAME=MODEL")
            pairs.append((name, load_model(path)))
        frames = view_frames()
        for name, model in pairs:
            r = score_views(model, frames)
            held = ("yaleB11 held out" if "yaleB11" in model.meta.get("cv_test", [])
                    else "yaleB11 seen in training")
            print(f"{name} ({held}): {len(r['rows'])} frames; angle to the label P00 {r['p00']:.2f}, P01-P04 "
                  f"{r['off_axis']:.2f}; P01-P04 to the P00 estimate of the same light {r['off_axis_vs_p00']:.2f} deg")
            for cam, A, E, to_label, to_p00 in r["rows"]:
                extra = "" if not np.isfinite(to_p00) else f", to P00 {to_p00:5.1f}"
                print(f"    {cam} A{A:+04d} E{E:+03d}: to the label {to_label:5.1f}{extra}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
