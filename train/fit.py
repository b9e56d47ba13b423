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
import shutil
import tempfile
import weakref
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from facelight_torch.light.core import angle_deg
from facelight_torch.light.estimator import EstimatorSettings
from facelight_torch.light.model import FaceLightModel, sample_images
from facelight_torch.face.positions import SamplePositions, canonicalise
from facelight_torch.light.rtf import RTFNormalEquations, person_albedo, select_positions
from facelight_torch.face.positions import DEFAULT_NUM_POINTS
from facelight_torch.face.sampling import DEFAULT_FOOTPRINT
from facelight_torch.light.sh import sh_basis

__all__ = ["Observations", "ObservationBlocks", "FitOptions", "yale_observations", "fit_model", "canonical_landmarks",
           "dense_positions", "evaluate_observations", "usable_mask", "normalised", "directionless_direction"]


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


class ObservationBlocks:
    """Observations too many to hold at once: the intensities in blocks (one per shard of renders) in temporary
    files, the per-image lights, persons, directions and albedo factors in memory (about 300 bytes per image).

    It answers what :class:`Observations` answers, one block at a time: :meth:`blocks` yields an
    :class:`Observations` per block (the selected rows and columns), :meth:`subset` and :meth:`columns` select
    without reading, :meth:`to_memory` concatenates the selection.
    The temporary folder is removed when the last view of it is gone. The albedo factor must be known per image
    (renders); the per-person rule needs all of a person's images at once.

    Example:
        >>> I = np.arange(12, dtype=np.float32).reshape(4, 3)
        >>> ob = ObservationBlocks.from_blocks([I[:3], I[3:]], np.zeros((4, 9)), np.array(list("aabb")),
        ...                                    np.zeros(4, bool), np.zeros((4, 3)), albedo=np.ones(4))
        >>> [b.intensities.shape for b in ob.subset(np.array([0, 1, 3])).columns(np.array([2])).blocks()]
        [(2, 1), (1, 1)]
    """

    def __init__(self, files: list[Path], starts: np.ndarray, lights: np.ndarray, person: np.ndarray,
                 frontal: np.ndarray, directions: np.ndarray, names: list[str], albedo: np.ndarray,
                 num_columns: int, rows: np.ndarray | None = None, cols: np.ndarray | None = None,
                 owner: object = None) -> None:
        if albedo is None:
            raise ValueError("ObservationBlocks need the per-image albedo factor (the per-person rule needs all of "
                             "a person's images at once)")
        self._files, self._starts = files, np.asarray(starts)
        self._lights, self._person, self._frontal = lights, np.asarray(person), np.asarray(frontal, bool)
        self._dirs, self._names, self._albedo = directions, names, np.asarray(albedo, np.float64)
        self._ncols = int(num_columns)
        self.rows = np.arange(int(self._starts[-1])) if rows is None else np.asarray(rows, np.int64)
        self.cols = cols
        self._owner = owner

    @classmethod
    def from_blocks(cls, blocks, lights, person, frontal, directions, names=None, albedo=None,
                    folder: str | None = None) -> "ObservationBlocks":
        """Write the intensity blocks (each (n_b, J)) to a temporary folder (under ``folder``) and wrap them."""
        tmp = Path(tempfile.mkdtemp(prefix="facelight-samples-", dir=folder))

        class _Owner:  # removes the folder when the last view holding it is gone
            pass

        owner = _Owner()
        weakref.finalize(owner, shutil.rmtree, str(tmp), True)
        files, starts, J = [], [0], None
        for k, b in enumerate(blocks):
            b = np.asarray(b, np.float32)
            J = b.shape[1] if J is None else J
            if b.ndim != 2 or b.shape[1] != J:
                raise ValueError(f"block {k} is {b.shape}, expected (n, {J})")
            f = tmp / f"block_{k:05d}.npy"
            np.save(f, b)
            files.append(f)
            starts.append(starts[-1] + len(b))
        if J is None:
            raise ValueError("no blocks")
        n = starts[-1]
        names = list(names) if names else [f"image_{i}" for i in range(n)]
        return cls(files, np.array(starts), np.asarray(lights, np.float64), person, frontal,
                   np.asarray(directions, np.float64), names, albedo, J, owner=owner)

    def _view(self, rows: np.ndarray, cols: np.ndarray | None) -> "ObservationBlocks":
        return ObservationBlocks(self._files, self._starts, self._lights, self._person, self._frontal, self._dirs,
                                 self._names, self._albedo, self._ncols, rows, cols, self._owner)

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def num_columns(self) -> int:
        return self._ncols if self.cols is None else len(self.cols)

    @property
    def person(self) -> np.ndarray:
        """(N,) person label of each selected image."""
        return self._person[self.rows]

    @property
    def directions(self) -> np.ndarray:
        """(N, 3) unit true light direction of each selected image."""
        return self._dirs[self.rows]

    def subset(self, idx: np.ndarray) -> "ObservationBlocks":
        """The selected images: ``idx`` a (N,) boolean mask or (n,) indices over this view's N images."""
        return self._view(self.rows[np.asarray(idx)], self.cols)

    def columns(self, cols: np.ndarray) -> "ObservationBlocks":
        """The selected positions: ``cols`` (J,) int indices over this view's columns."""
        cols = np.asarray(cols)
        return self._view(self.rows, cols if self.cols is None else self.cols[cols])

    def blocks(self, rows: np.ndarray | None = None) -> Iterator[Observations]:
        """One :class:`Observations` per block that holds selected images (of ``rows``: (n,) sorted global
        indices, default this view's), in index order."""
        rows = self.rows if rows is None else rows
        order = np.argsort(rows, kind="stable")
        rows = rows[order]
        if not np.array_equal(order, np.arange(len(order))):
            raise ValueError("ObservationBlocks: images must be selected in index order")
        cut = np.searchsorted(rows, self._starts)
        for k, f in enumerate(self._files):
            r = rows[cut[k]:cut[k + 1]]
            if not len(r):
                continue
            I = np.load(f)[r - self._starts[k]]
            if self.cols is not None:
                I = I[:, self.cols]
            yield Observations(I, self._lights[r], self._person[r], self._frontal[r], self._dirs[r],
                               [self._names[i] for i in r], self._albedo[r])

    def to_memory(self) -> Observations:
        """All selected images as one in-memory :class:`Observations`."""
        parts = list(self.blocks())
        if not parts:
            return Observations(np.zeros((0, self.num_columns), np.float32), self._lights[:0], self._person[:0],
                                self._frontal[:0], self._dirs[:0], [], self._albedo[:0])
        return Observations(np.concatenate([p.intensities for p in parts]),
                            np.concatenate([p.lights for p in parts]), np.concatenate([p.person for p in parts]),
                            np.concatenate([p.frontal for p in parts]), np.concatenate([p.directions for p in parts]),
                            [n for p in parts for n in p.names], np.concatenate([p.albedo for p in parts]))


