"""The head frame: the one frame in which the face's radiance transfer T, the tracked head pose and the
head-frame light are defined, and its calibration against real frontal faces.

Two frames are attached to the head (see CONVENTIONS.md, "Axes and frames"):

* the **SFM frame**: the Surrey Face Model's own (mm; x = the face's left, y = up, z = out of the face). The
  mean face, the FaceMesh template file, the assets, the head proxy and their PRT are built in it.
* the **head frame**: the SFM frame turned about its x axis by :data:`FRONTAL_PITCH_DEG`, so that a real face
  looking straight into the camera ("frontal") has head pose ``R = I``. Points map as
  ``X_head = HEAD_FROM_SFM @ X_sfm``; a head pose ``R_head`` (head -> camera) and the SFM pose of the same
  placement are ``R_sfm = R_head @ HEAD_FROM_SFM``.

Why a calibration: FaceMesh landmarks of real frontal faces fitted to the tracker's template (MediaPipe's
canonical face placed on the SFM mean, :mod:`facelight_torch.face.tracking`) read a pitch of about -6 deg. Only a
pitch can come from the (left-right symmetric) template, so only the pitch is calibrated; the yaw and roll of a
real subject are the subject's own. The one frame serves real faces and renders of SFM faces alike: with the
former SFM-mean template real faces read -15.4 deg and SFM renders their true pose, so a single frame was 15 deg
off on one of them; with the canonical face the gap is about 6 deg (README, "Light in the right frame").

The value is measured by ``python -m facelight_torch.face.head_frame`` on the six P00 (frontal camera) frames of
``$FACELIGHT_SHARED/data/yaleB-poses`` (640 x 480, the tracker's default focal ``max(W, H)``): the mean SFM-frame
pitch. The same command reports P00 and the P0k vs P00 rotations in the head frame.

Example:
    >>> import numpy as np
    >>> R_sfm = sfm_pose(np.eye(3))                 # a frontal head: the SFM mask is pitched
    >>> bool(np.allclose(head_pose(R_sfm), np.eye(3)))
    True
"""
from __future__ import annotations

import math
import os
from functools import lru_cache

import numpy as np

from facelight_torch.errors import InputError

__all__ = ["FRONTAL_PITCH_DEG", "HEAD_FROM_SFM", "head_from_sfm", "head_pose", "sfm_pose", "head_points", "sh_sfm_from_head",
           "measure_yale_poses"]

# Mean SFM-frame pitch (deg) of real frontal faces against the tracker's template (the canonical face placed on the
# SFM mean, face/tracking.py): yaleB11 P00, 6 frames (see the module doc); re-measure with
# `python -m facelight_torch.face.head_frame`. (With the SFM-mean template it was -15.4.)
FRONTAL_PITCH_DEG = -6.3


def _pitch(deg: float) -> np.ndarray:
    p = math.radians(deg)
    return np.array([[1.0, 0.0, 0.0], [0.0, math.cos(p), -math.sin(p)], [0.0, math.sin(p), math.cos(p)]])


HEAD_FROM_SFM = _pitch(FRONTAL_PITCH_DEG)
HEAD_FROM_SFM.setflags(write=False)

def head_from_sfm() -> np.ndarray:
    """(3, 3) rotation ``X_head = M @ X_sfm`` (read-only): the one head frame, for real faces and renders of SFM
    faces alike (the tracker's template, the compositor's assets and light turn all come from it).

    Example:
        >>> bool(np.allclose(head_from_sfm() @ head_from_sfm().T, np.eye(3)))
        True
    """
    return HEAD_FROM_SFM


