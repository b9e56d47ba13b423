"""The light facts, written once: luma weights, SH band constants, dominant direction and intensity, angles,
the per-frame :class:`Estimate`, its status codes, and :func:`load_model` for ``.npz`` and ``.onnx`` models.

numpy only (no torch, no numba): every other module, torch-free inference included, imports these instead of
restating them. The conventions they implement are in CONVENTIONS.md (SH order, camera frame, luminance).

Example:
    >>> import numpy as np
    >>> e = np.zeros(9); e[0], e[3] = Y00, 2.0 * C1        # ambient 1 plus a delta light of 2 from +x
    >>> dominant_direction(e), float(dominant_intensity(e))
    (array([1., 0., 0.]), 2.0)
    >>> float(angle_deg(np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])))
    90.0
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from facelight_torch.errors import InputError

__all__ = ["LUMA", "LUMA_BGR", "Y00", "C1", "luminance", "dominant_direction", "dominant_intensity", "angle_deg",
           "UNIFORM_SH0", "Estimate", "STATUS_OK", "STATUS_TOO_FEW", "STATUS_TOO_DARK", "STATUS_NUMERICAL", "STATUS",
           "NO_FACE", "status_reason", "LightModel", "load_model", "ambient_share", "DIRECTIONLESS_SHARE",
           "with_directionless_prior", "default_model_path", "FORMAT_VERSION"]

#: the model file format (``.npz`` and the ONNX metadata's ``format_version``; :mod:`facelight_torch.light.model`)
FORMAT_VERSION = 1

#: Rec. 709 luma weights of linear R, G, B (the luminance every module uses), shape (3,)
LUMA = np.array([0.2126, 0.7152, 0.0722])
#: the same weights for B, G, R channel order (OpenCV images), shape (3,)
LUMA_BGR = np.ascontiguousarray(LUMA[::-1])
#: band-0 SH constant ``Y00 = 1 / (2 sqrt(pi))``
Y00 = 0.5 / math.sqrt(math.pi)
#: band-1 SH constant ``c = sqrt(3 / (4 pi))``: ``Y1-1 = c y``, ``Y10 = c z``, ``Y11 = c x``
C1 = math.sqrt(3.0 / (4.0 * math.pi))
#: ``sqrt(4 pi) = 1 / Y00``: the band-0 coefficient of a uniform radiance of 1
UNIFORM_SH0 = math.sqrt(4.0 * math.pi)

#: status codes of one frame's estimate (compiled and exported paths return them; 0 = usable)
STATUS_OK, STATUS_TOO_FEW, STATUS_TOO_DARK, STATUS_NUMERICAL = 0, 1, 2, 3
#: the reason string of each status code
STATUS = {STATUS_OK: "", STATUS_TOO_FEW: "too few valid positions", STATUS_TOO_DARK: "face too dark",
          STATUS_NUMERICAL: "numerical failure"}
#: the reason of an estimate for a frame without landmarks
NO_FACE = "no face"


def status_reason(status: int) -> str:
    """The reason string of a status code (``"failure"`` for an unknown one).

    Example:
        >>> status_reason(STATUS_TOO_DARK)
        'face too dark'
    """
    return STATUS.get(int(status), "failure")


def luminance(sh: np.ndarray) -> np.ndarray:
    """Luminance of lights: (..., 3, K) RGB rows -> (..., K) by :data:`LUMA`; (..., 1, K) -> (..., K); (K,) as is.

    Example:
        >>> luminance(np.ones((3, 4)))
        array([1., 1., 1., 1.])
    """
    x = np.asarray(sh, np.float64)
    if x.ndim == 2 and x.shape[0] == 3:
        return LUMA @ x
    if x.ndim >= 2 and x.shape[-2] == 3:
        return np.einsum("c,...ck->...k", LUMA, x)
    if x.ndim >= 2 and x.shape[-2] == 1:
        return x[..., 0, :]
    return x


def dominant_direction(sh: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """Dominant ("optimal linear") light direction ``normalise(E_11, E_1-1, E_10)`` of (..., K) -> (..., 3).

    Zeros where band 1 is (near) zero or not finite. RGB lights: take :func:`luminance` first.

    Example:
        >>> dominant_direction(np.array([0.3, 0.0, 0.0, -2.0]))
        array([-1.,  0.,  0.])
    """
    x = np.asarray(sh, np.float64)
    if x.shape[-1] < 4:
        raise InputError(f"need at least 4 SH coefficients for a direction, got {x.shape[-1]}")
    v = np.stack([x[..., 3], x[..., 1], x[..., 2]], axis=-1)
    n = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(n) & (n > eps)
    return np.where(ok, v / np.where(ok, n, 1.0), 0.0)


def dominant_intensity(sh: np.ndarray) -> np.ndarray:
    """Intensity of the directional light with the same band-1 energy: ``|E_1| / c``, (..., K) -> (...,).

    ``s * Y(d)`` (a delta light of intensity s) gives s.

    Example:
        >>> float(dominant_intensity(np.array([0.3, 0.0, 2.0 * C1, 0.0])))     # band 1 = 2 Y_1(+z)
        2.0
    """
    x = np.asarray(sh, np.float64)
    if x.shape[-1] < 4:
        raise InputError(f"need at least 4 SH coefficients, got {x.shape[-1]}")
    return np.sqrt(np.sum(x[..., 1:4] ** 2, axis=-1)) / C1


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles in degrees between unit vectors, (..., 3) and (..., 3) broadcast -> (...,).

    Example:
        >>> angle_deg(np.array([1.0, 0.0, 0.0]), np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]))
        array([90.,  0.])
    """
    d = np.clip(np.sum(np.asarray(a) * np.asarray(b), axis=-1), -1.0, 1.0)
    return np.degrees(np.arccos(d))


