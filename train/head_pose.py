"""Head poses of training faces, to put each training image's known light into the head frame
(:mod:`facelight_torch.face.head_frame`) before T is fitted.

Cropped Yale B: every subject sat still in front of the frontal (P00) camera, so one pose per subject is
tracked, from the subject's landmarks (median over its images when ``data.landmarks: subject``) and the
head-frame template (:func:`facelight_torch.face.tracking.solve_pose`, focal 1000 px as for the crops in
``tracking._measure_yale``). The crops (168 x 192, pasted into FaceMesh's canvas) read a pitch about 10 deg
away from the full 640 x 480 frames of the same photographs (``yaleB-poses``, which define frontal), so the
absolute crop pose is not used: each subject's rotation is taken relative to the mean rotation of all subjects
(``R_i = R_crop_i @ mean(R_crop)^T``): the average Yale head is frontal, and each subject keeps its own turn.

Example:
    >>> lm = np.stack([landmarks, landmarks])                     # (N, 468, 2): two images of one subject
    >>> R, stats = yale_head_rotations(lm, np.array(["s1", "s1"]))  # (N, 3, 3) head -> camera per image
    >>> R.shape, bool(np.allclose(R[0], np.eye(3), atol=1e-6))     # relative to the subject mean: identity
    ((2, 3, 3), True)
"""
from __future__ import annotations

import numpy as np

from facelight_torch.errors import InputError

__all__ = ["yale_head_rotations", "mean_rotation"]

CROP_FOCAL = 1000.0


def mean_rotation(Rs: np.ndarray) -> np.ndarray:
    """Chordal mean (3, 3) of rotations (M, 3, 3): the rotation nearest to their arithmetic mean.

    Example:
        >>> from facelight_torch.camera import rotation_from_euler
        >>> mean_rotation(np.stack([rotation_from_euler(10.0, 0.0), rotation_from_euler(-10.0, 0.0)])).round(6)
        array([[1., 0., 0.],
               [0., 1., 0.],
               [0., 0., 1.]])
    """
    Rs = np.asarray(Rs, np.float64)
    if Rs.ndim != 3 or Rs.shape[1:] != (3, 3) or len(Rs) == 0:
        raise InputError(f"rotations must be (M, 3, 3) with M >= 1, got {Rs.shape}")
    U, _, Vt = np.linalg.svd(Rs.mean(0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def yale_head_rotations(landmarks: np.ndarray, person: np.ndarray, image_size: tuple[int, int] = (168, 192)
                        ) -> tuple[np.ndarray, dict]:
    """Per-image head rotations (N, 3, 3) relative to the mean subject pose, and a stats dict (deg).

    Args:
        landmarks: (N, 468, >= 2) pixel landmarks (NaN where none were found).
        person: (N,) subject label of each image.
        image_size: (W, H) of the crops.
    """
    from facelight_torch.face.head_frame import head_points
    from facelight_torch.face.tracking import PNP_LANDMARKS, Camera, euler_angles, load_template, solve_pose

    lm = np.asarray(landmarks, np.float64)
    if lm.ndim != 3 or lm.shape[1] != 468 or lm.shape[0] != len(person):
        raise InputError(f"landmarks must be (N, 468, >= 2) with N = {len(person)}, got {lm.shape}")
    tpl = head_points(load_template())[PNP_LANDMARKS]
    cam = Camera.for_frame(image_size[0], image_size[1], CROP_FOCAL)
    subjects = list(dict.fromkeys(person.tolist()))
    R_sub: dict = {}
    for s in subjects:
        idx = np.nonzero(person == s)[0]
        pts = np.nanmedian(lm[idx][:, PNP_LANDMARKS, :2], axis=0)
        if not np.all(np.isfinite(pts)):
            continue  # no landmarks: frontal
        R, _, _ = solve_pose(pts, tpl, cam)
        R_sub[s] = R
    if not R_sub:
        raise InputError("no subject has landmarks: cannot track the Yale B head poses")
    M = mean_rotation(np.stack(list(R_sub.values())))
    rel = {s: R @ M.T for s, R in R_sub.items()}
    out = np.stack([rel.get(s, np.eye(3)) for s in person.tolist()])
    e = np.array([euler_angles(R) for R in rel.values()])
    stats = {"subjects": len(rel), "mean_crop_pose_deg": euler_angles(M).tolist(),
             "relative_std_deg": e.std(0).tolist(), "relative_max_abs_deg": np.abs(e).max(0).tolist()}
    return out, stats
