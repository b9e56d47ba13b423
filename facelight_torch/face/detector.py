"""Face boxes: MediaPipe's full-range face detector (legacy ``solutions.face_detection``, ``model_selection=1``,
the model bundled in the wheel). It finds small and distant faces (down to ~20 px across) that FaceMesh's own
short-range detector misses; :class:`~facelight_torch.face.finder.FaceFinder` then runs FaceMesh on an enlarged
crop around the box.

Example:
    >>> with FaceDetector() as det:
    ...     boxes = det.detect(frame_bgr)      # (N, 5) float32: x, y, w, h (pixels), score; largest first
"""
from __future__ import annotations

import os

import numpy as np

from facelight_torch.face.landmarks import View, check_image

__all__ = ["FaceDetector"]


class FaceDetector:
    """Full-range face detector returning pixel boxes.

    Args:
        min_detection_confidence: score threshold (0.3 keeps small and side-lit faces; FaceMesh checks them).
        max_side: larger images are downscaled to this longer side first (the model sees 192 x 192 anyway).
    """

    def __init__(self, min_detection_confidence: float = 0.3, max_side: int = 640) -> None:
        os.environ.setdefault("GLOG_minloglevel", "2")
        from facelight_torch.face.landmarks import QuietStart, mediapipe_solution, quiet_native_logs

        with quiet_native_logs():
            self._det = mediapipe_solution("face_detection").FaceDetection(
                model_selection=1, min_detection_confidence=min_detection_confidence)
            self._det._graph.wait_until_idle()  # its calculators open (and log) on the graph's threads
        self._calls = QuietStart()  # the graph's first frame logs from C++
        self.max_side = int(max_side)

    def close(self) -> None:
        if self._det is not None:
            self._det.close()
            self._det = None

    def __enter__(self) -> "FaceDetector":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def detect(self, image: np.ndarray, picture: np.ndarray | None = None) -> np.ndarray:
        """Face boxes in ``image`` (uint8 grey or BGR), (N, 5) float32 ``x, y, w, h, score`` in pixel-edge
        coordinates of ``image``, sorted by area, largest first; (0, 5) when there is none.

        ``picture``: the RGB picture of the image's default frame view if the caller has it (e.g. tone-mapped).
        """
        if self._det is None:
            raise RuntimeError("FaceDetector is closed")
        check_image(image)
        h, w = image.shape[:2]
        v = View.for_image(h, w, canvas_max_side=0, max_side=self.max_side)
        rgb = v.render(image) if picture is None else picture
        res = self._calls(self._det.process, rgb)
        if not res.detections:
            return np.zeros((0, 5), np.float32)
        out = []
        for d in res.detections:
            b = d.location_data.relative_bounding_box
            out.append((v.x0 + b.xmin * v.width / v.sx, v.y0 + b.ymin * v.height / v.sy,
                        b.width * v.width / v.sx, b.height * v.height / v.sy, d.score[0] if d.score else 0.0))
        a = np.asarray(out, np.float32)
        ok = np.all(np.isfinite(a), axis=1) & (a[:, 2] > 1) & (a[:, 3] > 1)
        a = a[ok]
        return a[np.argsort(-(a[:, 2] * a[:, 3]), kind="stable")]
