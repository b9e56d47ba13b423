"""A trained facelight model: sample positions, RTF matrix, estimator settings and metadata; file I/O.

File format (``.npz``, written atomically): arrays ``T`` (J, K) float32, the positions' arrays (see
:meth:`SamplePositions.to_arrays`), optionally ``position_weights`` (J,) and the landmark pull
(``pull_coefficients``, ``pull_limit``: :class:`~facelight_torch.face.landmark_pull.LandmarkPull`; absent = no pull,
as in files written before it) and ``meta`` (a JSON string: format version, facelight version, J, L,
solver settings, training data, camera gamma, sampling footprint). Loading checks every part and raises
:class:`~facelight_torch.errors.ModelFileError` naming the file when it is unreadable, corrupted or
inconsistent. ONNX models (``.onnx``) are loaded by :mod:`export` (same interface).

Example:
    >>> m = FaceLightModel.load(default_model_path())
    >>> r = m.estimate_image(grey_or_bgr_uint8, landmarks)      # an Estimate
    >>> r.sh.shape, r.direction.shape
    ((3, 25), (3,))
"""
from __future__ import annotations

import io
import json
import threading
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from facelight_torch import __version__
from facelight_torch.atomic import atomic_path
from facelight_torch.errors import ModelFileError, read_bytes
from facelight_torch.light.core import (FORMAT_VERSION, LUMA_BGR, NO_FACE, Estimate,  # noqa: F401 - re-exported
                                        default_model_path)
from facelight_torch.light.estimator import EstimatorSettings, LightEstimator
from facelight_torch.face.landmark_pull import LandmarkPull, estimate_without_pull
from facelight_torch.face.positions import SamplePositions
from facelight_torch.face.sampling import (DEFAULT_FOOTPRINT, footprint_radius, point_spread, sample_footprint,
                                           sample_image)
from facelight_torch.light.sh_numpy import degree_of

_NDARRAY = np.ndarray
_UINT8 = np.dtype(np.uint8)
_BOOL = np.dtype(np.bool_)

__all__ = ["FaceLightModel", "FORMAT_VERSION", "default_model_path", "image_to_float", "sample_images"]


def image_to_float(image: np.ndarray, gamma: float = 1.0) -> np.ndarray:
    """uint8 (H, W) grey or (H, W, 3) BGR -> float32 in [0, 1], linearised by ``gamma`` (1 = linear camera).

    Example:
        >>> image_to_float(np.array([[0, 51, 255]], np.uint8), 2.0)       # (51 / 255) ** 2 = 0.04
        array([[0.        , 0.04000001, 1.        ]], dtype=float32)
    """
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise TypeError(f"image must be a uint8 numpy array, got {getattr(image, 'dtype', type(image).__name__)}")
    if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3)):
        raise ValueError(f"image must be (H, W) or (H, W, 3), got {image.shape}")
    f = image.astype(np.float32) * (1.0 / 255.0)
    if image.ndim == 3 and image.shape[2] == 1:
        f = f[:, :, 0]
    if gamma != 1.0:
        f = f ** gamma
    return f


def _eye_per_spread(positions: SamplePositions) -> float:
    """Eye distance / RMS spread of the positions (their eye-frame layout ``eye_uv`` is in eye distances)."""
    return 1.0 / max(point_spread(positions.eye_uv), 1e-6)


