"""The light's pull on detected landmarks as a function of the light direction, and its removal for an estimated light.

FaceMesh places its landmarks a little differently under different lights (the shading of a side light pulls the
contours and the nose toward it): on Cropped Yale B each image's own landmarks sit a median 0.027 eye distances
from its subject's median over the 64 lights, and the sampled positions move with them across steep shading. Part
of that displacement is systematic: the same light pulls every face's landmarks about the same way.

A :class:`LandmarkPull` models the displacement of every landmark as a low-order function of the light direction
``d`` in the **head frame** (the frame of the estimator's light): real spherical harmonics up to band ``degree``
(1 or 2; 4 or 9 functions), ``offset(d) = sum_k Y_k(d) C_k`` with ``C`` (K, 468, 2), in **eye-frame units** (the
eye frame of the face's own landmarks: x along the right-eye -> left-eye line, y perpendicular, down the face; unit =
the eye distance, ``face.positions.canonicalise``'s frame), so it applies at any image scale, face size, camera
and in-plane roll, and (approximately) at moderate yaw and pitch. Each landmark's predicted displacement is clipped
to the largest the training faces showed (``limit``), so that a light from where no training light was (behind the
head) cannot push the landmarks further than seen.

:meth:`LandmarkPull.fit` fits it from training faces (each image's own landmarks, its subject's median landmarks,
the true head-frame light): the displacements are medians per training light (robust to FaceMesh's failures on
half-lit faces) and the coefficients a ridge-regularised least-squares fit over the lights, weighted by the number
of faces. :meth:`LandmarkPull.remove` subtracts the predicted displacement for a given (estimated) light.

Used in two passes by :meth:`facelight_torch.light.model.FaceLightModel.estimate_image` when the model has one and
``EstimatorSettings.landmark_pull`` is on: estimate the light from the image's own landmarks, remove that light's
pull, sample and estimate again. ``facelight train`` fits it on the training subjects (``landmark_pull`` section of
the config; CV: inside the folds) and stores it in the model file (arrays ``pull_coefficients``, ``pull_limit``).

Example:
    >>> from facelight_torch.face.positions import LEFT_EYE, RIGHT_EYE
    >>> lm = np.zeros((12, 468, 2)); lm[:, list(LEFT_EYE)] = [10.0, 0.0]              # eye centres 10 px apart
    >>> a, e = np.meshgrid(np.linspace(-1.2, 1.2, 4), [-0.3, 0.6, 1.0])              # 12 lights
    >>> dirs = np.stack([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)], -1).reshape(12, 3)
    >>> img = lm.copy(); img[:, 1, 0] += 10.0 * 0.05 * dirs[:, 0]                       # landmark 1: 0.05 x_light
    >>> pull = LandmarkPull.fit(img, lm, dirs, degree=1, ridge=0.0)
    >>> pull.coefficients.shape, round(float(pull.offsets(np.array([0.6, 0.0, 0.8]))[1, 0]), 6)
    ((4, 468, 2), 0.03)
    >>> abs(float(pull.remove(img[0], dirs[0])[1, 0])) < 1e-9                           # back where it was
    True
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from facelight_torch.errors import FacelightError, ModelFileError

if TYPE_CHECKING:
    from facelight_torch.light.core import Estimate

__all__ = ["LandmarkPull", "PullRemoval", "PULL_DEGREES", "eye_frame_offsets", "estimate_without_pull"]

PULL_DEGREES = (1, 2)  # the SH bands of the light direction a pull may use
N_LANDMARKS = 468


def eye_frame_offsets(landmarks: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Displacement of ``landmarks`` from ``reference`` (both (N, 468, >=2) px) in the reference's eye frame
    (x: right eye -> left eye, y: perpendicular, down the face; unit = eye distance): (N, 468, 2).

    Example:
        >>> from facelight_torch.face.positions import LEFT_EYE
        >>> ref = np.zeros((1, 468, 2)); ref[:, list(LEFT_EYE)] = [0.0, 20.0]    # eye line along image y, 20 px
        >>> lm = ref.copy(); lm[0, 5] += [-2.0, 0.0]                              # 2 px to image left
        >>> eye_frame_offsets(lm, ref)[0, 5].round(6)                             # = 0.1 eye distances along y
        array([0. , 0.1])
    """
    from facelight_torch.face.positions import _eye_frame

    P = np.asarray(reference, np.float64)[..., :2]
    D = np.asarray(landmarks, np.float64)[..., :2]
    if P.shape != D.shape or P.ndim != 3 or P.shape[1] != N_LANDMARKS:
        raise FacelightError(f"landmark pull: landmarks {D.shape} and reference {P.shape} must both be (N, 468, 2)")
    _, ex, ey = _eye_frame(P)
    n2 = (ex ** 2).sum(-1)[:, None]
    d = D - P
    return np.stack([(d * ex[:, None]).sum(-1) / n2, (d * ey[:, None]).sum(-1) / n2], -1)


