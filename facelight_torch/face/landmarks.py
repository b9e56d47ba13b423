"""Face landmarks: MediaPipe FaceMesh (legacy ``solutions.face_mesh``, models bundled in the wheel).

468 landmarks per face, returned in pixel coordinates of the input image. FaceMesh dislikes tight crops, so a
small image (such as a 168x192 Yale B crop) is embedded in a larger mid-grey canvas before detection and the
landmarks are mapped back. Thresholds default to values that keep the face under harsh side light
(``min_detection_confidence=0.2``, ``min_tracking_confidence=0.01``).

Example:
    >>> lm = FaceLandmarker()
    >>> pts = lm.detect(grey_uint8_image)      # (468, 3) float32 (x px, y px, z px-scale) or None
    >>> pts.shape, pts.dtype
    ((468, 3), dtype('float32'))
    >>> lm.close()
"""
from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

__all__ = ["FaceLandmarker", "NUM_LANDMARKS", "FACE_OVAL", "to_bgr"]

NUM_LANDMARKS = 468
#: FaceMesh's face-oval landmarks (mediapipe ``FACEMESH_FACE_OVAL``), on the silhouette of the face
FACE_OVAL = (10, 21, 54, 58, 67, 93, 103, 109, 127, 132, 136, 148, 149, 150, 152, 162, 172, 176, 234, 251, 284,
             288, 297, 323, 332, 338, 356, 361, 365, 377, 378, 379, 389, 397, 400, 454)


def to_bgr(image: np.ndarray) -> np.ndarray:
    """A uint8 image as (H, W, 3) BGR: grey (H, W) or (H, W, 1) is replicated, BGRA drops alpha."""
    if not isinstance(image, np.ndarray):
        raise TypeError(f"image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise TypeError(f"image must be uint8, got {image.dtype}")
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim == 3 and image.shape[2] == 1:
        return np.repeat(image, 3, axis=2)
    if image.ndim == 3 and image.shape[2] == 3:
        return image
    if image.ndim == 3 and image.shape[2] == 4:
        return np.ascontiguousarray(image[:, :, :3])
    raise ValueError(f"image must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {image.shape}")


@dataclass
class _Canvas:
    scale: float
    ox: int
    oy: int


class FaceLandmarker:
    """MediaPipe FaceMesh wrapper that returns pixel landmarks or ``None`` when no face is found.

    Args:
        static_image_mode: True for unrelated stills, False to track through a video.
        min_detection_confidence: face detector threshold (0.2 keeps side-lit faces).
        min_tracking_confidence: landmark tracking threshold in video mode.
        min_canvas: images whose shorter side is below this are embedded in a canvas of this size
            (FaceMesh needs context around the face).
    """

    def __init__(
        self,
        static_image_mode: bool = True,
        min_detection_confidence: float = 0.2,
        min_tracking_confidence: float = 0.01,
        min_canvas: int = 480,
    ) -> None:
        os.environ.setdefault("GLOG_minloglevel", "2")
        os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
        import mediapipe as mp  # imported lazily: it is slow to import

        self._mesh = mp.solutions.face_mesh.FaceMesh(
            static_image_mode=static_image_mode,
            max_num_faces=1,
            refine_landmarks=False,
            min_detection_confidence=min_detection_confidence,
            min_tracking_confidence=min_tracking_confidence,
        )
        self.min_canvas = int(min_canvas)

    def close(self) -> None:
        """Release MediaPipe's graph."""
        if self._mesh is not None:
            self._mesh.close()
            self._mesh = None

    def __enter__(self) -> "FaceLandmarker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _embed(self, bgr: np.ndarray) -> tuple[np.ndarray, _Canvas]:
        h, w = bgr.shape[:2]
        if min(h, w) >= self.min_canvas:
            return bgr, _Canvas(1.0, 0, 0)
        # upscale small crops a little (FaceMesh's detector wants faces of 100+ px) and pad with grey
        scale = 1.5 if max(h, w) <= 320 else 1.0
        import cv2

        img = cv2.resize(bgr, (int(round(w * scale)), int(round(h * scale))), interpolation=cv2.INTER_LINEAR)
        hh, ww = img.shape[:2]
        ch, cw = max(self.min_canvas, hh + 2 * (hh // 2)), max(int(self.min_canvas * 4 / 3), ww + 2 * (ww // 2))
        canvas = np.full((ch, cw, 3), 128, np.uint8)
        oy, ox = (ch - hh) // 2, (cw - ww) // 2
        canvas[oy:oy + hh, ox:ox + ww] = img
        return canvas, _Canvas(scale, ox, oy)

    def detect(self, image: np.ndarray) -> np.ndarray | None:
        """Landmarks of the most prominent face.

        Args:
            image: uint8 (H, W) grey or (H, W, 3) BGR.

        Returns:
            (468, 3) float32: x, y in pixels of ``image`` and z (relative depth, same scale as x, towards the
            camera negative as in MediaPipe), or ``None`` when no face is found.
        """
        if self._mesh is None:
            raise RuntimeError("FaceLandmarker is closed")
        bgr = to_bgr(image)
        if bgr.shape[0] < 16 or bgr.shape[1] < 16:
            raise ValueError(f"image too small for face detection: {bgr.shape[:2]}")
        canvas, c = self._embed(bgr)
        rgb = np.ascontiguousarray(canvas[:, :, ::-1])
        res = self._mesh.process(rgb)
        if not res.multi_face_landmarks:
            return None
        lm = res.multi_face_landmarks[0].landmark
        H, W = canvas.shape[:2]
        pts = np.array([(p.x * W, p.y * H, p.z * W) for p in lm], dtype=np.float32)
        pts[:, 0] = (pts[:, 0] - c.ox) / c.scale
        pts[:, 1] = (pts[:, 1] - c.oy) / c.scale
        pts[:, 2] = pts[:, 2] / c.scale
        if not np.all(np.isfinite(pts)):
            return None
        return pts