def sample_images(images, landmarks: np.ndarray, positions: SamplePositions, footprint: float = DEFAULT_FOOTPRINT,
                  gamma: float | np.ndarray = 1.0, masks=None) -> np.ndarray:
    """Linear luminance at ``positions`` of every image of a set (training and evaluation data).

    Args:
        images: N uint8 images, each (H, W) grey or (H, W, 3) BGR (sizes may differ).
        landmarks: (N, 468, >=2) pixel landmarks per image; a face with any non-finite landmark is skipped.
        positions: the sample positions (J of them).
        footprint: sampling radius in eye distances (:func:`~facelight_torch.face.sampling.footprint_radius`).
        gamma: one camera gamma for all images, or one per image (N,) (renders: each image's own response).
        masks: optional N visible-face masks, each (H, W) (renders: 0 on background and occluders); a position
            whose footprint is not wholly on the mask is NaN (missing).

    Returns:
        (N, J) float32 luminance in [0, 1] (``LUMA_BGR`` of the linearised BGR); NaN rows where the landmarks
        are missing, NaN entries where a tap falls outside the image.
    """
    N = len(images)
    gammas = np.broadcast_to(np.asarray(gamma, np.float64), (N,))
    out = np.full((N, len(positions)), np.nan, np.float32)
    eye_per_spread = _eye_per_spread(positions)
    chunk = 256  # sample positions of a few images at a time: (N, J, 2) float64 at once grows with the data set
    for i in range(N):
        if i % chunk == 0:
            pts_all = positions.points(np.nan_to_num(landmarks[i:i + chunk, :, :2], nan=-1e6))
        lm = landmarks[i]
        if not np.isfinite(lm[:, :2]).all():
            continue
        pts = pts_all[i % chunk]
        radius = footprint_radius(pts, footprint, eye_per_spread)
        img = image_to_float(images[i], float(gammas[i]))
        if img.ndim == 3:
            img = img @ LUMA_BGR.astype(np.float32)
        out[i] = sample_footprint(img, pts, radius)
        if masks is not None:
            vis = sample_footprint(np.asarray(masks[i], np.float32), pts, radius)
            out[i][~(vis > 0.999)] = np.nan
    return out