#: an estimate whose :func:`ambient_share` is at least this has no dominant direction worth reporting: the light on
#: the sampled positions is nearly all ambient (on Yale B: faces lit from behind or straight above, whose flash
#: reaches only the silhouette; the room light decides the fitted direction, 7 of the 9 such images are > 75 deg off)
DIRECTIONLESS_SHARE = 0.7


def ambient_share(ambient: float, intensity: float) -> float:
    """How much of a light's band 0 is not its dominant directional part: ``1 - Y00 s / E_0`` for band 0 ``E_0``
    (:attr:`Estimate.ambient`) and dominant intensity ``s`` (:attr:`Estimate.intensity`, ``|E_1| / C1``).

    0 for a delta light alone (``E_0 = Y00 s``), 1 for a uniform light; scale-free, the same for every solver.

    Example:
        >>> round(ambient_share(Y00 * 2.0, 2.0), 12), ambient_share(1.0, 0.0)
        (0.0, 1.0)
    """
    if not ambient > 0:
        return 0.0 if intensity > 0 else 1.0
    s = 1.0 - Y00 * intensity / ambient  # clipped to [0, 1] (NaN stays NaN); the per-frame path calls this
    return 0.0 if s < 0.0 else 1.0 if s > 1.0 else float(s)


@dataclass
class Estimate:
    """One frame's light.

    Attributes:
        sh: (C, K) light in the **head frame** (:mod:`facelight_torch.face.head_frame`: T is defined there), rows
            R, G, B (C = 3) or grey (C = 1); ``T @ sh[c]`` reproduces channel c's intensities. The caller turns
            it into the camera frame with the tracked head pose R: ``rotate_sh(sh, R)`` (``sh.rotate_sh_np`` on
            the per-frame path, as ``facelight run`` does); the estimator (and its ONNX graph) never sees R.
        direction: (3,) unit dominant light direction (head frame); zeros when unusable.
        intensity: strength of the dominant directional part (same units as ``sh``).
        ambient: the ambient (band 0) part, luminance.
        confidence: 0 (no information) .. 1.
        usable: False when the face was too dark, too saturated or had too few valid positions.
        reason: why it is unusable ("" otherwise; one of :data:`STATUS` or :data:`NO_FACE`).
        model: the light model that produced the estimate.
        rms: residual RMS in median-normalised units.
        weights: (J,) final per-position weights (0 = rejected or missing).
        single: the single light's estimate of the same frame when ``auto`` replaced it by its broad light
            (``model`` is then the broad model's name), else None: the video loop's
            :class:`~facelight_torch.light.temporal.BroadGate` falls back to it until the broad light has persisted.

    Example:
        >>> Estimate.unusable(3, 9, NO_FACE).sh.shape
        (3, 9)
    """

    sh: np.ndarray
    direction: np.ndarray
    intensity: float
    ambient: float
    confidence: float
    usable: bool
    reason: str = ""
    model: str = ""
    rms: float = float("nan")
    weights: np.ndarray | None = field(default=None, repr=False)
    single: "Estimate | None" = field(default=None, repr=False)

    @property
    def ambient_share(self) -> float:
        """:func:`ambient_share` of this estimate (1 when unusable)."""
        return ambient_share(self.ambient, self.intensity) if self.usable else 1.0

    @property
    def has_direction(self) -> bool:
        """Usable and not nearly all ambient (:data:`DIRECTIONLESS_SHARE`): ``direction`` means something."""
        return self.usable and self.ambient_share < DIRECTIONLESS_SHARE

    @staticmethod
    def unusable(C: int, K: int, reason: str) -> "Estimate":
        """The estimate of a frame that could not be estimated: zero (C, K) light, zero direction, confidence 0."""
        return Estimate(np.zeros((C, K)), np.zeros(3), 0.0, 0.0, 0.0, False, reason, "", float("nan"), None)


