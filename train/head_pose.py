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

import numpy as np  # noqa: F401  (the doctest's namespace)

from facelight_torch.yale import YALE_FOCAL_PX as CROP_FOCAL
from facelight_torch.yale import mean_rotation, yale_head_rotations

__all__ = ["yale_head_rotations", "mean_rotation", "CROP_FOCAL"]