def _check_rotation(R: np.ndarray, name: str) -> np.ndarray:
    R = np.asarray(R, np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise InputError(f"{name} must be a finite (3, 3) rotation, got shape {R.shape}")
    return R


def head_pose(rotation_sfm: np.ndarray) -> np.ndarray:
    """SFM-frame pose (3, 3) head -> camera -> head-frame pose ``R_sfm @ HEAD_FROM_SFM^T`` (3, 3);
    :class:`~facelight_torch.errors.InputError` unless a finite (3, 3).

    Example:
        >>> bool(np.allclose(head_pose(HEAD_FROM_SFM), np.eye(3)))       # the SFM mask pitched as a frontal head
        True
        >>> head_pose(np.eye(4))
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: rotation_sfm must be a finite (3, 3) rotation, got shape (4, 4)
    """
    return _check_rotation(rotation_sfm, "rotation_sfm") @ HEAD_FROM_SFM.T


def sfm_pose(rotation_head: np.ndarray) -> np.ndarray:
    """Head-frame pose (3, 3) -> the SFM-frame pose of the same placement ``R_head @ HEAD_FROM_SFM`` (3, 3).

    Example:
        >>> R = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])     # yaw 90 deg
        >>> bool(np.allclose(head_pose(sfm_pose(R)), R))
        True
    """
    return _check_rotation(rotation_head, "rotation_head") @ HEAD_FROM_SFM


def head_points(points_sfm: np.ndarray) -> np.ndarray:
    """SFM-frame points (N, 3) -> head-frame points (N, 3) float64 (InputError for another shape).

    Example:
        >>> p = head_points(np.array([[0.0, 0.0, 100.0]]))           # 100 mm out of the SFM face
        >>> bool(np.allclose(p, HEAD_FROM_SFM @ [0.0, 0.0, 100.0])), round(float(np.linalg.norm(p)), 6)
        (True, 100.0)
    """
    p = np.asarray(points_sfm, np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"points must be (N, 3), got {p.shape}")
    return p @ HEAD_FROM_SFM.T


@lru_cache(maxsize=8)
def _sfm_from_head_matrix(k: int) -> np.ndarray:
    from facelight_torch.light.sh_numpy import rotate_sh_np

    # E_sfm(w) = E_head(HEAD_FROM_SFM w): rotate by HEAD_FROM_SFM^T; linear, so rotate the identity once
    M = rotate_sh_np(np.eye(k), HEAD_FROM_SFM.T).T
    M.setflags(write=False)
    return M


def sh_sfm_from_head(sh_head: np.ndarray) -> np.ndarray:
    """Head-frame light (..., K) -> the same light in the SFM frame (..., K) float64 (a fixed K x K matrix).

    Example:
        >>> from facelight_torch.light.sh import sh_basis_np
        >>> e = sh_basis_np(np.array([[0.0, 0.0, 1.0]]), 2)[0]      # a light along head +z
        >>> d = sh_sfm_from_head(e)[[3, 1, 2]]                       # its direction in the SFM frame
        >>> bool(np.allclose(d / np.linalg.norm(d), HEAD_FROM_SFM.T @ [0, 0, 1]))
        True
    """
    s = np.asarray(sh_head, np.float64)
    if s.ndim < 1 or s.shape[-1] not in (1, 4, 9, 16, 25, 36):
        raise InputError(f"light must be (..., K) with K = (L + 1)^2, got shape {s.shape}")
    return s @ _sfm_from_head_matrix(s.shape[-1]).T


def measure_yale_poses(folder: "str | os.PathLike | None" = None, verbose: bool = True) -> dict:
    """Track the real frames of ``yaleB-poses`` (static image mode, default focal) and report, in the head frame,
    the pose of every P00 frame and the rotation P0k vs P00 under the same light; also the SFM-frame P00 pitch
    from which :data:`FRONTAL_PITCH_DEG` is taken. Returns a dict of the figures. (A measurement on
    ``/work/shared`` data with the face landmarker: ``python -m facelight_torch.face.head_frame``; no example.)"""
    import cv2

    from facelight_torch.config import shared_dir
    from facelight_torch.face.landmarks import FaceLandmarker
    from facelight_torch.camera import rotation_angle_deg
    from facelight_torch.face.tracking import PNP_LANDMARKS, Camera, euler_angles, load_template, solve_pose

    from pathlib import Path

    root = Path(folder) if folder is not None else shared_dir() / "data" / "yaleB-poses"
    files = sorted(root.glob("*_P0*.pgm"))
    if not files:
        raise InputError(f"{root}: no yaleB-poses frames (*_P0k*.pgm)")
    tpl = load_template().astype(np.float64)[PNP_LANDMARKS]
    poses: dict[tuple[str, str], np.ndarray] = {}
    lm = FaceLandmarker(static_image_mode=True)
    try:
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            if img is None:
                raise InputError(f"{f}: cannot read the image")
            pts = lm.detect(img)
            if pts is None:
                if verbose:
                    print(f"{f.name}: no face")
                continue
            R, _, _ = solve_pose(pts[PNP_LANDMARKS, :2], tpl, Camera.for_frame(img.shape[1], img.shape[0]))
            stem = f.stem.split("_")[1]  # P00A+000E+00
            poses[stem[:3], stem[3:]] = R
    finally:
        lm.close()
    p00 = {k[1]: R for k, R in poses.items() if k[0] == "P00"}
    sfm_pitch = float(np.mean([euler_angles(R)[1] for R in p00.values()]))
    head00 = np.array([euler_angles(head_pose(R)) for R in p00.values()])
    rel = {}
    for (pose, light), R in sorted(poses.items()):
        if pose == "P00" or light not in p00:
            continue
        d = head_pose(R) @ head_pose(p00[light]).T
        ang = rotation_angle_deg(d)
        rel[f"{pose} {light}"] = dict(angle_deg=ang, euler_deg=euler_angles(d).tolist())
    out = dict(sfm_p00_pitch_deg=sfm_pitch, head_p00_euler_deg=head00.tolist(),
               head_p00_mean_deg=head00.mean(0).tolist(), relative=rel)
    if verbose:
        print(f"P00 frames: {len(p00)}; mean SFM-frame pitch {sfm_pitch:+.1f} deg (FRONTAL_PITCH_DEG = "
              f"{FRONTAL_PITCH_DEG:+.1f})")
        for light, e in zip(p00, head00):
            print(f"  P00 {light}: head-frame yaw {e[0]:+.1f} pitch {e[1]:+.1f} roll {e[2]:+.1f} deg")
        for k, v in rel.items():
            e = v["euler_deg"]
            print(f"  {k} vs P00: {v['angle_deg']:.1f} deg (yaw {e[0]:+.1f} pitch {e[1]:+.1f} roll {e[2]:+.1f})")
    return out


if __name__ == "__main__":  # pragma: no cover
    import argparse
    import os

    argparse.ArgumentParser(prog="python -m facelight_torch.face.head_frame",
                            description="Calibrate the head frame on the real yaleB-poses frames: print the "
                            "head-frame pose of every P00 frame, P0k vs P00 and the SFM-frame P00 pitch "
                            "(FRONTAL_PITCH_DEG).").parse_args()
    os.environ.setdefault("GLOG_minloglevel", "2")
    measure_yale_poses()
