"""Lights in the head frame: RTFs that do not depend on how the head is turned.

Sample positions follow the face (they are registered by its landmarks), so a position's transfer is a
function of the light *relative to the head*. A model fitted with camera-frame lights folds every training
person's head pose into its RTFs; on Yale B the persons' head pitch (sd about 6 deg by PnP) correlates 0.88 with
their elevation error. With ``fit.light_frame: head`` the training lights are turned into each face's head frame
(``d_head = R^T d_cam``, R the head -> camera rotation from its landmarks by PnP against the FaceMesh template),
and at run time the estimate is turned back (``E_cam = rotate(E_head, R)``).

The pose is found the same way in training and at run time (:func:`head_rotation`: SQPnP on the FaceMesh
template, face-oval landmarks left out, a long focal length of ``FOCAL_PER_SIZE`` x the image size, as the
crops' focal is unknown; the rotation barely depends on it: 300 vs 1000 px on Yale B crops changes the CV mean
by 0.04 deg).

Example:
    >>> import numpy as np
    >>> from facelight_torch.light.sh import sh_basis_np
    >>> R = np.array([[0., 0., 1.], [0., 1., 0.], [-1., 0., 0.]])      # +z -> +x
    >>> e = sh_basis_np(np.array([[0., 0., 1.]]), 2)                  # (1, 9) light from +z
    >>> np.round(rotate_sh_np(e, R)[0, [3, 1, 2]], 6) / 0.488603         # band 1 = (x, y, z) part
    array([ 1.,  0., -0.])
"""
from __future__ import annotations

import numpy as np

from facelight_torch.errors import InputError

__all__ = ["head_rotation", "rotate_sh_np", "to_camera_frame", "LIGHT_FRAMES", "FOCAL_PER_SIZE"]

LIGHT_FRAMES = ("camera", "head")
FOCAL_PER_SIZE = 3.0  # focal length of the pose camera in units of max(W, H)


def head_rotation(landmarks: np.ndarray, width: int, height: int) -> np.ndarray:
    """Head -> camera rotation (3, 3) of a face from its FaceMesh landmarks (468, >= 2) in a W x H image.

    Raises :class:`~facelight_torch.errors.InputError` for landmarks of the wrong shape or non-finite ones.
    """
    from facelight_torch.face.tracking import PNP_LANDMARKS, Camera, load_template, solve_pose

    lm = np.asarray(landmarks, np.float64)
    if lm.ndim != 2 or lm.shape[0] != 468 or lm.shape[1] < 2:
        raise InputError(f"landmarks must be (468, >=2), got {lm.shape}")
    pts = lm[PNP_LANDMARKS, :2]
    if not np.isfinite(pts).all():
        raise InputError("landmarks must be finite to find the head pose")
    cam = Camera.for_frame(int(width), int(height), focal=FOCAL_PER_SIZE * max(int(width), int(height)))
    R, _, _ = solve_pose(pts, load_template()[PNP_LANDMARKS], cam)
    return R


def rotate_sh_np(sh: np.ndarray, R: np.ndarray) -> np.ndarray:
    """numpy :func:`facelight_torch.light.sh.rotate_sh` for one rotation: (C, K) coefficients of the light turned
    by R (``E'(w) = E(R^T w)``), band by band from the same fixed samples."""
    from facelight_torch.light.sh import _rotation_samples, degree_of, sh_basis_np

    sh = np.asarray(sh, np.float64)
    R = np.asarray(R, np.float64)
    if R.shape != (3, 3):
        raise InputError(f"R must be (3, 3), got {R.shape}")
    L = degree_of(sh.shape[-1])
    w, pinvs = _rotation_samples(L)
    Yr = sh_basis_np(w @ R, L)  # rows Y(R^T w)
    out = np.empty_like(sh)
    for l in range(L + 1):
        sl = slice(l * l, (l + 1) ** 2)
        out[..., sl] = sh[..., sl] @ (pinvs[l] @ Yr[:, sl]).T
    return out


def to_camera_frame(est, R: np.ndarray):
    """An :class:`~facelight_torch.light.estimator.Estimate` in the head frame turned into the camera frame (new
    object; ``sh`` and ``direction`` rotated, everything else kept). Unusable estimates are returned as they are."""
    from dataclasses import replace

    if not est.usable:
        return est
    return replace(est, sh=rotate_sh_np(est.sh, R), direction=np.asarray(R, np.float64) @ est.direction)
