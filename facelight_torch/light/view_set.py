"""A view set: one radiance transfer per range of viewing angle (Knorr & Kurz 2014, future work: "different RTFs
per pose"), blended by the tracked head pose.

A transfer fitted on frontal photographs holds where its training faces were seen from. A richer one (more SH
bands) can read those views better and the others worse: on Cropped Yale B a degree-6 T is the better choice
in a nested CV, and the worse one on faces turned 30-45 deg (``reports/bench/hard_cases.md``, issue 13 rounds
8 and 9). A view set keeps both: the **near** member alone up to ``full_deg`` of viewing angle
(:func:`~facelight_torch.camera.view_angle_deg`), the **far** member alone from ``zero_deg`` on, and in between
the estimates' lights blended with the near member's weight :func:`view_weight` (a smoothstep, so the light
moves continuously as a head turns through the range). The range comes from the near member's training
faces (:meth:`ViewRange.from_training_views`: from the median of their viewing angles to the largest one),
not from any evaluation.

The blend (:func:`blend_estimates`) is linear in the light: ``sh = w sh_near + (1 - w) sh_far`` (the lower
degree padded with zero bands), the ambient and confidence likewise, the direction and intensity those of the
blended light (:func:`~facelight_torch.light.core.dominant_direction`); an unusable member leaves the other's
estimate as it is.

File: a small JSON manifest (``*.json``, written atomically) naming the two member files (``.npz`` or
``.onnx``, relative to the manifest) and the range; :func:`~facelight_torch.light.core.load_model` reads it.

Example (``frame`` a BGR video frame, ``landmarks`` its (468, 2) FaceMesh landmarks):
    >>> from facelight_torch.camera import rotation_from_euler
    >>> from facelight_torch.paths import MODELS_DIR
    >>> vs = ViewSetModel.load(MODELS_DIR / "default_views.json")
    >>> e = vs.estimate_image(frame, landmarks, rotation=rotation_from_euler(8.0, 0.0))  # head -> camera (3, 3)
    >>> e.sh.shape == (3, (vs.degree + 1) ** 2), 0.0 < vs.weight(rotation_from_euler(8.0, 0.0)) < 1.0
    (True, True)
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from facelight_torch.atomic import atomic_path
from facelight_torch.camera import view_angle_deg
from facelight_torch.errors import InputError, ModelFileError, read_bytes
from facelight_torch.light.core import (Estimate, dominant_direction, dominant_intensity, luminance, model_gamma,
                                        with_directionless_prior)

__all__ = ["ViewRange", "view_weight", "blend_estimates", "ViewSetModel", "VIEW_SET_FORMAT", "is_view_set",
           "estimate_at_pose"]

#: the manifest's format version (its key ``facelight_view_set``)
VIEW_SET_FORMAT = 1


def view_weight(angle_deg: float, full_deg: float, zero_deg: float) -> float:
    """The near member's weight at viewing angle ``angle_deg``: 1 up to ``full_deg``, 0 from ``zero_deg`` on,
    a smoothstep ``1 - (3 t^2 - 2 t^3)`` of ``t = (angle - full) / (zero - full)`` in between (a step at
    ``full_deg`` when the two are equal).

    Example:
        >>> [round(view_weight(a, 5.0, 10.0), 3) for a in (0.0, 5.0, 7.5, 10.0, 30.0)]
        [1.0, 1.0, 0.5, 0.0, 0.0]
    """
    a = float(angle_deg)
    if not math.isfinite(a):
        raise InputError(f"viewing angle must be finite, got {angle_deg!r}")
    if a <= full_deg:
        return 1.0
    if a >= zero_deg:
        return 0.0
    t = (a - full_deg) / (zero_deg - full_deg)
    return 1.0 - t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True)
class ViewRange:
    """Where a view set's near member holds: alone up to ``full_deg``, none from ``zero_deg`` (degrees of
    viewing angle, 0 <= full_deg <= zero_deg <= 90).

    Example:
        >>> ViewRange.from_training_views(np.array([2.0, 4.0, 6.0, 11.0]))
        ViewRange(full_deg=5.0, zero_deg=11.0)
    """

    full_deg: float
    zero_deg: float

    def __post_init__(self) -> None:
        f, z = self.full_deg, self.zero_deg
        if not (isinstance(f, (int, float)) and isinstance(z, (int, float)) and math.isfinite(f)
                and math.isfinite(z) and 0.0 <= f <= z <= 90.0):
            raise InputError(f"view range must have 0 <= full_deg <= zero_deg <= 90, got full_deg={f!r}, "
                             f"zero_deg={z!r}")

    def weight(self, angle_deg: float) -> float:
        """The near member's weight at ``angle_deg`` (:func:`view_weight`)."""
        return view_weight(angle_deg, self.full_deg, self.zero_deg)

    @staticmethod
    def from_training_views(angles_deg: np.ndarray) -> "ViewRange":
        """The range of a near member trained on faces seen at ``angles_deg`` (N,): the near member alone up to
        their median, faded out by their largest (beyond every view it was fitted on it has no say)."""
        a = np.asarray(angles_deg, np.float64).ravel()
        if a.size == 0 or not np.isfinite(a).all():
            raise InputError(f"need finite training viewing angles, got {a.size} values"
                             + ("" if np.isfinite(a).all() else " with NaN or infinity"))
        return ViewRange(float(np.median(a)), float(a.max()))