def with_directionless_prior(est: Estimate, prior: "np.ndarray | list[float] | None") -> Estimate:
    """The estimate with ``direction`` replaced by ``prior`` (3,) (head frame) when it has no direction of its own.

    An estimate whose light is nearly all ambient (``ambient_share >= DIRECTIONLESS_SHARE``) says that the light
    does not reach the sampled positions; its fitted "direction" is then the room light's or noise (on Yale B:
    faces lit from behind or straight above, 84-157 deg off). The direction a model was trained to report for
    such faces is the mean true direction of its training images that were nearly all ambient
    (``EstimatorSettings.directionless_direction``, set by ``train.fit.directionless_direction``). Only
    ``direction`` changes: ``sh`` (what lights the object), ``ambient_share`` and ``has_direction`` (False) stay.
    ``prior`` None, or an unusable / directional estimate: returned as it is.

    Example:
        >>> e = Estimate(np.array([[1.0, 0.0, 0.0, 0.1 * C1]]), np.array([1.0, 0.0, 0.0]), 0.1, 1.0, 0.5, True)
        >>> e.has_direction, with_directionless_prior(e, [0.0, 0.6, -0.8]).direction
        (False, array([ 0. ,  0.6, -0.8]))
    """
    if prior is None or not est.usable or est.ambient_share < DIRECTIONLESS_SHARE:
        return est
    p = np.asarray(prior, np.float64)
    est.direction = p / np.linalg.norm(p)
    return est


class LightModel(Protocol):
    """What every loaded model offers (:class:`~facelight_torch.light.model.FaceLightModel` for ``.npz``,
    :class:`export.runtime.OnnxLightModel` for ``.onnx``).

    Example (``frame`` a uint8 BGR (H, W, 3) video frame, ``landmarks`` its (468, 2) FaceMesh landmarks):
        >>> m = load_model()                                  # the bundled default .npz
        >>> m.points(landmarks).shape == (m.num_points, 2)
        True
        >>> e = m.estimate_image(frame, landmarks)
        >>> e.usable, e.sh.shape == (3, (m.degree + 1) ** 2), m.estimate_image(frame, None).reason
        (True, True, 'no face')
    """

    meta: dict[str, Any]

    @property
    def num_points(self) -> int:
        """J, the number of sample positions."""

    @property
    def degree(self) -> int:
        """L, the SH degree of the light (K = (L + 1) ** 2 coefficients)."""

    def points(self, landmarks: np.ndarray) -> np.ndarray:
        """(468, >=2) pixel landmarks -> (J, 2) pixel sample points."""

    def estimate_image(self, image: np.ndarray, landmarks: np.ndarray | None) -> Estimate:
        """uint8 (H, W) grey or (H, W, 3) BGR image and its (468, >=2) landmarks (None: no face) -> Estimate
        (with the model's landmark pull, ``use_pull``: two passes, see ``face/landmark_pull.py``)."""

    def one_pass(self) -> "LightModel":
        """The same model without the landmark pull's second pass."""


def model_gamma(model: Any) -> float:
    """The camera gamma a loaded model expects (1 = linear): its ``gamma``, else its metadata's.

    Example:
        >>> model_gamma(load_model())
        1.0
    """
    g = getattr(model, "gamma", None)
    if g is None:
        g = getattr(model, "meta", {}).get("gamma", 1.0)
    return float(g)


def default_model_path() -> Path:
    """The bundled default model (``models/default.npz`` in the repository, or inside the package); here, not in
    :mod:`facelight_torch.light.model` (which re-exports it), so that ``facelight run`` with the ONNX default
    does not import the numpy estimator to find it.

    Example:
        >>> default_model_path().name
        'default.npz'
    """
    from facelight_torch.paths import DATA_DIR, MODELS_DIR

    for p in (MODELS_DIR / "default.npz", DATA_DIR / "default.npz"):
        if p.is_file():
            return p
    return MODELS_DIR / "default.npz"


def load_model(path: str | Path | None = None) -> LightModel:
    """A model from ``.npz`` (numpy estimator), ``.onnx`` (onnxruntime) or ``.json`` (a view set of two of them,
    :class:`~facelight_torch.light.view_set.ViewSetModel`); None = the bundled default ``.npz``.

    Raises :class:`~facelight_torch.errors.ModelFileError` naming the file when it is missing, corrupted or
    mismatched.

    Example:
        >>> type(load_model()).__name__, type(load_model(default_model_path().with_suffix(".onnx"))).__name__
        ('FaceLightModel', 'OnnxLightModel')
        >>> load_model("/no/such/model.npz")
        Traceback (most recent call last):
        ...
        facelight_torch.errors.ModelFileError: /no/such/model.npz: model file not found
    """
    p = Path(path) if path is not None else default_model_path()
    if p.suffix == ".json":
        from facelight_torch.light.view_set import ViewSetModel

        return ViewSetModel.load(p)
    if p.suffix == ".onnx":
        from export.runtime import OnnxLightModel

        return OnnxLightModel.load(p)
    from facelight_torch.light.model import FaceLightModel

    return FaceLightModel.load(p)
