"""Fitting a facelight model from observations: faces under known lights.

An :class:`Observations` set holds, per image, the raw intensities at a dense set of candidate positions, the
light's SH, the person and whether the image is the person's frontally lit one. :func:`fit_model` chooses
the J most reliable positions, fits the RTF matrix in closed form and calibrates the estimator's noise level.
The same code serves Yale B (real photographs) and the synthetic renders.

Example:
    >>> from facelight_torch.yale import detect_landmarks, load_yale, subject_landmarks
    >>> ds = load_yale(yale_root, subjects=["yaleB01", "yaleB02"])
    >>> lm = subject_landmarks(ds, detect_landmarks(ds, progress=False))          # (N, 468, 3)
    >>> candidates = dense_positions(lm, spacing=0.08)
    >>> obs = yale_observations(ds, lm, candidates)
    >>> model = fit_model(obs, candidates, FitOptions(num_points=100, degree=2))
    >>> model.T.shape
    (100, 9)
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from facelight_torch.light.core import angle_deg
from facelight_torch.light.estimator import EstimatorSettings, LightEstimator
from facelight_torch.light.model import FaceLightModel, sample_images
from facelight_torch.face.positions import SamplePositions, canonicalise, eye_centres
from facelight_torch.light.rtf import fit_rtf, person_albedo, position_reliability, select_positions
from facelight_torch.face.positions import DEFAULT_NUM_POINTS
from facelight_torch.face.sampling import DEFAULT_FOOTPRINT
from facelight_torch.light.sh import sh_basis

__all__ = ["Observations", "FitOptions", "yale_observations", "fit_model", "canonical_landmarks",
           "dense_positions", "evaluate_observations", "usable_mask", "normalised"]


@dataclass
class Observations:
    """Training/evaluation data at candidate positions.

    Attributes:
        intensities: (N, J) raw luminance in [0, 1] (NaN = missing).
        lights: (N, K) light SH (luminance).
        person: (N,) person labels.
        frontal: (N,) bool, the person's frontally lit image.
        directions: (N, 3) dominant true light direction (for evaluation).
        names: (N,) file names or ids.
        albedo: optional (N,) known per-image albedo factor (renders: the identity's mean albedo, in the units
            that make ``intensities / albedo = T . lights``); None = the per-person rule of
            :func:`~facelight_torch.light.rtf.person_albedo` (frontally lit image, real photographs).
    """

    intensities: np.ndarray
    lights: np.ndarray
    person: np.ndarray
    frontal: np.ndarray
    directions: np.ndarray
    names: list[str] = field(default_factory=list)
    albedo: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.albedo is not None:
            self.albedo = np.asarray(self.albedo, np.float64)
            if self.albedo.shape != (len(self.intensities),):
                raise ValueError(f"albedo must be (N,) = ({len(self.intensities)},), got {self.albedo.shape}")

    def subset(self, idx: np.ndarray) -> "Observations":
        """The images at ``idx``: (N',) int indices or an (N,) boolean mask."""
        return Observations(self.intensities[idx], self.lights[idx], self.person[idx], self.frontal[idx],
                            self.directions[idx], [self.names[i] for i in np.arange(len(self.person))[idx]],
                            None if self.albedo is None else self.albedo[idx])

    def columns(self, cols: np.ndarray) -> "Observations":
        """The same images at the candidate positions ``cols`` (J',) int (intensities (N, J'))."""
        return Observations(self.intensities[:, cols], self.lights, self.person, self.frontal, self.directions,
                            self.names, self.albedo)


@dataclass
class FitOptions:
    num_points: int = DEFAULT_NUM_POINTS
    degree: int = 2
    ridge_fit: float = 1e-3
    black_level: float = 0.035
    settings: EstimatorSettings = field(default_factory=EstimatorSettings)
    calibrate_noise: bool = True
    weight_positions: bool = False  # inverse-variance weights per position from the training residuals


def canonical_landmarks(landmarks: np.ndarray) -> np.ndarray:
    """Mean eye-frame landmark layout (468, 2) over faces (N, 468, >=2); NaN faces are ignored."""
    lm = np.asarray(landmarks)
    good = np.isfinite(lm[:, :, :2]).all((1, 2))
    if not good.any():
        raise ValueError("no face with landmarks to build the canonical layout from")
    return canonicalise(lm[good]).mean(0)


def dense_positions(landmarks: np.ndarray, spacing: float = 0.05, frame: str = "landmarks") -> SamplePositions:
    """Dense candidate positions over skin from the mean layout of ``landmarks`` (N, 468, >=2)."""
    return SamplePositions.dense(canonical_landmarks(landmarks), spacing=spacing, frame=frame)  # type: ignore[arg-type]


def yale_observations(ds, landmarks: np.ndarray, positions: SamplePositions, footprint: float = DEFAULT_FOOTPRINT,
                      degree: int = 2) -> Observations:
    """Observations from a :class:`~facelight_torch.yale.YaleSet` with per-image landmarks (N, 468, 3)."""
    import torch

    I = sample_images([im.image for im in ds.images], landmarks, positions, footprint)
    dirs = np.stack([im.direction for im in ds.images])
    Y = sh_basis(torch.from_numpy(dirs), degree).numpy()
    person = np.array([im.subject for im in ds.images])
    frontal = np.array([im.azimuth == 0 and im.elevation == 0 for im in ds.images])
    return Observations(I, Y, person, frontal, dirs, [im.path.name for im in ds.images])


def usable_mask(obs: Observations, black_level: float) -> np.ndarray:
    """Images that are not black and have enough observed positions, (N,) bool."""
    I = obs.intensities
    finite = np.isfinite(I)
    frac = finite.mean(1)
    p98 = np.nanpercentile(np.where(finite, I, 0.0), 98, axis=1)
    return (frac > 0.5) & (p98 >= black_level)


def normalised(obs: Observations, black_level: float) -> tuple[np.ndarray, np.ndarray]:
    """Intensities (N, J) divided by the albedo factor, and the usable-image mask (N,) bool.

    The factor is the known per-image ``obs.albedo`` when given (renders), else the per-person rule
    (median of the person's frontally lit image, :func:`~facelight_torch.light.rtf.person_albedo`).
    """
    ok = usable_mask(obs, black_level)
    if obs.albedo is not None:
        a = obs.albedo
        good = np.isfinite(a) & (a > 0)
        In = np.where(good[:, None], obs.intensities / np.where(good, a, 1.0)[:, None], np.nan)
        ok &= good & np.isfinite(In).any(1)
        return In, ok
    In = np.full_like(obs.intensities, np.nan, dtype=np.float64)
    for p in np.unique(obs.person):
        idx = np.flatnonzero((obs.person == p) & ok)
        if not len(idx):
            continue
        fr = idx[obs.frontal[idx]]
        a = person_albedo(obs.intensities[idx], obs.intensities[fr[0]] if len(fr) else None)
        if a > 0:
            In[idx] = obs.intensities[idx] / a
    ok &= np.isfinite(In).any(1)
    return In, ok


def fit_model(obs: Observations, positions: SamplePositions, opts: FitOptions,
              meta: dict | None = None, footprint: float = DEFAULT_FOOTPRINT, gamma: float = 1.0) -> FaceLightModel:
    """Select positions, fit T in closed form, calibrate the estimator; returns a model.

    ``obs`` must hold the dense ``positions``' intensities (same column order).
    """
    if obs.intensities.shape[1] != len(positions):
        raise ValueError(f"observations have {obs.intensities.shape[1]} positions, candidates {len(positions)}")
    K = (opts.degree + 1) ** 2
    Y = obs.lights[:, :K]
    In, ok = normalised(obs, opts.black_level)
    # positions observed in too few images cannot be fitted: drop them first
    seen = np.isfinite(In[ok]).sum(0) >= max(3 * K, 10)
    cand = np.flatnonzero(seen)
    T_dense = fit_rtf(In[ok][:, cand], Y[ok], ridge=opts.ridge_fit)
    score = position_reliability(T_dense, In[ok][:, cand], Y[ok])
    # positions seen in few training images (e.g. above most crops) look reliable only because little was
    # asked of them, and will mostly be missing at run time too: rank them after the well-covered ones
    coverage = np.isfinite(In[ok][:, cand]).mean(0)
    score = np.where(coverage >= 0.8, score, score.max() + 1.0 + (1.0 - coverage))
    keep = cand[select_positions(score, opts.num_points)]
    T = fit_rtf(In[ok][:, keep], Y[ok], ridge=opts.ridge_fit).numpy()
    pos = positions.subset(keep)
    settings = EstimatorSettings(**asdict(opts.settings))
    settings.black_level = opts.black_level
    if opts.calibrate_noise:
        # noise level: residual RMS of the true light explaining each training image (median-normalised)
        Ik = obs.intensities[ok][:, keep].astype(np.float64)
        pred = Y[ok] @ T.T
        rms = []
        res = np.full(Ik.shape, np.nan)
        for i in range(len(Ik)):
            v = np.isfinite(Ik[i])
            if v.sum() < K:
                continue
            med = np.median(Ik[i, v])
            if not med > 1e-6:  # mostly black face (noise-free render lit from behind): no scale to normalise by
                continue
            y = Ik[i, v] / med
            p = pred[i, v]
            s = (p @ y) / max(p @ p, 1e-12)  # best scale: the image's unknown albedo/exposure
            rms.append(math.sqrt(np.mean((s * p - y) ** 2)))
            res[i, v] = s * p - y
        if rms:
            settings.noise_sigma = float(max(np.median(rms), 1e-3))
        if opts.weight_positions:
            var = np.nanmean(res ** 2, axis=0)
            var = np.maximum(var, np.nanmedian(var) * 0.1)
            pw = 1.0 / var
            position_weights = pw / pw.mean()
    settings.validate()
    if not (opts.calibrate_noise and opts.weight_positions):
        position_weights = None
    m = dict(meta or {})
    m["columns"] = [int(k) for k in keep]
    m.setdefault("training_images", int(ok.sum()))
    m.setdefault("training_persons", sorted(map(str, np.unique(obs.person[ok]))))
    return FaceLightModel(pos, T, settings, gamma, footprint, m, position_weights)


def evaluate_observations(model: FaceLightModel, obs: Observations, cols: np.ndarray | None = None) -> dict:
    """Run ``model``'s estimator on pre-sampled observations (columns = the model's positions, ``cols`` (J,) int
    picks them from the candidates). Returns ``angle`` (N,) direction error in degrees (NaN where flagged),
    ``flagged`` (N,) bool and ``models`` (N,) the light model each estimate chose."""
    est = model.estimator
    I = obs.intensities if cols is None else obs.intensities[:, cols]
    ang = np.full(len(I), np.nan)
    flagged = np.zeros(len(I), bool)
    models = []
    share = np.ones(len(I))
    for i in range(len(I)):
        r = est.estimate(I[i])
        models.append(r.model)
        share[i] = r.ambient_share
        if not r.usable:
            flagged[i] = True
            continue
        ang[i] = float(angle_deg(r.direction, obs.directions[i]))
    return {"angle": ang, "flagged": flagged, "models": models, "ambient_share": share}