def iter_blocks(obs: "Observations | ObservationBlocks") -> Iterator[Observations]:
    """The blocks of ``obs``: itself when it is in memory."""
    if isinstance(obs, ObservationBlocks):
        yield from obs.blocks()
    else:
        yield obs


def num_columns(obs: "Observations | ObservationBlocks") -> int:
    return obs.num_columns if isinstance(obs, ObservationBlocks) else obs.intensities.shape[1]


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

    ``obs`` must hold the dense ``positions``' intensities (same column order): in memory, or
    :class:`ObservationBlocks` read one block at a time (three passes: the normal equations of every candidate,
    their fit residuals for the selection, the noise level), so memory does not grow with the number of images.
    """
    if num_columns(obs) != len(positions):
        raise ValueError(f"observations have {num_columns(obs)} positions, candidates {len(positions)}")
    K = (opts.degree + 1) ** 2
    # pass 1, block by block (one block when obs is in memory): the normal equations of every candidate's RTF
    ne = RTFNormalEquations(len(positions), K)
    n_ok, persons = 0, set()
    for blk in iter_blocks(obs):
        In, ok = normalised(blk, opts.black_level)
        ne.add(In[ok], blk.lights[ok][:, :K])
        n_ok += int(ok.sum())
        persons.update(map(str, np.unique(blk.person[ok])))
    # positions observed in too few images cannot be fitted: drop them first
    seen = ne.count >= max(3 * K, 10)
    cand = np.flatnonzero(seen)
    T_dense = ne.solve(opts.ridge_fit, cand)
    # pass 2: each candidate's relative RMS fit residual (light.rtf.position_reliability, block by block)
    rss = np.zeros(len(cand))
    for blk in iter_blocks(obs):
        In, ok = normalised(blk, opts.black_level)
        r = (blk.lights[ok][:, :K] @ T_dense.T - In[ok][:, cand]) ** 2
        rss += np.where(np.isfinite(r), r, 0.0).sum(0)
    n_obs = np.maximum(ne.count[cand], 1)
    score = np.sqrt(rss / n_obs) / np.maximum(np.sqrt(ne.sum_sq[cand] / n_obs), 1e-9)
    # positions seen in few training images (e.g. above most crops) look reliable only because little was
    # asked of them, and will mostly be missing at run time too: rank them after the well-covered ones
    coverage = ne.count[cand] / max(n_ok, 1)
    score = np.where(coverage >= 0.8, score, score.max() + 1.0 + (1.0 - coverage))
    sel = select_positions(score, opts.num_points)
    keep = cand[sel]
    T = T_dense[sel]  # each position's fit uses only its own observations: the rows of the dense fit
    pos = positions.subset(keep)
    settings = EstimatorSettings(**asdict(opts.settings))
    settings.black_level = opts.black_level
    if opts.calibrate_noise:
        # pass 3, noise level: residual RMS of the true light explaining each training image (median-normalised)
        rms = []
        res_sq, res_n = np.zeros(len(keep)), np.zeros(len(keep))
        for blk in iter_blocks(obs):
            _, ok = normalised(blk, opts.black_level)
            Ik = blk.intensities[ok][:, keep].astype(np.float64)
            pred = blk.lights[ok][:, :K] @ T.T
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
                res_sq[v] += (s * p - y) ** 2
                res_n[v] += 1
        if rms:
            settings.noise_sigma = float(max(np.median(rms), 1e-3))
        if opts.weight_positions:
            var = np.where(res_n > 0, res_sq / np.maximum(res_n, 1), np.nan)
            var = np.maximum(var, np.nanmedian(var) * 0.1)
            pw = 1.0 / var
            position_weights = pw / pw.mean()
    settings.validate()
    if not (opts.calibrate_noise and opts.weight_positions):
        position_weights = None
    m = dict(meta or {})
    m["columns"] = [int(k) for k in keep]
    m.setdefault("training_images", n_ok)
    m.setdefault("training_persons", sorted(persons))
    return FaceLightModel(pos, T, settings, gamma, footprint, m, position_weights)


def evaluate_observations(model: FaceLightModel, obs: "Observations | ObservationBlocks",
                          cols: np.ndarray | None = None) -> dict:
    """Run ``model``'s estimator on pre-sampled observations (columns = the model's positions, ``cols`` (J,) int
    picks them from the candidates), block by block. Returns ``angle`` (N,) direction error in degrees (NaN where
    flagged), ``flagged`` (N,) bool, ``models`` (N,) the light model each estimate chose, ``ambient_share``
    (N,) (:func:`facelight_torch.light.core.ambient_share`, 1 where flagged) and ``direction`` (N, 3) the
    reported directions."""
    est = model.estimator
    parts = []  # scored block by block: no block's estimates outlive it
    for blk in iter_blocks(obs):
        I = blk.intensities if cols is None else blk.intensities[:, cols]
        parts.append(score_estimates([est.estimate(I[i]) for i in range(len(I))], blk.directions))
    if not parts:
        return score_estimates([], np.zeros((0, 3)))
    return {k: sum((p[k] for p in parts), []) if k == "models" else np.concatenate([p[k] for p in parts])
            for k in parts[0]}


def score_estimates(results: list, directions: np.ndarray) -> dict:
    """The fields of :func:`evaluate_observations` for estimates ``results`` (N,) against true directions
    ``directions`` (N, 3) (NaN angle where an estimate is unusable)."""
    return {"angle": np.array([float(angle_deg(r.direction, d)) if r.usable else np.nan
                               for r, d in zip(results, directions)], np.float64),
            "flagged": np.array([not r.usable for r in results], bool), "models": [r.model for r in results],
            "ambient_share": np.array([r.ambient_share for r in results], np.float64),
            "direction": np.array([r.direction for r in results], np.float64).reshape(-1, 3)}


def directionless_direction(model: FaceLightModel, obs: "Observations | ObservationBlocks",
                            cols: np.ndarray | None = None, min_images: int = 3) -> list[float] | None:
    """The direction a model reports for a face that is nearly all ambient: the mean true light direction (N, 3)
    of the training images ``obs`` whose estimate by ``model`` has ``ambient_share >= DIRECTIONLESS_SHARE``
    (``cols`` picks the model's positions from the candidates, as in :func:`evaluate_observations`).

    Such a face shows that the light does not reach the sampled positions: on Yale B it is lit from behind or
    straight above (the mean is up and behind, about (0.1, 0.75, -0.65) in the head frame), and the fitted
    light's own direction is 84-157 deg off. Returns the unit (3,) direction as a list, or None when fewer than
    ``min_images`` training images are nearly all ambient (the model then reports the fitted direction).
    ``model`` must not have the setting yet (its estimates would report it).
    """
    from facelight_torch.light.core import DIRECTIONLESS_SHARE

    if model.settings.directionless_direction is not None:
        raise ValueError("directionless_direction: the model already has one (fit it from the plain estimates)")
    r = evaluate_observations(model, obs, cols)
    sel = ~r["flagged"] & (r["ambient_share"] >= DIRECTIONLESS_SHARE)
    if int(sel.sum()) < min_images:
        return None
    dirs = np.concatenate([b.directions for b in iter_blocks(obs)])[sel]
    m = dirs.mean(0)
    n = float(np.linalg.norm(m))
    return [float(v) for v in m / n] if n > 1e-6 else None