@dataclass
class LandmarkPull:
    """The landmarks' displacement under a light, as SH of the head-frame light direction, in eye-frame units.

    Attributes:
        coefficients: (K, 468, 2) float64, K = (degree + 1)^2: ``offset(d) = sum_k Y_k(d) coefficients[k]``
            (eye distances; y down the face).
        limit: (468,) float64 the largest displacement (eye distances) of each landmark over the training lights;
            predictions are clipped to it.

    Example:
        >>> C = np.zeros((4, 468, 2)); C[2, 7, 1] = 0.2                  # landmark 7 moves down with Y_10 = c z
        >>> pull = LandmarkPull(C, np.full(468, 0.05))
        >>> pull.degree, pull.offsets(np.array([0.0, 0.0, 1.0]))[7]      # 0.2 c = 0.098, clipped to 0.05
        (1, array([0.  , 0.05]))
        >>> LandmarkPull(np.zeros((5, 468, 2)), np.ones(468))
        Traceback (most recent call last):
        ...
        facelight_torch.errors.FacelightError: landmark pull: coefficients must be (K, 468, 2) with K in [4, 9], got (5, 468, 2)
    """

    coefficients: np.ndarray
    limit: np.ndarray

    def __post_init__(self) -> None:
        C = np.asarray(self.coefficients, np.float64)
        lim = np.asarray(self.limit, np.float64)
        K = C.shape[0] if C.ndim == 3 else -1
        if C.ndim != 3 or C.shape[1:] != (N_LANDMARKS, 2) or K not in [(L + 1) ** 2 for L in PULL_DEGREES]:
            raise FacelightError(f"landmark pull: coefficients must be (K, 468, 2) with K in "
                                 f"{[(L + 1) ** 2 for L in PULL_DEGREES]}, got {C.shape}")
        if lim.shape != (N_LANDMARKS,):
            raise FacelightError(f"landmark pull: limit must be (468,), got {lim.shape}")
        if not (np.isfinite(C).all() and np.isfinite(lim).all() and (lim >= 0).all()):
            raise FacelightError("landmark pull: coefficients and limit must be finite (limit >= 0)")
        self.coefficients = np.ascontiguousarray(C)
        self.limit = np.ascontiguousarray(lim)
        # per call: one (K,) @ (K, 936) product and the clip
        self._flat = self.coefficients.reshape(K, -1)
        self._limit2 = self.limit ** 2

    @property
    def degree(self) -> int:
        """The SH degree L of the direction (1 or 2; K = (L + 1)^2 coefficient maps)."""
        return int(round(np.sqrt(self.coefficients.shape[0]))) - 1

    @classmethod
    def fit(cls, image_landmarks: np.ndarray, pooled_landmarks: np.ndarray, directions: np.ndarray,
            keys: np.ndarray | None = None, degree: int = 2, ridge: float = 1e-3, min_images: int = 3
            ) -> "LandmarkPull":
        """Fit from training faces.

        Args:
            image_landmarks: (N, 468, >=2) each image's own landmarks, px (NaN rows: none found).
            pooled_landmarks: (N, 468, >=2) the image's subject's median landmarks (the light-free placement).
            directions: (N, 3) unit true light directions (head frame).
            keys: (N,) the light each image was taken under (e.g. ``"+010_-20"``): the displacement is the median
                over each light's faces, at their mean direction, weighted by their number; None: every image is
                its own light.
            degree: SH bands of the direction (1: 4 functions, 2: 9).
            ridge: Tikhonov weight relative to the mean diagonal of the normal matrix.
            min_images: lights seen in fewer faces are left out (``keys`` only).

        Raises:
            FacelightError: bad shapes, a degree not in :data:`PULL_DEGREES`, or fewer usable lights than the
                fit has coefficients.

        Example: the module docstring (12 lights, one landmark pulled along x).
        """
        from facelight_torch.light.sh_numpy import sh_basis_np

        if degree not in PULL_DEGREES:
            raise FacelightError(f"landmark pull: degree must be one of {PULL_DEGREES}, got {degree!r}")
        if not (np.isfinite(ridge) and ridge >= 0):
            raise FacelightError(f"landmark pull: ridge must be a finite number >= 0, got {ridge!r}")
        off = eye_frame_offsets(image_landmarks, pooled_landmarks)  # (N, 468, 2)
        dirs = np.asarray(directions, np.float64)
        if dirs.shape != (len(off), 3):
            raise FacelightError(f"landmark pull: directions must be ({len(off)}, 3), got {dirs.shape}")
        good = np.isfinite(off).all((1, 2)) & np.isfinite(dirs).all(1)
        if keys is None:
            groups = [np.flatnonzero(good)[i:i + 1] for i in range(int(good.sum()))]
        else:
            keys = np.asarray(keys)
            if keys.shape != (len(off),):
                raise FacelightError(f"landmark pull: keys must be ({len(off)},), got {keys.shape}")
            groups = [g for g in (np.flatnonzero(good & (keys == k)) for k in np.unique(keys[good]))
                      if len(g) >= min_images]
        K = (degree + 1) ** 2
        if len(groups) < K:
            raise FacelightError(f"landmark pull: {len(groups)} lights with >= {min_images if keys is not None else 1}"
                                 f" faces with landmarks; a degree-{degree} fit needs >= {K}")
        O = np.stack([np.median(off[g], 0) for g in groups]).reshape(len(groups), -1)  # (M, 936)
        m = np.stack([dirs[g].mean(0) for g in groups])
        m /= np.linalg.norm(m, axis=1, keepdims=True)
        w = np.array([len(g) for g in groups], np.float64)
        Y = sh_basis_np(m, degree)  # (M, K)
        A = (Y * w[:, None]).T @ Y
        A += ridge * np.trace(A) / K * np.eye(K)
        C = np.linalg.solve(A, (Y * w[:, None]).T @ O)
        limit = np.linalg.norm(O.reshape(len(groups), N_LANDMARKS, 2), axis=-1).max(0)
        return cls(C.reshape(K, N_LANDMARKS, 2), limit)

    def offsets(self, direction: np.ndarray) -> np.ndarray:
        """The predicted displacement (468, 2) in eye-frame units for a unit light direction (3,) (head frame),
        each landmark's clipped to its ``limit`` (a new array; :meth:`PullRemoval.offsets` computes it).
        Example: the class docstring.
        """
        return PullRemoval(self).offsets(direction)

    def remove(self, landmarks: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """Landmarks (468, >=2) px minus the predicted pull of the light ``direction`` (3,) (head frame), in the
        landmarks' own eye frame; a new array of the same float dtype (float32 stays float32: the compiled per-frame
        path keeps one signature; other dtypes give float64), extra columns (e.g. z) unchanged. The video loop
        keeps one :meth:`removal` per stream instead (the same numbers, into buffers of its own).

        Example:
            >>> from facelight_torch.face.positions import LEFT_EYE
            >>> C = np.zeros((4, 468, 2)); C[0, 9, 0] = 0.1 / 0.28209479177387814   # every light: +0.1 along x
            >>> lm = np.zeros((468, 3), np.float32); lm[list(LEFT_EYE), 0] = 20.0       # eye distance 20 px
            >>> out = LandmarkPull(C, np.ones(468)).remove(lm, np.array([0.0, 1.0, 0.0]))
            >>> out.dtype, out.shape, out[9].round(5).tolist()                          # 0.1 x 20 px removed
            (dtype('float32'), (468, 3), [-2.0, 0.0, 0.0])
        """
        return PullRemoval(self)(landmarks, direction)

    def removal(self) -> "PullRemoval":
        """A :class:`PullRemoval` of this pull: :meth:`remove` with buffers of its own, for one stream (example:
        :class:`PullRemoval`)."""
        return PullRemoval(self)

    # ---------------------------------------------------------------- model file
    def to_arrays(self) -> dict[str, np.ndarray]:
        """The arrays a model file stores (``pull_coefficients`` (K, 468, 2), ``pull_limit`` (468,), float32).

        Example:
            >>> a = LandmarkPull(np.zeros((9, 468, 2)), np.ones(468)).to_arrays()
            >>> {k: (v.shape, str(v.dtype)) for k, v in a.items()}
            {'pull_coefficients': ((9, 468, 2), 'float32'), 'pull_limit': ((468,), 'float32')}
            >>> LandmarkPull.from_arrays(a).degree, LandmarkPull.from_arrays({})      # a file without a pull: None
            (2, None)
        """
        return {"pull_coefficients": self.coefficients.astype(np.float32),
                "pull_limit": self.limit.astype(np.float32)}

    def to_json(self) -> str:
        """The pull as JSON (``{"coefficients": (K, 468, 2), "limit": (468,)}``, the float32 values of
        :meth:`to_arrays`; the ONNX file's ``landmark_pull`` metadata).

        Example:
            >>> pull = LandmarkPull(np.full((4, 468, 2), 0.01), np.ones(468))
            >>> back = LandmarkPull.from_json(pull.to_json())
            >>> bool(np.allclose(back.coefficients, pull.coefficients)), back.limit.shape
            (True, (468,))
        """
        import json

        a = self.to_arrays()
        return json.dumps({"coefficients": a["pull_coefficients"].tolist(), "limit": a["pull_limit"].tolist()},
                          separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str, source: str = "model file") -> "LandmarkPull":
        """The pull of :meth:`to_json`; raises :class:`ModelFileError` naming ``source`` when it is malformed.

        Example:
            >>> LandmarkPull.from_json('{"coefficients": []}', source="m.onnx")
            Traceback (most recent call last):
            ...
            facelight_torch.errors.ModelFileError: m.onnx: malformed landmark pull (KeyError: 'limit')
        """
        import json

        try:
            d = json.loads(text)
            arrays = {"pull_coefficients": np.asarray(d["coefficients"], np.float64),
                      "pull_limit": np.asarray(d["limit"], np.float64)}
        except (ValueError, TypeError, KeyError) as e:
            raise ModelFileError(f"{source}: malformed landmark pull ({type(e).__name__}: {e})") from None
        return cls.from_arrays(arrays, source)

    @classmethod
    def from_arrays(cls, arrays: dict, source: str = "model file") -> "LandmarkPull | None":
        """The pull stored in a model file's ``arrays`` (see :meth:`to_arrays`); None when the file has none (older
        files: no pull). Raises :class:`ModelFileError` naming ``source`` when it is malformed. Example:
        :meth:`to_arrays`."""
        has = [k for k in ("pull_coefficients", "pull_limit") if k in arrays]
        if not has:
            return None
        if len(has) != 2:
            raise ModelFileError(f"{source}: malformed landmark pull (has {has[0]} but not the other array)")
        try:
            return cls(np.asarray(arrays["pull_coefficients"]), np.asarray(arrays["pull_limit"]))
        except (FacelightError, ValueError, TypeError) as e:
            raise ModelFileError(f"{source}: malformed {e}") from None


class PullRemoval:
    """:meth:`LandmarkPull.remove` for a stream (the video loop's per-frame call): the same numbers bit for bit
    (the same numpy operations in the same order), written into preallocated buffers of its own instead of
    about 30 temporaries; the landmarks it returns are its own buffer, overwritten by the next call. One per
    caller (:meth:`LandmarkPull.removal`): two streams must not share one.

    Args:
        pull: the :class:`LandmarkPull`.

    Example:
        >>> from facelight_torch.face.positions import LEFT_EYE
        >>> C = np.zeros((4, 468, 2)); C[3, 1, 0] = 0.1                       # landmark 1: 0.1 Y_11(d) along x
        >>> pull = LandmarkPull(C, np.ones(468))
        >>> lm = np.zeros((468, 2), np.float32); lm[list(LEFT_EYE)] = [10.0, 0.0]
        >>> rm = pull.removal()
        >>> bool(np.array_equal(rm(lm, np.array([1.0, 0.0, 0.0])), pull.remove(lm, np.array([1.0, 0.0, 0.0]))))
        True
    """

    def __init__(self, pull: LandmarkPull) -> None:
        from facelight_torch.face.positions import eye_axis
        from facelight_torch.light.sh_numpy import sh_columns_scalar

        self.pull, self._columns, self._eye_axis = pull, sh_columns_scalar, eye_axis
        K = pull.coefficients.shape[0]
        self._Y = np.empty(K)
        self._o = np.empty(N_LANDMARKS * 2)  # the offsets (468, 2) flat, eye-frame units
        self._o2 = self._o.reshape(N_LANDMARKS, 2)
        self._sq = np.empty((N_LANDMARKS, 2))
        self._n2 = np.empty(N_LANDMARKS)
        self._over = np.empty(N_LANDMARKS, np.bool_)
        self._M = np.empty((2, 2))  # the eye frame's axes as rows (ex, ey)
        self._px = np.empty((N_LANDMARKS, 2))  # the offsets in pixels
        self._out: np.ndarray | None = None

    def offsets(self, direction: np.ndarray) -> np.ndarray:
        """:meth:`LandmarkPull.offsets` of ``direction`` (3,) into this object's buffer (468, 2) (example: the
        :class:`LandmarkPull` docstring, which calls it)."""
        pull = self.pull
        d = np.asarray(direction, np.float64)
        if d.shape != (3,):
            raise FacelightError(f"landmark pull: direction must be a finite (3,) vector, got {d.shape}")
        x, y, z = d.tolist()  # Python floats and a few numpy calls on own buffers (cheap with cold caches)
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise FacelightError(f"landmark pull: direction must be a finite (3,) vector, got {d.shape}")
        n = (x * x + y * y + z * z) ** 0.5
        if n < 1e-9:
            raise FacelightError("landmark pull: direction is zero")
        self._Y[:] = self._columns(x / n, y / n, z / n, pull.degree)  # the SH basis at one direction
        o = self._o2
        np.matmul(self._Y, pull._flat, out=self._o)
        sq = np.multiply(o, o, out=self._sq)
        np.add(sq[:, 0], sq[:, 1], out=self._n2)  # u^2 + v^2 per landmark
        over = np.greater(self._n2, pull._limit2, out=self._over)
        if np.count_nonzero(over):  # (no reduction: the cheapest test right after the graph has run)
            n2 = self._n2
            o[over] *= np.sqrt(pull._limit2[over] / n2[over])[:, None]
        return o

    def __call__(self, landmarks: np.ndarray, direction: np.ndarray) -> np.ndarray:
        """``pull.remove(landmarks, direction)`` into this object's buffer (468, C): float32 for float32
        landmarks, else float64 (see :meth:`LandmarkPull.remove`)."""
        src = np.asarray(landmarks)
        if src.ndim != 2 or src.shape[0] != N_LANDMARKS or src.shape[1] < 2:
            raise FacelightError(f"landmark pull: landmarks must be (468, >=2), got {src.shape}")
        dt = src.dtype if src.dtype in (np.float32, np.float64) else np.dtype(np.float64)
        out = self._out
        if out is None or out.shape != src.shape or out.dtype != dt:
            out = self._out = np.empty(src.shape, dt)
        o = self.offsets(direction)
        # u ex + v ey subtracted, ex = (a, b), ey = (-b, a) of the landmarks as given
        a, b = self._eye_axis(src.astype(dt, copy=False))
        M = self._M
        M[0, 0], M[0, 1], M[1, 0], M[1, 1] = a, b, -b, a
        np.matmul(o, M, out=self._px)
        np.subtract(src[:, :2], self._px, out=out[:, :2])
        if src.shape[1] > 2:
            out[:, 2:] = src[:, 2:]
        return out


def estimate_without_pull(estimate_once: "Callable[[np.ndarray, np.ndarray, np.ndarray | None], Estimate]",
                          pull: "LandmarkPull | None", image: np.ndarray, landmarks: np.ndarray,
                          visible: np.ndarray | None = None) -> "Estimate":
    """The landmark pull's two passes around one-pass estimator ``estimate_once(image, landmarks, visible)``:
    estimate, then (with a ``pull``, for a usable estimate with a direction) estimate again on the landmarks minus
    that light's pull (:meth:`LandmarkPull.remove`); the second estimate, or the first when the second is
    unusable. ``pull`` None: one pass. Used by ``FaceLightModel`` and ``OnnxLightModel.estimate_image``.

    Example:
        >>> from types import SimpleNamespace as E
        >>> once = lambda img, lm, vis: E(usable=True, has_direction=True, direction=np.array([0.0, 0.0, 1.0]), lm=lm)
        >>> estimate_without_pull(once, None, None, "landmarks").lm     # no pull: the one pass
        'landmarks'
    """
    e = estimate_once(image, landmarks, visible)
    if pull is None or not e.usable or not e.has_direction:
        return e
    e2 = estimate_once(image, pull.remove(landmarks, e.direction), visible)
    return e2 if e2.usable else e
