"""Finding the face's landmarks where plain FaceMesh gives up: small or distant faces, half-lit faces, several
people, and landmark sets that are not a face.

:class:`FaceFinder` proposes landmark sets in order of cost and returns the first that the caller's ``check``
accepts (the head tracker's check is the PnP residual against the template, :func:`pnp_check`):

1. FaceMesh on the frame's default :class:`~facelight_torch.face.landmarks.View` (as is, downscaled, or a grey
   canvas for tight crops), or, while a small face is followed, on an enlarged crop around it;
2. the same picture tone-mapped (gamma 0.45 and CLAHE on the grey image) when the picture is dark or, for
   stills, always (half-lit faces: the dark side gets detail back; the estimator still samples the original
   pixels, only the landmarks come from the tone-mapped copy);
3. in video, when the face was there in the previous frame: FaceMesh on a crop around the previous landmarks;
4. the full-range :class:`~facelight_torch.face.detector.FaceDetector` on the frame: FaceMesh on an enlarged
   crop (``crop_size`` px) around the box (also tone-mapped).

In video mode (``static_image_mode=False``) it follows one face: after a face is accepted its box is the
*identity*; a later landmark set or detector box more than ``same_face`` face sizes away is another person
and is not taken while the identity was seen within ``memory`` frames (at the start, of several detector boxes
the largest is taken). A face smaller than ``small_face`` px in the frame view is followed on a crop around its
last landmarks (kept still while the face stays inside, so FaceMesh's own tracking sees a steady picture),
until it grows past ``large_face`` px.

Example:
    >>> with FaceFinder(static_image_mode=False) as ff:
    ...     found = ff.find(frame_bgr)           # Found or None
    >>> found.landmarks.shape, found.source      # (468, 3) pixels of frame_bgr; "frame", "crop", "detector", ...
    ((468, 3), 'frame')
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Iterator

import numpy as np

from facelight_torch.face.landmarks import FaceLandmarker, View, check_image

__all__ = ["Found", "FaceFinder", "tone_mapped", "face_box", "RESIDUAL_MAX", "pnp_check"]

# RMS PnP reprojection error over the landmark box's larger side above which a landmark set is not taken as a
# face (calibrated on the studio clip and Yale B, see the README's tracking section)
RESIDUAL_MAX = 0.05


@dataclass
class Found:
    """An accepted landmark set: ``landmarks`` (468, 3) float32 in image pixels, ``info`` what the check
    returned (e.g. the pose), ``source`` which proposal it came from (``frame``, ``crop``, ``previous``,
    ``detector``, with
    ``+tone`` when tone-mapped)."""

    landmarks: np.ndarray
    info: Any
    source: str


def face_box(landmarks: np.ndarray) -> tuple[float, float, float]:
    """(centre x, centre y, size) of a landmark set (N, >=2): the centre and larger side of its bounding box."""
    x, y = landmarks[:, 0], landmarks[:, 1]
    x0, x1, y0, y1 = float(x.min()), float(x.max()), float(y.min()), float(y.max())
    return (x0 + x1) / 2.0, (y0 + y1) / 2.0, max(x1 - x0, y1 - y0)


def tone_mapped(rgb: np.ndarray) -> list[np.ndarray]:
    """Tone-mapped copies of an RGB uint8 picture for landmark retries: gamma 0.45 (lifts the dark side) and
    CLAHE on the grey image (local contrast on both sides of the shadow line), as RGB (H, W, 3) uint8."""
    import cv2

    lut = np.clip(np.rint(255.0 * (np.arange(256) / 255.0) ** 0.45), 0, 255).astype(np.uint8)
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    clahe = cv2.createCLAHE(clipLimit=3.0, tileGridSize=(4, 4)).apply(cv2.LUT(grey, lut))
    return [cv2.LUT(rgb, lut), cv2.cvtColor(clahe, cv2.COLOR_GRAY2RGB)]


def _frozen(picture: np.ndarray) -> np.ndarray:
    """``picture`` (a view's RGB picture this module made) made read-only, so that FaceMesh shares it instead of
    copying it (:meth:`~facelight_torch.face.landmarks.FaceLandmarker.detect`); returned."""
    picture.flags.writeable = False
    return picture


def pnp_check(template: np.ndarray, camera, indices: np.ndarray, guess=None,
              max_residual: float = RESIDUAL_MAX) -> Callable[[np.ndarray], Any]:
    """A ``check`` for :meth:`FaceFinder.find`: solve the head pose of the landmarks ``indices`` against the
    template (:func:`~facelight_torch.face.tracking.solve_pose`) and accept when the RMS reprojection error over
    the face size is at most ``max_residual``; returns ``(rotation, translation, rms_px, residual)``."""
    from facelight_torch.face.tracking import solve_pose

    obj = np.ascontiguousarray(np.asarray(template, np.float64)[indices])

    def check(pts: np.ndarray):
        lm = pts[indices, :2]
        R, t, err = solve_pose(lm, obj, camera, guess=guess)
        rel = err / max(face_box(lm)[2], 1.0)
        return (R, t, err, rel) if rel <= max_residual else None

    return check


class FaceFinder:
    """Landmarks of one face through stills or a video (see the module doc).

    Args:
        static_image_mode: True for unrelated stills (every proposal is tried), False for a video (FaceMesh
            tracks, the finder follows one face).
        detector: use the full-range detector when FaceMesh finds nothing acceptable.
        tone_map: retry on tone-mapped copies (stills: always; video: when the picture is dark,
            mean below ``dark_mean``).
        crop_size: side in pixels of the enlarged crops FaceMesh sees around a small face.
        small_face, large_face: face size (px in the frame view) below which a face is followed on a crop, and
            above which it goes back to the frame view.
        same_face: a face more than this many face sizes from the followed one is another person.
        memory: frames the followed face's identity is kept after it is lost.
        landmarker: an existing :class:`FaceLandmarker` for the frame view (its mode must match).
    """

    def __init__(self, static_image_mode: bool = True, detector: bool = True, tone_map: bool = True,
                 crop_size: int = 320, small_face: float = 90.0, large_face: float = 130.0, same_face: float = 0.75,
                 memory: int = 30, min_detection_confidence: float = 0.2, min_tracking_confidence: float = 0.01,
                 landmarker: FaceLandmarker | None = None, dark_mean: float = 60.0) -> None:
        self.static = bool(static_image_mode)
        kw = dict(static_image_mode=self.static, min_detection_confidence=min_detection_confidence,
                  min_tracking_confidence=min_tracking_confidence)
        self._own_frame = landmarker is None
        self.frame_mesh = landmarker or FaceLandmarker(**kw)
        self._crop_kw = kw
        self._crop_mesh: FaceLandmarker | None = None
        self._use_detector = bool(detector)
        self._detector = None
        self.tone_map = bool(tone_map)
        self.crop_size = int(crop_size)
        self.small_face, self.large_face = float(small_face), float(large_face)
        self.same_face, self.memory = float(same_face), int(memory)
        self.dark_mean = float(dark_mean)
        self.reset()

    # -- state ----------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the followed face."""
        self.identity: tuple[float, float, float] | None = None
        self._missed = 0
        self._crop: View | None = None

    def close(self) -> None:
        if self._own_frame:
            self.frame_mesh.close()
        if self._crop_mesh is not None:
            self._crop_mesh.close()
        if self._detector is not None:
            self._detector.close()

    def __enter__(self) -> "FaceFinder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def crop_mesh(self) -> FaceLandmarker:
        if self._crop_mesh is None:
            self._crop_mesh = FaceLandmarker(**self._crop_kw)
        return self._crop_mesh

    @property
    def detector(self):
        if self._detector is None:
            from facelight_torch.face.detector import FaceDetector

            self._detector = FaceDetector()
        return self._detector

    # -- proposals ------------------------------------------------------------------------------------------
    def _same(self, box: tuple[float, float, float]) -> bool:
        """Is ``box`` (cx, cy, size) the followed face (or is there none to keep)?"""
        if self.static or self.identity is None:
            return True
        cx, cy, s = self.identity
        return bool(np.hypot(box[0] - cx, box[1] - cy) <= self.same_face * max(s, box[2])
                    and 0.5 <= box[2] / max(s, 1e-6) <= 2.0)

    def _tone(self, picture: np.ndarray) -> list[np.ndarray]:
        if not self.tone_map:
            return []
        if not self.static and float(picture[::8, ::8].mean()) >= self.dark_mean:
            return []
        return tone_mapped(picture)

    def _crop_around(self, cx: float, cy: float, size: float, factor: float) -> View:
        return View.crop(cx, cy, max(factor * size, 16.0), self.crop_size)

    def _proposals(self, image: np.ndarray) -> Iterator[tuple[str, np.ndarray, View | None]]:
        """(source, landmarks, the crop view they came from or None for the frame view), cheapest first."""
        fv = self.frame_mesh.view_for(image)
        if self._crop is not None and not self.static:
            v, mesh, name = self._crop, self.crop_mesh, "crop"
        else:
            v, mesh, name = fv, self.frame_mesh, "frame"
        pic = _frozen(v.render(image))
        pts = mesh.detect(image, v, pic)
        here = v if name == "crop" else None
        if pts is not None and self._same(face_box(pts)):
            yield name, pts, here
        for tm in self._tone(pic):
            pts = mesh.detect(image, v, _frozen(tm))
            if pts is not None and self._same(face_box(pts)):
                yield name + "+tone", pts, here
        if not self.static and self._crop is None and self.identity is not None and self._missed == 0:
            # lost just now: a crop around the previous frame's landmarks (FaceMesh's own detector sees the
            # face larger there)
            cv = self._crop_around(*self.identity, 2.0)
            cpic = _frozen(cv.render(image))
            for p, suffix in [(cpic, "")] + [(t, "+tone") for t in self._tone(cpic)]:
                pts = self.crop_mesh.detect(image, cv, _frozen(p))
                if pts is not None and self._same(face_box(pts)):
                    yield "previous" + suffix, pts, cv
        if not self._use_detector:
            return
        boxes = self.detector.detect(image)
        tone = ""
        if len(boxes) == 0 and self.tone_map:
            det_view = View.for_image(image.shape[0], image.shape[1], canvas_max_side=0,
                                      max_side=self.detector.max_side)
            for tm in tone_mapped(det_view.render(image)):
                boxes = self.detector.detect(image, picture=tm)
                if len(boxes):
                    tone = "+tone"
                    break
        for b in boxes:
            box = (float(b[0] + b[2] / 2), float(b[1] + b[3] / 2), float(max(b[2], b[3])))
            # the detector's box is the inner face; the landmark box (forehead to chin) is ~1.3x larger
            if not self._same((box[0], box[1], 1.3 * box[2])):
                continue
            cv = self._crop_around(box[0], box[1], box[2], 2.6)
            cpic = _frozen(cv.render(image))
            cm = self.crop_mesh
            for p, suffix in [(cpic, tone)] + [(t, "+tone") for t in (tone_mapped(cpic) if self.tone_map else [])]:
                pts = cm.detect(image, cv, _frozen(p))
                if pts is not None and self._same(face_box(pts)):
                    yield "detector" + suffix, pts, cv
            if self.static or self.identity is not None:
                break  # stills: the largest face; video: the nearest acceptable box is the followed one

    # -- the call -------------------------------------------------------------------------------------------
    def find(self, image: np.ndarray, check: Callable[[np.ndarray], Any] | None = None,
             pool: bool | None = None) -> Found | None:
        """Landmarks of the (followed) face in ``image`` (uint8 (H, W) grey or (H, W, 3) BGR), or ``None``; the
        :class:`Found` landmarks are (468, 3) float32 pixels.

        ``check(landmarks) -> info or None`` rejects a proposal (None) or accepts it (anything else, returned
        as ``Found.info``); without it every proposal is accepted. In video the first accepted proposal is
        taken. With ``pool`` (default: True for stills) every proposal is tried and, of three or more accepted
        ones, the *medoid* is returned: the set closest (mean absolute pixel distance) to the per-landmark median
        of the accepted sets (on half-lit faces the plain and the tone-mapped detections err in different
        directions; the medoid is the one that agrees with the others).
        """
        check_image(image)
        if self.static:
            self.reset()
        pool = self.static if pool is None else bool(pool)
        found, crop, accepted = None, None, []
        for source, pts, view in self._proposals(image):
            info = check(pts) if check is not None else True
            if info is None:
                continue
            if not pool:
                found, crop = Found(pts, info, source), view
                break
            accepted.append((Found(pts, info, source), view))
        if accepted:
            found, crop = accepted[0]
            if len(accepted) >= 3:
                med = np.median([f.landmarks[:, :2] for f, _ in accepted], axis=0)
                found, crop = min(accepted, key=lambda fv: float(np.abs(fv[0].landmarks[:, :2] - med).mean()))
        if found is None:
            self._missed += 1
            if self._missed > self.memory:
                self.reset()
            return None
        self._crop = None if self.static else crop
        self._accept(image, found.landmarks)
        return found

    def _accept(self, image: np.ndarray, pts: np.ndarray) -> None:
        self._missed = 0
        box = face_box(pts)
        self.identity = box
        if self.static:
            return
        fv = self.frame_mesh.view_for(image)
        in_view = box[2] * fv.sx
        if self._crop is None and in_view >= self.small_face:
            return
        if self._crop is not None and in_view > self.large_face:
            self._crop = None  # big enough again: back to the frame view
            return
        c = self._crop
        if c is not None:
            side = self.crop_size / c.sx
            ccx, ccy = c.x0 + side / 2, c.y0 + side / 2
            if (np.hypot(box[0] - ccx, box[1] - ccy) <= 0.12 * side and 0.38 <= box[2] / side <= 0.62):
                return  # the face is still well inside: keep the crop still
        self._crop = self._crop_around(box[0], box[1], box[2], 2.0)
