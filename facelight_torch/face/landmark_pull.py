"""The light's pull on detected landmarks, and its removal given an estimated light.

FaceMesh places its landmarks a little differently under different lights (the shading of a side light pulls the
contours and the nose toward it): on Cropped Yale B each image's own landmarks sit a median 0.027 eye distances
from its subject's median over the 64 lights, and the sampled positions move with them across steep shading. Part
of that displacement is systematic: the same light pulls every face's landmarks about the same way. A
:class:`LandmarkPull` holds, per training light direction, the median displacement of the landmarks from the
subject's median landmarks, in the eye frame of the median landmarks (origin between the eyes, unit = eye
distance, ``face.positions.canonicalise``'s frame); :meth:`LandmarkPull.remove` subtracts the displacement of the
training direction nearest a given (estimated) light from a face's landmarks.

Used in two passes (``train.pipeline.cross_validate``'s ``per_image_pull``): estimate the light from the image's
own landmarks, remove that light's pull, sample and estimate again. Numpy only; not in the run-time path
(``facelight run``) yet.

Example:
    >>> from facelight_torch.face.positions import LEFT_EYE, RIGHT_EYE
    >>> lm = np.zeros((3, 468, 2)); lm[:, list(LEFT_EYE)] = [10.0, 0.0]                 # eye centres 10 px apart
    >>> img = lm.copy(); img[:, 1, 0] += 1.0                                            # landmark 1: +0.1 eye distances
    >>> pull = LandmarkPull.fit(img, lm, np.array([[0.0, 0.0, 1.0]] * 3), np.array(["front"] * 3))
    >>> pull.offsets.shape, float(pull.offsets[0, 1, 0])
    ((1, 468, 2), 0.1)
    >>> float(pull.remove(img[0], np.array([0.1, 0.0, 1.0]))[1, 0])                     # back where it was
    0.0
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facelight_torch.errors import FacelightError

__all__ = ["LandmarkPull"]


@dataclass
class LandmarkPull:
    """Per light direction, the landmarks' median displacement from the subject's median landmarks.

    Attributes:
        directions: (M, 3) unit light directions (the mean of each training light's labels, head frame).
        offsets: (M, 468, 2) median displacement (u, v) in eye-frame units (eye distances; v down the face).
    """

    directions: np.ndarray
    offsets: np.ndarray

    @classmethod
    def fit(cls, image_landmarks: np.ndarray, pooled_landmarks: np.ndarray, directions: np.ndarray,
            keys: np.ndarray, min_images: int = 3) -> "LandmarkPull":
        """Fit from training faces.

        Args:
            image_landmarks: (N, 468, >=2) each image's own landmarks (NaN rows: none found).
            pooled_landmarks: (N, 468, >=2) the image's subject's median landmarks.
            directions: (N, 3) unit true light directions (head frame).
            keys: (N,) the light each image was taken under (e.g. ``"+010_-20"``): the offsets are per key.
            min_images: keys seen in fewer images are left out.
        """
        from facelight_torch.face.positions import _eye_frame

        P = np.asarray(pooled_landmarks, np.float64)[..., :2]
        D = np.asarray(image_landmarks, np.float64)[..., :2]
        if P.shape != D.shape or P.ndim != 3 or P.shape[1] != 468:
            raise FacelightError(f"landmark pull: image {D.shape} and pooled {P.shape} landmarks must be (N, 468, 2)")
        _, ex, ey = _eye_frame(P)
        n2 = (ex ** 2).sum(-1)[:, None]
        d = D - P
        u, v = (d * ex[:, None]).sum(-1) / n2, (d * ey[:, None]).sum(-1) / n2
        good = np.isfinite(u).all(1) & np.isfinite(v).all(1)
        keys = np.asarray(keys)
        dirs, offs = [], []
        for k in np.unique(keys[good]):
            sel = good & (keys == k)
            if sel.sum() < min_images:
                continue
            m = np.asarray(directions, np.float64)[sel].mean(0)
            dirs.append(m / np.linalg.norm(m))
            offs.append(np.stack([np.median(u[sel], 0), np.median(v[sel], 0)], -1))
        if not dirs:
            raise FacelightError(f"landmark pull: no light with >= {min_images} faces with landmarks")
        return cls(np.stack(dirs), np.stack(offs))

    def remove(self, landmarks: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Landmarks (468, >=2) px minus the pull of the training light nearest ``direction`` (3,) (a copy; the
        eye frame is the landmarks' own)."""
        from facelight_torch.face.positions import _eye_frame

        lm = np.array(landmarks, np.float64, copy=True)
        if lm.ndim != 2 or lm.shape[0] != 468 or lm.shape[1] < 2:
            raise FacelightError(f"landmark pull: landmarks must be (468, >=2), got {lm.shape}")
        k = int(np.argmax(self.directions @ np.asarray(direction, np.float64)))
        _, ex, ey = _eye_frame(lm[:, :2])
        off = self.offsets[k]
        lm[:, :2] -= off[:, :1] * ex[None] + off[:, 1:2] * ey[None]
        return lm