@dataclass
class FaceLightModel:
    """Positions + RTFs + estimator settings (+ metadata).

    Attributes:
        positions: the J sample positions.
        T: (J, K) float64 radiance transfer functions (K = (L + 1)^2).
        settings: the estimator's settings.
        gamma: camera gamma (1 = linear).
        footprint: sampling footprint radius in eye distances.
        meta: free-form metadata (training recipe, figures).
        position_weights: optional (J,) inverse noise variance per position (training residuals).
        eye_per_spread: eye distance / RMS spread of the positions (0: computed from the positions).
        pull: optional :class:`~facelight_torch.face.landmark_pull.LandmarkPull`, the light's pull on per-image
            landmarks, removed in a second pass by :meth:`estimate_image` (``settings.landmark_pull``).
    """

    positions: SamplePositions
    T: np.ndarray  # (J, K)
    settings: EstimatorSettings = field(default_factory=EstimatorSettings)
    gamma: float = 1.0
    footprint: float = DEFAULT_FOOTPRINT  # sampling footprint radius in eye distances
    meta: dict[str, Any] = field(default_factory=dict)
    position_weights: np.ndarray | None = None  # (J,) inverse noise variance per position (training residuals)
    eye_per_spread: float = 0.0  # eye distance / RMS spread of the positions (0: computed from the positions)
    pull: LandmarkPull | None = None  # the light's pull on per-image landmarks (None: no second pass)

    def __post_init__(self) -> None:
        self.T = np.asarray(self.T, np.float64)
        if self.position_weights is not None:
            self.position_weights = np.asarray(self.position_weights, np.float64)
            if self.position_weights.shape != (self.T.shape[0],):
                raise ValueError(f"position_weights {self.position_weights.shape} do not match J={self.T.shape[0]}")
        if self.T.ndim != 2 or self.T.shape[0] != len(self.positions):
            raise ValueError(f"T {self.T.shape} does not match {len(self.positions)} positions")
        degree_of(self.T.shape[1])
        self._estimator: LightEstimator | None = None
        self._fused = None  # the compiled per-frame path's constants and buffers (made on first use)
        # the per-frame short cut (:meth:`estimate_image`): the FusedSingle of the last frame that took the one-pass
        # fused path; any attribute assignment clears it (__setattr__), so its checks need not be repeated
        self._fast = None
        self._fused_lock = threading.Lock()
        if not self.eye_per_spread > 0:
            self.eye_per_spread = _eye_per_spread(self.positions)
        if self.pull is not None and not isinstance(self.pull, LandmarkPull):
            raise TypeError(f"pull must be a LandmarkPull or None, got {type(self.pull).__name__}")

    def __setattr__(self, name: str, value) -> None:
        object.__setattr__(self, name, value)
        if name != "_fast":  # (settings, gamma, positions, pull, the estimator ...: the short cut's checks redone)
            object.__setattr__(self, "_fast", None)

    def __getstate__(self) -> dict:  # a pickled model (worker processes) leaves its per-process buffers and lock
        d = dict(self.__dict__)
        d["_fused"], d["_fused_lock"], d["_fast"] = None, None, None
        return d

    def __setstate__(self, d: dict) -> None:
        self.__dict__.update(d)
        self._fused_lock = threading.Lock()

    @property
    def num_points(self) -> int:
        return int(self.T.shape[0])

    @property
    def degree(self) -> int:
        return degree_of(self.T.shape[1])

    @property
    def estimator(self) -> LightEstimator:
        e = self._estimator  # (identity first: comparing the 33 settings fields costs 2 us a frame)
        if e is None or (e.settings is not self.settings and e.settings != self.settings):
            self._estimator = LightEstimator(self.T, self.settings, self.position_weights)
        return self._estimator

    def with_settings(self, **kw) -> "FaceLightModel":
        s = EstimatorSettings(**{**asdict(self.settings), **kw})
        s.validate()
        return FaceLightModel(self.positions, self.T, s, self.gamma, self.footprint, dict(self.meta),
                              self.position_weights, self.eye_per_spread, self.pull)

    @property
    def use_pull(self) -> bool:
        """Whether :meth:`estimate_image` removes the landmark pull (the model has one and
        ``settings.landmark_pull`` is on)."""
        return self.pull is not None and self.settings.landmark_pull

    def one_pass(self) -> "FaceLightModel":
        """This model with one-pass :meth:`estimate_image` (``landmark_pull`` off; the pull is kept)."""
        return self.with_settings(landmark_pull=False) if self.settings.landmark_pull else self

    def with_pull(self, pull: LandmarkPull | None) -> "FaceLightModel":
        """The same model with landmark pull ``pull`` (None: without one)."""
        return FaceLightModel(self.positions, self.T, self.settings, self.gamma, self.footprint, dict(self.meta),
                              self.position_weights, self.eye_per_spread, pull)

    # ---------------------------------------------------------------- per frame
    def points(self, landmarks: np.ndarray) -> np.ndarray:
        """Pixel positions (J, 2) of the samples for one face's landmarks (468, >=2)."""
        return self.positions.points(landmarks)

    def sample(self, image_f: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
        """Intensities (J,) or (J, 3) from a float image (see :func:`image_to_float`) and landmarks."""
        pts = self.points(landmarks)
        return sample_footprint(image_f, pts, footprint_radius(pts, self.footprint, self.eye_per_spread))

    def estimate_image(self, image: np.ndarray, landmarks: np.ndarray | None,
                       visible: np.ndarray | None = None) -> Estimate:
        """Light from one uint8 image (grey or BGR) and its face landmarks (None = no face -> unusable), in the
        head frame; ``visible`` (J,) bool drops the other positions (e.g.
        :class:`facelight_torch.face.visibility.PositionVisibility`).

        ``landmarks`` are taken as this image's own detection: when the model has a landmark pull and
        ``settings.landmark_pull`` is on, a usable estimate with a direction is followed by a second pass on the
        landmarks minus that light's pull (:meth:`LandmarkPull.remove`), whose estimate is returned (the first one
        when the second is unusable). Landmarks that are not the image's own (e.g. a subject's median over many
        lights) should be estimated with ``with_settings(landmark_pull=False)``.

        A BGR frame with the default solver (``single``, not robust, not polish), landmark positions and a linear camera
        (gamma 1) runs as one compiled call (:class:`facelight_torch.light.kernels.FusedSingle`: sampling and
        solve, no per-call allocation but the returned arrays); anything else samples, then solves."""
        f = self._fast  # (set by the full path below for a frame it ran as one fused pass, cleared by assignments)
        if (f is not None and type(image) is _NDARRAY and type(landmarks) is _NDARRAY
                and image.dtype is _UINT8 and image.shape == f.image_shape and landmarks.shape == f.lm_shape
                and landmarks.dtype is f.lm_dtype and image.flags.c_contiguous
                and (visible is None or (type(visible) is _NDARRAY and visible.dtype is _BOOL
                                         and visible.shape == f.weights.shape))):
            # the same model state and frame layout as that frame's: the checks below would take the same path
            with self._fused_lock:
                return f.run_estimate(image, landmarks, visible)
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
            raise TypeError(f"image must be a uint8 numpy array, got {getattr(image, 'dtype', type(image).__name__)}")
        return estimate_without_pull(self._estimate_once, self.pull if self.use_pull else None, image, landmarks,
                                     visible)

    def _estimate_once(self, image: np.ndarray, landmarks: np.ndarray | None,
                       visible: np.ndarray | None) -> Estimate:
        """One pass of :meth:`estimate_image` (no landmark pull)."""
        est = self.estimator
        fused = self._fused_for(est, image, landmarks)
        if fused is not None:
            keep = None
            if visible is not None:
                keep = np.asarray(visible, np.bool_)
                if keep.shape != (self.num_points,):
                    raise ValueError(f"visible must be ({self.num_points},) bool, got {keep.shape}")
            s = est.settings
            with self._fused_lock:  # the buffers are shared and the compiled call releases the GIL
                if s.solver == "auto":  # the broad rule's step, on the fused call's samples
                    e = fused.estimate(fused.run(image, landmarks, keep))
                    return est.auto_from_single(_fused_samples(fused), e)
                # with the directionless prior applied (as with_directionless_prior)
                e = fused.estimate(fused.run(image, landmarks, keep), s.directionless_direction)
            if fused.frame_key is not None and not self.use_pull:  # the short cut of estimate_image from now on
                self._fast = fused
            return e
        C = 1 if image.ndim == 2 or image.shape[-1] == 1 else 3
        if landmarks is None or not np.isfinite(np.asarray(landmarks)[:, :2]).all():
            return Estimate.unusable(C, self.T.shape[1], NO_FACE)
        v = self._sample_fast(image, landmarks)
        if v.ndim == 2:
            v = v[:, ::-1]  # BGR -> RGB rows
        if visible is not None:
            keep = np.asarray(visible, bool)
            if keep.shape != (self.num_points,):
                raise ValueError(f"visible must be ({self.num_points},) bool, got {keep.shape}")
            v = np.array(v, np.float32)
            v[~keep] = np.nan  # missing
        return est.estimate(v)

    def _fused_for(self, est: LightEstimator, image: np.ndarray, landmarks):
        """The compiled one-call path for this frame, or None when it does not apply (see :meth:`estimate_image`)."""
        s = est.settings
        if not ((s.solver == "single" and not s.robust and not s.polish and est.use_kernel or est.compiled_auto)
                and self.gamma == 1.0 and self.positions.frame == "landmarks"):
            return None
        f = self._fused
        # the frame's shapes and dtypes as the last accepted frame's: only the layout is left to test (the full
        # test below costs about 1 us a frame)
        key = (image.shape, landmarks.shape, landmarks.dtype) if isinstance(landmarks, np.ndarray) else None
        if key is not None and f is not None and f.est is est and key == f.frame_key and image.flags.c_contiguous:
            return f
        if not (image.ndim == 3 and image.shape[2] == 3
                and image.shape[0] >= 2 and image.shape[1] >= 2 and image.flags.c_contiguous and image.size < 2**31
                and isinstance(landmarks, np.ndarray) and landmarks.dtype in (np.float32, np.float64)
                and landmarks.ndim == 2 and landmarks.shape[0] == 468 and landmarks.shape[1] >= 2):
            return None
        if f is None or f.est is not est:
            from facelight_torch.light.kernels import FusedSingle

            f = self._fused = FusedSingle(est, self.positions.triangles, self.positions.barycentric,
                                          self.footprint * self.eye_per_spread)
        f.frame_key = key
        f.image_shape, f.lm_shape, f.lm_dtype = key
        return f

    def _sample_fast(self, image: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
        """Points, footprint radius and samples in one compiled call (same values as :meth:`sample`)."""
        from facelight_torch.light.kernels import sample_landmarks
        from facelight_torch.face.sampling import _lut

        if image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] not in (1, 3)):
            raise ValueError(f"image must be (H, W) or (H, W, 3), got {image.shape}")
        if self.positions.frame != "landmarks":  # the eye-frame baseline: points by the generic path
            pts = self.points(landmarks)
            return sample_image(image, pts, footprint_radius(pts, self.footprint, self.eye_per_spread), self.gamma)
        img3 = image[:, :, None] if image.ndim == 2 else image
        C = img3.shape[2]
        out = np.empty((self.num_points, C), np.float32)
        pts = np.empty((self.num_points, 2))
        lm = np.asarray(landmarks)
        if lm.dtype not in (np.float32, np.float64):
            lm = lm.astype(np.float64)
        sample_landmarks(img3, _lut(float(self.gamma)), lm, self.positions.triangles, self.positions.barycentric,
                         self.footprint * self.eye_per_spread, out, pts)
        return out[:, 0] if C == 1 else out

    # ---------------------------------------------------------------- file I/O
    def save(self, path: str | Path) -> Path:
        """Write the model atomically (an earlier file at ``path`` survives a failure)."""
        meta = {
            "format_version": FORMAT_VERSION,
            "facelight_version": __version__,
            "num_points": self.num_points,
            "sh_degree": self.degree,
            "settings": asdict(self.settings),
            "gamma": self.gamma,
            "footprint": self.footprint,
            "eye_per_spread": self.eye_per_spread,
            **{k: v for k, v in self.meta.items() if k not in ("format_version", "facelight_version")},
        }
        arrays = {"T": self.T.astype(np.float32), **self.positions.to_arrays(),
                  **({"position_weights": self.position_weights.astype(np.float32)}
                     if self.position_weights is not None else {}),
                  **(self.pull.to_arrays() if self.pull is not None else {}),
                  "meta": np.array(json.dumps(meta, allow_nan=False))}
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays)
        return Path(path)

    @staticmethod
    def load(path: str | Path) -> "FaceLightModel":
        """Read a model file; raises :class:`ModelFileError` naming the file on any problem."""
        p = Path(path)
        if p.suffix == ".onnx":
            raise ModelFileError(f"{p}: ONNX models are loaded with export.OnnxLightModel")
        data = read_bytes(p, "model file", ModelFileError)
        try:
            with np.load(io.BytesIO(data), allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as e:
            raise ModelFileError(f"{p}: not a facelight model file (corrupted or truncated: {e})") from None
        need = ("T", "pos_triangles", "pos_barycentric", "pos_eye_uv", "pos_frame", "meta")
        missing = [k for k in need if k not in arrays]
        if missing:
            raise ModelFileError(f"{p}: not a facelight model file (missing {', '.join(missing)})")
        try:
            meta = json.loads(str(arrays["meta"]))
        except json.JSONDecodeError as e:
            raise ModelFileError(f"{p}: corrupted metadata ({e})") from None
        if meta.get("format_version") != FORMAT_VERSION:
            raise ModelFileError(
                f"{p}: model format version {meta.get('format_version')!r}, this facelight ({__version__}) reads "
                f"version {FORMAT_VERSION}; re-train or re-export the model"
            )
        T = arrays["T"]
        try:
            positions = SamplePositions.from_arrays(arrays)
        except (ValueError, KeyError) as e:
            raise ModelFileError(f"{p}: inconsistent sample positions ({e})") from None
        if T.ndim != 2 or T.shape[0] != len(positions) or T.shape[0] != meta.get("num_points"):
            raise ModelFileError(
                f"{p}: mismatched model: T is {T.shape}, {len(positions)} positions, metadata says "
                f"num_points={meta.get('num_points')}"
            )
        try:
            L = degree_of(T.shape[1])
        except ValueError as e:
            raise ModelFileError(f"{p}: {e}") from None
        if L != meta.get("sh_degree"):
            raise ModelFileError(f"{p}: T has degree {L}, metadata says {meta.get('sh_degree')}")
        if not np.isfinite(T).all():
            raise ModelFileError(f"{p}: T contains NaN or infinity")
        try:
            settings = EstimatorSettings(**meta["settings"])
            settings.validate()
        except (TypeError, ValueError, KeyError) as e:
            raise ModelFileError(f"{p}: bad estimator settings ({e})") from None
        extra = {k: v for k, v in meta.items()
                 if k not in ("settings", "gamma", "footprint", "num_points", "sh_degree", "eye_per_spread")}
        pw = arrays.get("position_weights")
        if pw is not None and (pw.shape != (T.shape[0],) or not np.isfinite(pw).all() or (pw < 0).any()):
            raise ModelFileError(f"{p}: position_weights {pw.shape} do not match J={T.shape[0]} or are invalid")
        pull = LandmarkPull.from_arrays(arrays, str(p))  # None in files without one (older files)
        return FaceLightModel(positions, T, settings, float(meta.get("gamma", 1.0)),
                              float(meta.get("footprint", DEFAULT_FOOTPRINT)), extra, pw,
                              float(meta.get("eye_per_spread", 0.0)), pull)


def _fused_samples(fused) -> np.ndarray:
    """The (J, 3) RGB samples of the last :meth:`~facelight_torch.light.kernels.FusedSingle.run` (a copy of its
    work buffer's (3, J) rows, NaN where missing)."""
    from facelight_torch.light.kernels import _wI

    o = int(fused.dims[_wI])
    return np.ascontiguousarray(fused.wf[o:o + 3 * fused.J].reshape(3, fused.J).T)