def _pad_estimate(e: Estimate, K: int) -> Estimate:
    """``e`` with its light (C, k) padded to K coefficients with zero bands (``e`` itself when k = K)."""
    if e.sh.shape[1] == K and (e.single is None or e.single.sh.shape[1] == K):
        return e
    single = None if e.single is None else _pad_estimate(e.single, K)
    return Estimate(_padded(e.sh, K), e.direction, e.intensity, e.ambient, e.confidence, e.usable, e.reason,
                    e.model, e.rms, e.weights, single)


def _padded(sh: np.ndarray, K: int) -> np.ndarray:
    if sh.shape[1] == K:
        return sh
    out = np.zeros((sh.shape[0], K))
    out[:, :sh.shape[1]] = sh
    return out


def blend_estimates(near: Estimate, far: Estimate, w: float, prior: "np.ndarray | list[float] | None" = None
                    ) -> Estimate:
    """The light ``w near + (1 - w) far`` of two estimates of one frame (the near member's weight ``w`` in
    [0, 1], :func:`view_weight`).

    Both usable: ``sh`` (C, K) blended, the lower degree's padded with zero bands (K the larger), ``ambient`` and
    ``confidence`` blended, ``direction`` and ``intensity`` those of the blended light's luminance (then
    ``prior`` (3,), the directionless direction, where it is nearly all ambient:
    :func:`~facelight_torch.light.core.with_directionless_prior`); ``model``, ``rms`` and ``weights`` are the
    member's with the larger weight, ``single`` (``auto``'s single light beside its broad one) the blend of the
    members' single lights (a member without one: its own estimate). One usable: that one's estimate (its
    ``sh`` padded). Neither: the larger weight's. ``w`` 1 or 0: that member's estimate, padded.

    Example:
        >>> from facelight_torch.light.core import C1
        >>> a = Estimate(np.array([[1.0, 0.0, 0.0, C1]]), np.array([1.0, 0.0, 0.0]), 1.0, 1.0, 0.8, True)
        >>> b = Estimate(np.array([[1.0, C1, 0.0, 0.0]]), np.array([0.0, 1.0, 0.0]), 1.0, 1.0, 0.4, True)
        >>> e = blend_estimates(a, b, 0.5)
        >>> np.round(e.direction, 4), round(e.confidence, 3)
        (array([0.7071, 0.7071, 0.    ]), 0.6)
    """
    w = float(w)
    if not 0.0 <= w <= 1.0:
        raise InputError(f"view weight must be in [0, 1], got {w!r}")
    K = max(near.sh.shape[1], far.sh.shape[1])
    main, other = (near, far) if w >= 0.5 else (far, near)
    if w in (0.0, 1.0) or not (near.usable and far.usable):
        if w in (0.0, 1.0):
            return _pad_estimate(near if w == 1.0 else far, K)
        return _pad_estimate(main if main.usable or not other.usable else other, K)
    if near.sh.shape[0] != far.sh.shape[0]:
        raise InputError(f"the members' lights have {near.sh.shape[0]} and {far.sh.shape[0]} channels")
    sh = w * _padded(near.sh, K) + (1.0 - w) * _padded(far.sh, K)
    lum = luminance(sh)
    single = None  # auto's single light beside its broad one (light.temporal.BroadGate): the members' single lights
    if near.single is not None or far.single is not None:
        single = blend_estimates(near.single or near, far.single or far, w, prior)
    est = Estimate(sh, dominant_direction(lum), float(dominant_intensity(lum)),
                   w * near.ambient + (1.0 - w) * far.ambient, w * near.confidence + (1.0 - w) * far.confidence,
                   True, "", main.model, main.rms, main.weights, single)
    return with_directionless_prior(est, prior)


def estimate_at_pose(model, image: np.ndarray, landmarks: np.ndarray | None, rotation: np.ndarray | None,
                     visible: np.ndarray | None = None) -> Estimate:
    """``model.estimate_image`` of a face seen at head pose ``rotation`` (3, 3) head -> camera: a view set is
    given the pose, any other model estimates as always (it does not depend on the view)."""
    if getattr(model, "view_dependent", False):
        return model.estimate_image(image, landmarks, visible=visible, rotation=rotation)
    return model.estimate_image(image, landmarks, visible=visible)


def is_view_set(path: str | Path) -> bool:
    """Whether ``path`` names a view-set manifest (its suffix is ``.json``)."""
    return Path(path).suffix == ".json"


@dataclass
class ViewSetModel:
    """Two models of one face sampling (``near``, ``far``: loaded models, ``.npz`` or ``.onnx``) and the view
    range that blends them (see the module doc). It has the loaded models' interface
    (:class:`~facelight_torch.light.core.LightModel`), and :meth:`estimate_image` takes the head pose.

    Attributes:
        near: the member for faces seen from near the training views (e.g. degree-6 RTFs).
        far: the member for the other views (e.g. degree-4 RTFs).
        views: the :class:`ViewRange`.
        meta: free-form metadata (how the range was made).
        path: the manifest file it was loaded from (None when built in memory).
        files: the (near, far) member files it was loaded from (None when built in memory).
    """

    near: Any
    far: Any
    views: ViewRange
    meta: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None
    files: tuple[Path, Path] | None = None

    #: :meth:`estimate_image` reads the head pose (``rotation=``): the video loop passes it
    view_dependent = True

    def __post_init__(self) -> None:
        if not isinstance(self.views, ViewRange):
            raise TypeError(f"views must be a ViewRange, got {type(self.views).__name__}")
        for name in ("near", "far"):
            m = getattr(self, name)
            if isinstance(m, ViewSetModel) or not hasattr(m, "estimate_image"):
                raise TypeError(f"{name} must be a loaded model (FaceLightModel or OnnxLightModel), got "
                                f"{type(m).__name__}")
        gn, gf = model_gamma(self.near), model_gamma(self.far)
        if abs(gn - gf) > 1e-9:
            raise InputError(f"the view set's members expect camera gamma {gn} (near) and {gf} (far)")
        self.gamma = gf
        self._K = (self.degree + 1) ** 2
        self._prior, self._prior_near = _prior(self.far), _prior(self.near)
        # what the members share, found once (the members are not replaced after construction)
        pn, pf = getattr(self.near, "positions", None), getattr(self.far, "positions", None)
        self._positions = pf if pn is not None and pf is not None and _same_positions(pn, pf) else None
        self._pull = _shared_pull(getattr(self.near, "pull", None), getattr(self.far, "pull", None))

    # ------------------------------------------------------------- the loaded models' interface
    @property
    def degree(self) -> int:
        return max(int(self.near.degree), int(self.far.degree))

    @property
    def num_points(self) -> int:
        return int(self.far.num_points)

    @property
    def positions(self):
        """The members' sample positions when they share them (None otherwise)."""
        return self._positions

    @property
    def footprint(self):
        return getattr(self.far, "footprint", None) if self._positions is not None else None

    @property
    def eye_per_spread(self):
        return getattr(self.far, "eye_per_spread", None) if self._positions is not None else None

    @property
    def pull(self):
        """The members' landmark pull when they share one (None otherwise: the video loop then runs without)."""
        return self._pull

    @property
    def use_pull(self) -> bool:
        return bool(getattr(self.far, "use_pull", False) and getattr(self.near, "use_pull", False)
                    and self.pull is not None)

    def one_pass(self) -> "ViewSetModel":
        """Both members without the landmark pull's second pass."""
        return ViewSetModel(self.near.one_pass(), self.far.one_pass(), self.views, dict(self.meta), self.path,
                            self.files)

    def points(self, landmarks: np.ndarray) -> np.ndarray:
        """(468, >=2) landmarks -> (J, 2) the far member's sample points."""
        return self.far.points(landmarks)

    def weight(self, rotation: np.ndarray | None) -> float:
        """The near member's weight for head pose ``rotation`` (3, 3) (None: frontal, weight 1)."""
        return 1.0 if rotation is None else self.views.weight(float(view_angle_deg(rotation)))

    def estimate_image(self, image: np.ndarray, landmarks: np.ndarray | None, visible: np.ndarray | None = None,
                       rotation: np.ndarray | None = None, **kw) -> Estimate:
        """The light (head frame) of one frame seen at head pose ``rotation`` (3, 3) head -> camera (None: a
        frontal face, as the Yale B P00 photographs): the member(s) :meth:`weight` gives a say, each by its own
        ``estimate_image`` (``visible`` and other keywords passed on), blended by :func:`blend_estimates`."""
        w = self.weight(rotation)
        near = self.near.estimate_image(image, landmarks, visible=visible, **kw) if w > 0.0 else None
        far = self.far.estimate_image(image, landmarks, visible=visible, **kw) if w < 1.0 else None
        return self.blend(near, far, w)

    def blend(self, near: Estimate | None, far: Estimate | None, w: float) -> Estimate:
        """The set's estimate from its members' estimates of one frame at near weight ``w``: the near one alone
        (padded to :attr:`degree`) at w = 1 (``far`` may then be None), the far one at w = 0 (``near`` may be
        None), else :func:`blend_estimates` with the directionless direction of the member with the larger
        weight."""
        if w >= 1.0:
            return _pad_estimate(near, self._K)
        if w <= 0.0:
            return _pad_estimate(far, self._K)
        return blend_estimates(near, far, w, self._prior_near if w >= 0.5 else self._prior)

    # ------------------------------------------------------------- file
    def save(self, path: str | Path, near_file: str | Path, far_file: str | Path) -> Path:
        """Write the manifest ``path`` (atomically) naming the member files (stored relative to its folder when
        they are inside it); the members themselves are not written here."""
        p = Path(path)
        if not is_view_set(p):
            raise InputError(f"{p}: a view-set manifest must end in .json")
        base = p.parent.resolve()

        def rel(f) -> str:
            f = Path(f).resolve()
            if not f.is_file():
                raise InputError(f"{f}: member model file not found")
            try:
                return str(f.relative_to(base))
            except ValueError:
                return str(f)

        doc = {"facelight_view_set": VIEW_SET_FORMAT, "near": rel(near_file), "far": rel(far_file),
               "full_weight_deg": self.views.full_deg, "zero_weight_deg": self.views.zero_deg, "meta": self.meta}
        with atomic_path(p) as tmp:
            tmp.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
        return p

    @staticmethod
    def load(path: str | Path) -> "ViewSetModel":
        """Read a manifest and load its members (:func:`~facelight_torch.light.core.load_model`); raises
        :class:`~facelight_torch.errors.ModelFileError` naming the file on any problem."""
        from facelight_torch.light.core import load_model

        p = Path(path)
        raw = read_bytes(p, "view-set manifest", ModelFileError)
        try:
            doc = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ModelFileError(f"{p}: not a view-set manifest ({e})") from None
        if not isinstance(doc, dict) or doc.get("facelight_view_set") != VIEW_SET_FORMAT:
            got = doc.get("facelight_view_set") if isinstance(doc, dict) else None
            raise ModelFileError(f"{p}: not a view-set manifest of format {VIEW_SET_FORMAT} "
                                 f"(facelight_view_set = {got!r})")
        unknown = set(doc) - {"facelight_view_set", "near", "far", "full_weight_deg", "zero_weight_deg", "meta"}
        if unknown:
            raise ModelFileError(f"{p}: unknown manifest keys {sorted(unknown)}")
        try:
            views = ViewRange(doc["full_weight_deg"], doc["zero_weight_deg"])
            near_p, far_p = (p.parent / str(doc[k]) for k in ("near", "far"))
        except (KeyError, InputError) as e:
            raise ModelFileError(f"{p}: bad view-set manifest ({e})") from None
        for m in (near_p, far_p):
            if is_view_set(m):
                raise ModelFileError(f"{p}: member {m} is itself a view set")
            if not m.is_file():
                raise ModelFileError(f"{p}: member model file {m} not found")
        try:
            return ViewSetModel(load_model(near_p), load_model(far_p), views,
                                dict(doc.get("meta") or {}), p, (near_p, far_p))
        except (InputError, TypeError) as e:
            raise ModelFileError(f"{p}: {e}") from None


def _prior(model):
    """A member's directionless direction (its settings', numpy or ONNX), or None."""
    s = getattr(model, "settings", None)
    if s is not None and hasattr(s, "directionless_direction"):
        return s.directionless_direction
    meta = getattr(model, "meta", None)
    return ((meta or {}).get("settings") or {}).get("directionless_direction") if isinstance(meta, dict) else None


def _shared_pull(pn, pf):
    """``pf`` when both members' landmark pulls are the same arrays, else None."""
    if pn is None or pf is None:
        return None
    an, af = pn.to_arrays(), pf.to_arrays()
    return pf if an.keys() == af.keys() and all(np.array_equal(an[k], af[k]) for k in an) else None


def _same_positions(a, b) -> bool:
    if a is b:
        return True
    try:
        return a.frame == b.frame and all(np.array_equal(x, y) for x, y in zip(
            (a.triangles, a.barycentric, a.eye_uv), (b.triangles, b.barycentric, b.eye_uv)))
    except AttributeError:
        return False
