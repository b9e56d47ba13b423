"""Online light estimation: solve ``T E = I`` for the light E from one face's J sample intensities.

Every solver works in the metric of the (weighted) normal equations: with ``G = T^T W T``, ``b = T^T W I`` and
``c = I^T W I`` the squared residual of any light E is ``E^T G E - 2 b^T E + c``, so a model with few
parameters is fitted without touching the J rows again.

Solvers (``solver=``):

- ``"ls"``: plain least squares (the paper's online step).
- ``"ridge"``: Tikhonov-regularised least squares, stronger on higher bands (``lambda * (1 + l (l + 1))``).
- ``"nonneg"``: non-negative light: ambient plus a non-negative combination of directional lights on a cone
  of directions (NNLS in the G metric).
- ``"single"``: ambient plus one directional light (the LS solution projected onto single-light SH vectors),
  global search over directions on the whole sphere plus local refinement; both amplitudes >= 0.
- ``"double"``: ambient plus two directional lights.
- ``"sh1"`` / ``"sh2"``: full SH of degree 1 / 2 (lightly regularised).
- ``"auto"``: per-frame model choice. Default (``choice_rule="broad"``): the single light, replaced by the broad
  ``smooth`` light (every coefficient, strongly ridge-regularised) when the single light is partly ambient
  (ambient share >= ``choice_broad_share``), the two lights agree on the direction (within
  ``choice_broad_agree_deg``), the single light's residual RMS is at most ``choice_broad_max_rms`` and the smooth
  light's RSS is at most ``choice_broad_ratio`` times the single light's: one broad lobe, an environment, whose spread the smooth light renders better. Where the two
  disagree the light is a lamp from the side or behind (its strength is what the smooth light smears), and a
  large residual is a hard light whose shading the RTFs miss. A residual alone cannot choose: on faces the
  RTFs were not fitted on, the true light fits the samples worse than the single light (reports/bench/
  hard_cases.md). Costs the compiled single light, plus one cached linear solve on mostly-ambient frames.
  ``choice_rule="ratio"``: the single light, replaced by the ridge fit when the single light's residual is more
  than ``choice_ratio`` times the ridge residual. ``choice_rule="criterion"``: among ambient, single, double, sh1,
  sh2 and nonneg by an information criterion ``RSS / sigma^2 + penalty * k * log(J)``, sigma^2 the frame's own
  noise level (the residual of the full linear fit; ``choice_noise="calibrated"`` uses the training residual), k
  the model's parameters (nonneg: 1 + 3 per active light): model only what the scene needs.
  ``choice_rule="diffuse"``: the broad rule without the direction and residual tests.

``robust=True`` adds iteratively reweighted least squares (Tukey biweight on residuals scaled by their MAD):
positions that disagree (beard, hair, glasses, occlusion, specular highlights) are down-weighted.

Intensities are normalised by their median before solving (the light is found up to the person's albedo);
the returned ``sh`` is scaled back so that ``T @ sh`` reproduces the observed intensities. A face whose
positions are nearly all black, or with too few valid positions, is flagged unusable and not estimated.

Example:
    >>> from facelight_torch.light.sh import sh_basis_np
    >>> light = sh_basis_np(np.array([0.0, 0.0, 1.0]), 4); light[0] += 0.3     # ambient + a light from +z
    >>> est = LightEstimator(T, solver="single")
    >>> I = T @ light; I *= 0.5 / np.median(I)                                # (J,) grey intensities
    >>> r = est.estimate(I)            # intensities (J,) or (J, 3)
    >>> bool(r.usable), bool(r.direction[2] > 0.999), r.sh.shape
    (True, True, (1, 25))
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from facelight_torch.errors import ConfigError, InputError
from facelight_torch.light.core import (C1, LUMA, STATUS, STATUS_NUMERICAL, STATUS_OK, STATUS_TOO_DARK,
                                        STATUS_TOO_FEW, Y00, Estimate, dominant_direction,
                                        with_directionless_prior)
from facelight_torch.light.sh_numpy import degree_of, fibonacci_sphere_np, sh_basis_np

__all__ = ["LightEstimator", "Estimate", "SOLVERS", "MODELS", "EstimatorSettings"]

SOLVERS = ("ls", "ridge", "nonneg", "single", "double", "sh1", "sh2", "smooth", "lobes", "auto")
MODELS = ("ambient", "single", "double", "sh1", "sh2", "nonneg")


@dataclass
class EstimatorSettings:
    """Numerical settings of :class:`LightEstimator` (stored with a model).

    Example:
        >>> EstimatorSettings(solver="auto").validate()
        >>> EstimatorSettings(solver="magic").validate()
        Traceback (most recent call last):
        ...
        facelight_torch.errors.ConfigError: solver must be one of (...), got 'magic'
    """

    solver: str = "single"
    robust: bool = False
    ridge: float = 0.05
    noise_sigma: float = 0.05  # residual RMS of a correct model, in median-normalised units
    penalty: float = 10.0  # multiplier of the k log J term (Yale B CV, frame noise: 1 -> 10.7, 3 -> 10.1, 10 -> 8.9 deg)
    directions: int = 512  # global search grid for directional models (x fine_factor finer for the refinement)
    cone_directions: int = 256  # NNLS cone
    black_level: float = 0.035  # 98th percentile of the intensities (0..1) below this -> unusable
    saturation: float = 0.985  # intensities at or above are treated as missing (clipped)
    min_valid_fraction: float = 0.25
    robust_iterations: int = 4
    choice_noise: str = "frame"  # auto: the criterion's noise level, "frame" (its own residual) or "calibrated"
    # auto: "ratio" (default): walk choice_models from simple to rich, a richer model replaces the current one when
    # the current residual is more than choice_ratio x its residual (tuned on the whole-light score of an
    # independent render set, apps/lightscore.py); "criterion": the information criterion over MODELS;
    # "diffuse": the smooth light when the single light's fit is mostly ambient (ambient share >= choice_diffuse)
    # and the smooth light's residual is at most choice_ratio x the single light's, else the single light
    # "broad" (default): the smooth light when the single light's ambient share is >= choice_broad_share, the two
    # agree on the direction (choice_broad_agree_deg), the single light's residual RMS (median-normalised units)
    # is <= choice_broad_max_rms and the smooth light's RSS is <= choice_broad_ratio x the single light's (tuned on
    # the whole-light score of independent render sets, apps/lightscore.py seeds 1 and 2, 80 scenes per kind;
    # tested on seeds 0 and 3: reports/bench/hard_cases.md)
    choice_rule: str = "broad"
    choice_models: str = "single,ridge"
    choice_ratio: float = 1.2
    choice_diffuse: float = 0.53
    # (h16e, issue 13: re-tuned with the lobes model on apps/lightscore.py seeds 1 + 2, tested on 0, 3, 4; the
    # earlier rule with the smooth model was share 0.3, agree 15 deg, rms 0.35, ratio 1.44)
    choice_broad_share: float = 0.2
    choice_broad_agree_deg: float = 30.0
    choice_broad_max_rms: float = 0.4
    choice_broad_ratio: float = 1.25
    # a second, looser test for frames the single light fits closely: switched also when the share is >=
    # choice_broad2_share, the single light's residual RMS <= choice_broad2_max_rms, the lobes light's RSS <=
    # choice_broad2_ratio x the single light's and the directions agree within choice_broad2_agree_deg (an
    # environment the RTFs explain well; tuned on lightscore seeds 1 + 2 like the first test)
    choice_broad2_share: float = 0.5
    choice_broad2_max_rms: float = 0.2
    choice_broad2_ratio: float = 1.4
    choice_broad2_agree_deg: float = 20.0
    # the broad light the broad rule switches to: "lobes" (default) or "smooth" (the earlier rule's)
    choice_broad_model: str = "lobes"
    # the direction, intensity and ambient an estimate of the broad rule reports: "single" (default: the single
    # light's, which auto always fits and whose ambient share DIRECTIONLESS_SHARE was calibrated on; only sh is the
    # broad light) or "model" (the broad light's own dominant direction, as before)
    choice_broad_direction: str = "single"
    # the "smooth" model (an environment: every coefficient, strongly ridge-regularised, lambda * (1 + l (l + 1))
    # relative to the metric's mean diagonal); auto can choose it (choice_models, choice_rule "diffuse")
    smooth_ridge: float = 0.5
    # the "lobes" model: every coefficient, ridge-regularised by the inverse covariance of a light made of broad
    # von Mises-Fisher lobes exp(kappa (w . mu - 1)) spread evenly over the sphere: band l weighted by
    # (i_0(kappa) / i_l(kappa))^2 (modified spherical Bessel functions; the lobes' Funk-Hecke coefficients), lambda
    # relative to the metric's mean diagonal. Nearly no penalty on bands 0 and 1, strong on 2, bands >= 3 off:
    # the linear (cached) form of a non-negative fit of broad lobes (tuned on lightscore seeds 1 + 2, environments)
    lobe_kappa: float = 0.75
    lobe_ridge: float = 0.04
    # the lobes light's known bias on environment-lit faces, subtracted from its output: per channel
    # E[1:4] -= lobe_offset * E[0] (band 1 over band 0, basis order y, z, x); fitted on the training renderer's
    # environment-only faces by train/broad_offset.py (the mean of estimate minus truth); None = no correction.
    # The broad rule's tests use the uncorrected fit (they compare residuals)
    lobe_offset: Optional[list[float]] = None
    # the (3,) head-frame direction reported for an estimate that is nearly all ambient (light.core.
    # with_directionless_prior; fitted by train.fit.directionless_direction from the training lights); None = the
    # fitted light's own direction
    directionless_direction: Optional[list[float]] = None
    # directional models search only light directions the face responds to: the RMS over the positions of the
    # model's intensities T Y(d) under a unit light from d must be at least this fraction of the largest over the
    # sphere (a light the transfer says reaches no position, e.g. from behind the head, cannot be told from
    # ambient light); 0 (default): the whole sphere
    min_light_response: float = 0.0
    # the local refinement's grid has fine_factor x directions directions (spacing sqrt(4 pi / (16 x 512)) = 2.2 deg
    # by default); the refinement searches those within 1.25 coarse spacings of the coarse winner, so its cost
    # grows with the factor; every path (compiled, torch, ONNX) takes the grid from LightEstimator
    fine_factor: int = 16
    # single light, numpy path only (the fused frame kernel then falls back to sampling + solve; torch and ONNX
    # refuse it): after the grid search, the objective of the refinement grid's directions near the winner is fitted
    # by a quadratic on the tangent plane and the light is solved at its minimum (sub-grid direction); False = off
    polish: bool = False
    # FaceLightModel.estimate_image only (per-image landmarks): when the model has a landmark pull
    # (face/landmark_pull.py, fitted by facelight train), estimate, remove the estimated light's pull on the
    # landmarks and estimate again from the corrected landmarks; False (or a model without a pull): one pass. The
    # solvers themselves ignore it (they see intensities, not landmarks)
    landmark_pull: bool = True

    def validate(self) -> None:
        """Raise :class:`~facelight_torch.errors.ConfigError` naming the first bad field."""
        if self.solver not in SOLVERS:
            raise ConfigError(f"solver must be one of {SOLVERS}, got {self.solver!r}")
        for name in ("ridge", "noise_sigma", "penalty", "black_level", "min_valid_fraction", "smooth_ridge",
                     "lobe_ridge"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {v!r}")
        if self.noise_sigma <= 0:
            raise ConfigError(f"noise_sigma must be > 0, got {self.noise_sigma}")
        if not 0 < self.saturation <= 1:
            raise ConfigError(f"saturation must be in (0, 1], got {self.saturation}")
        if self.directions < 16 or self.cone_directions < 8:
            raise ConfigError("directions must be >= 16 and cone_directions >= 8")
        if not 4 <= self.fine_factor <= 1024:
            raise ConfigError(f"fine_factor must be in 4..1024, got {self.fine_factor!r}")
        if self.choice_noise not in ("calibrated", "frame"):
            raise ConfigError(f"choice_noise must be 'calibrated' or 'frame', got {self.choice_noise!r}")
        if self.robust_iterations < 1:
            raise ConfigError("robust_iterations must be >= 1")
        if self.choice_rule not in ("broad", "ratio", "criterion", "diffuse"):
            raise ConfigError(f"choice_rule must be 'broad', 'ratio', 'criterion' or 'diffuse', got "
                              f"{self.choice_rule!r}")
        for name in ("choice_broad_agree_deg", "choice_broad_max_rms", "choice_broad_ratio", "choice_broad_share",
                     "choice_broad2_agree_deg", "choice_broad2_max_rms", "choice_broad2_ratio", "choice_broad2_share"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a finite number > 0, got {v!r}")
        if self.choice_broad_model not in ("lobes", "smooth"):
            raise ConfigError(f"choice_broad_model must be 'lobes' or 'smooth', got {self.choice_broad_model!r}")
        if self.choice_broad_direction not in ("single", "model"):
            raise ConfigError(f"choice_broad_direction must be 'single' or 'model', got "
                              f"{self.choice_broad_direction!r}")
        if not (math.isfinite(self.lobe_kappa) and 0 < self.lobe_kappa <= 50):
            raise ConfigError(f"lobe_kappa must be in (0, 50], got {self.lobe_kappa!r}")
        if not 0 <= self.choice_diffuse <= 1:
            raise ConfigError(f"choice_diffuse must be in [0, 1], got {self.choice_diffuse!r}")
        lo = self.lobe_offset
        if lo is not None:
            v = np.asarray(lo, np.float64)
            if v.shape != (3,) or not np.isfinite(v).all() or not np.abs(v).max() < 2:
                raise ConfigError(f"lobe_offset must be None or 3 finite numbers in (-2, 2), got {lo!r}")
        dd = self.directionless_direction
        if dd is not None:
            v = np.asarray(dd, np.float64)
            if v.shape != (3,) or not np.isfinite(v).all() or not np.linalg.norm(v) > 0:
                raise ConfigError(f"directionless_direction must be None or 3 finite numbers, not all 0, got {dd!r}")
        cm = self.choice_models.split(",")
        if not cm or any(m not in MODELS + ("ridge", "smooth", "lobes") for m in cm):
            raise ConfigError(f"choice_models must be comma-separated of {MODELS + ('ridge', 'smooth', 'lobes')}, got "
                             f"{self.choice_models!r}")
        if not (math.isfinite(self.min_light_response) and 0 <= self.min_light_response < 1):
            raise ConfigError(f"min_light_response must be in [0, 1), got {self.min_light_response!r}")
        if not (math.isfinite(self.choice_ratio) and self.choice_ratio >= 1):
            raise ConfigError(f"choice_ratio must be a finite number >= 1, got {self.choice_ratio!r}")


class LightEstimator:
    """Solve ``T E = I`` per frame (see the module docstring for the solvers).

    Args:
        T: (J, K) RTF matrix (K = (L + 1)^2, L >= 1).
        settings: :class:`EstimatorSettings`; keyword arguments override its fields.
        position_weights: optional (J,) per-position prior weights >= 0 (inverse noise variance).

    Example (``T`` a model's (J, K) RTFs):
        >>> est = LightEstimator(T, solver="single", directions=64)
        >>> (est.J, est.K) == T.shape, est.compiled_auto
        (True, False)
        >>> LightEstimator(T[:, :8])
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: 8 is not a number of SH coefficients (must be (L+1)^2: 1, 4, 9, 16, 25, ...)
    """

    def __init__(self, T: np.ndarray, settings: EstimatorSettings | None = None,
                 position_weights: np.ndarray | None = None, **overrides) -> None:
        T = np.asarray(T, np.float64)
        if T.ndim != 2:
            raise InputError(f"T must be (J, K), got {T.shape}")
        self.degree = degree_of(T.shape[1])
        if self.degree < 1:
            raise InputError("T must have at least degree 1 (K >= 4) to estimate a direction")
        if not np.isfinite(T).all():
            raise InputError("T must be finite")
        s = settings or EstimatorSettings()
        if overrides:
            s = EstimatorSettings(**{**s.__dict__, **overrides})
        s.validate()
        self.settings = s
        self.J, self.K = T.shape
        # per-position prior weights (inverse noise variance from training): whiten rows once here
        if position_weights is None:
            self.sqrt_p = np.ones(self.J)
        else:
            pw = np.asarray(position_weights, np.float64)
            if pw.shape != (self.J,) or not np.isfinite(pw).all() or (pw < 0).any():
                raise InputError(f"position_weights must be (J,) = ({self.J},) finite and >= 0")
            self.sqrt_p = np.sqrt(pw / max(pw.mean(), 1e-300))
        self._unit_weights = bool((self.sqrt_p == 1.0).all())
        self.T_raw = T
        T = T * self.sqrt_p[:, None]
        self.T = T
        L = self.degree
        self.band = np.array([l for l in range(L + 1) for _ in range(2 * l + 1)])
        self.ridge_diag = 1.0 + self.band * (self.band + 1.0)
        self.lobe_diag = lobe_band_weights(s.lobe_kappa, L)[self.band]
        #: (K, K) the lobes light's output correction ``E' = E @ lobe_correction`` (rows = lights), identity when
        #: ``lobe_offset`` is None
        self.lobe_correction = np.eye(self.K)
        if s.lobe_offset is not None:
            self.lobe_correction[0, 1:4] = -np.asarray(s.lobe_offset, np.float64)
        dirs = fibonacci_sphere_np(s.directions)
        fine = fibonacci_sphere_np(s.fine_factor * s.directions)
        if s.min_light_response > 0:
            dirs, fine = self._seen_directions(dirs, fine, s.min_light_response)
        self.dirs = dirs
        self.Ydirs = sh_basis_np(dirs, L)  # (D, K)
        cone = fibonacci_sphere_np(s.cone_directions)
        self.Ycone = sh_basis_np(cone, L)
        self.spacing = math.sqrt(4 * math.pi / s.directions)
        # fine grid for the local refinement: for every coarse direction, the fine directions around it
        self.fine_dirs = fine
        self.Yfine = sh_basis_np(fine, L)
        cosr = math.cos(1.25 * self.spacing)
        nb = [np.flatnonzero(fine @ d >= cosr) for d in dirs]
        n_max = max(len(n) for n in nb)
        self.fine_nb = np.stack([np.resize(n, n_max) for n in nb])  # (D, n_max), padded by repetition
        self.e0 = np.zeros(self.K)
        self.e0[0] = 1.0
        # cache for the all-valid, unweighted case
        self._G_full = T.T @ T
        self._YG_full = self.Ydirs @ self._G_full
        self._yGy_full = np.einsum("dk,dk->d", self._YG_full, self.Ydirs)
        self._YG0_full = np.ascontiguousarray(self._YG_full[:, 0])
        YGf = self.Yfine @ self._G_full  # the same terms on the fine grid, for all-valid frames
        self._YG0_fine = np.ascontiguousarray(YGf[:, 0])
        self._yGy_fine = np.einsum("dk,dk->d", YGf, self.Yfine)
        # the coarse grid's 2x2 terms for the full metric (the compiled search divides by nothing per direction)
        g00 = float(self._G_full[0, 0])
        self._inv_det_full = 1.0 / np.maximum(g00 * self._yGy_full - self._YG0_full ** 2, 1e-300)
        self._inv_yy_full = 1.0 / np.maximum(self._yGy_full, 1e-300)
        self._lam_ref = self._info(self._G_full)
        self._linear_cache: dict = {}
        self._Tt = np.ascontiguousarray(T.T)
        #: the default solver runs as one compiled call; False runs the generic path (the one robust=True uses);
        #: both are checked against :func:`facelight_torch.light.reference.reference_single`
        self.use_kernel = True

    # ------------------------------------------------------------------ helpers
    def _seen_directions(self, dirs: np.ndarray, fine: np.ndarray, min_response: float
                         ) -> tuple[np.ndarray, np.ndarray]:
        """The coarse (D, 3) and fine (F, 3) candidate directions whose response (RMS over the positions of
        ``T_raw Y(d)``) is at least ``min_response`` x the largest on the fine grid
        (``EstimatorSettings.min_light_response``); every kept coarse direction keeps its nearest fine one."""
        def response(d: np.ndarray) -> np.ndarray:
            return np.sqrt(np.mean((sh_basis_np(d, self.degree) @ self.T_raw.T) ** 2, axis=1))

        r_fine = response(fine)
        cut = min_response * float(r_fine.max())
        keep = response(dirs) >= cut
        if keep.sum() < 2:
            raise ConfigError(f"min_light_response={min_response}: only {int(keep.sum())} of {len(dirs)} light "
                              f"directions left; lower it")
        keep_fine = r_fine >= cut
        keep_fine[np.argmax(dirs[keep] @ fine.T, axis=1)] = True  # the refinement around every kept direction
        return dirs[keep], fine[keep_fine]

    @staticmethod
    def _info(G: np.ndarray) -> float:
        # information about the first-order (direction) part: smallest eigenvalue of its Schur complement
        A = G[1:4, 1:4]
        return float(max(np.linalg.eigvalsh(A)[0], 0.0))

    def _grid_terms(self, G: np.ndarray, full) -> tuple[np.ndarray, np.ndarray]:
        """``Y G`` column 0 and ``diag(Y G Y^T)`` on the coarse grid.

        ``full`` is True (all positions, cached), False (recompute) or the (n, K) rows removed from the full
        set (a cheap low-rank downdate).
        """
        if full is True:
            return self._YG_full, self._yGy_full
        if full is not False:
            Tb = full
            P = self.Ydirs @ Tb.T  # (D, n)
            YG0 = self._YG_full[:, 0] - P @ Tb[:, 0]
            return YG0[:, None], self._yGy_full - np.einsum("dn,dn->d", P, P)
        YG = self.Ydirs @ G
        return YG, np.einsum("dk,dk->d", YG, self.Ydirs)

    def _fit_single(self, G: np.ndarray, b: np.ndarray, full) -> tuple[np.ndarray, float]:
        """Ambient + one directional light, both >= 0 (compiled grid search). Returns (E, objective without c)."""
        from facelight_torch.light import kernels

        exact_coarse = full is True or full is False
        b_coarse, g00_coarse = b, float(G[0, 0])
        if full is True:
            YG0, yGy = self._YG0_full, self._yGy_full
        elif full is not False:
            # nearly all (<= J/8 missing) positions valid: the coarse search uses the cached full metric with the
            # missing rows imputed from a regularised linear fit (one EM step), to find the basin; the fine search
            # around it uses the exact (downdated) metric G
            Tb = full
            E0 = np.linalg.solve(G + 1e-3 * np.trace(G) / self.K * np.diag(self.ridge_diag), b)
            b_coarse = b + Tb.T @ (Tb @ E0)
            YG0, yGy, g00_coarse = self._YG0_full, self._yGy_full, float(self._G_full[0, 0])
        else:
            YG = self.Ydirs @ G
            YG0, yGy = np.ascontiguousarray(YG[:, 0]), np.einsum("dk,dk->d", YG, self.Ydirs)
        G = np.ascontiguousarray(G)
        b = np.ascontiguousarray(b, dtype=np.float64)
        best, f, a, s = kernels.grid_single(self.Ydirs, YG0, yGy, np.ascontiguousarray(b_coarse), g00_coarse)
        y = self.Ydirs[best]
        if not exact_coarse:  # re-score the coarse winner in the exact metric
            f, a, s = kernels.fine_single(self.Ydirs, np.array([best]), G, b)[1:]
        if s > 0 or not exact_coarse:
            n, fc, ac, sc = kernels.fine_single(self.Yfine, self.fine_nb[best], G, b)
            if fc < f:
                f, a, s, y = fc, ac, sc, self.Yfine[n]
        return a * self.e0 + s * y, float(f)

    @staticmethod
    def _solve2(g00, g0y, yy, b0, yb):
        """Vectorised min over (a, s) >= 0 of [a s] M [a s]^T - 2 [b0 yb].[a s], M = [[g00, g0y], [g0y, yy]].

        At an optimum the objective equals ``-(rhs . x)``; returns (None, objective, a, s) per direction.
        """
        tiny = 1e-300
        det = np.maximum(g00 * yy - g0y * g0y, tiny)
        a = (yy * b0 - g0y * yb) / det
        s = (g00 * yb - g0y * b0) / det
        f = -(a * b0 + s * yb)
        feas = (a >= 0) & (s >= 0)
        # on the boundary: light only (a = 0) or ambient only (s = 0)
        s_only = np.maximum(yb, 0.0) / np.maximum(yy, tiny)
        f_s = -s_only * yb
        a_only = np.maximum(b0, 0.0) / max(g00, tiny)
        f_a = -a_only * b0
        use_s = f_s <= f_a
        f_b = np.where(use_s, f_s, f_a)
        a_b = np.where(use_s, 0.0, a_only)
        s_b = np.where(use_s, s_only, 0.0)
        return None, np.where(feas, f, f_b), np.where(feas, a, a_b), np.where(feas, s, s_b)

    def _fit_double(self, G: np.ndarray, b: np.ndarray, full: bool, E1: np.ndarray) -> tuple[np.ndarray, float]:
        """Ambient + two directional lights (greedy: the best second light given the first, then re-fit)."""
        d1 = _ol_dir(E1)
        if d1 is None:
            return E1, float(E1 @ G @ E1 - 2 * b @ E1)
        y1 = _lobe_of(E1)
        YG, yGy = self._grid_terms(G, full if full is True else False)
        # 3-parameter LS per candidate second direction: basis [e0, y1, y_d]
        B2 = np.stack([self.e0, y1], 1)  # (K, 2)
        M2 = B2.T @ G @ B2  # (2, 2)
        r2 = B2.T @ b
        cross = YG @ B2  # (D, 2)
        yb = self.Ydirs @ b
        D = len(self.dirs)
        M = np.zeros((D, 3, 3))
        M[:, :2, :2] = M2
        M[:, :2, 2] = cross
        M[:, 2, :2] = cross
        M[:, 2, 2] = yGy
        rhs = np.zeros((D, 3))
        rhs[:, :2] = r2
        rhs[:, 2] = yb
        M += 1e-10 * np.eye(3) * max(np.trace(M2), 1e-12)
        x = np.linalg.solve(M, rhs[..., None])[..., 0]
        f = np.einsum("di,dij,dj->d", x, M, x) - 2 * np.einsum("di,di->d", x, rhs)
        # far enough from the first light and all amplitudes >= 0
        sep = self.dirs @ d1 < math.cos(math.radians(25))
        ok = (x >= 0).all(1) & sep
        if not ok.any():
            return E1, float(E1 @ G @ E1 - 2 * b @ E1)
        f = np.where(ok, f, np.inf)
        i = int(np.argmin(f))
        E = x[i, 0] * self.e0 + x[i, 1] * y1 + x[i, 2] * self.Ydirs[i]
        return E, float(f[i])

    def _fit_nonneg(self, G: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
        E, f, _ = self._nonneg_solution(G, b)
        return E, f

    def _nonneg_solution(self, G: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float, int]:
        """Ambient + non-negative cone of lights: (E, objective without c, number of active directions)."""
        from scipy.optimize import nnls

        B = np.concatenate([self.e0[:, None], self.Ycone.T], 1)  # (K, 1 + D)
        w, V = np.linalg.eigh(G)
        w = np.maximum(w, 1e-12 * max(w[-1], 1e-300))
        R = (V * np.sqrt(w)).T  # G = R^T R
        target = (V / np.sqrt(w)).T @ b  # R^-T b
        x, _ = nnls(R @ B, target, maxiter=50 * B.shape[1])
        E = B @ x
        return E, float(E @ G @ E - 2 * b @ E), int((x[1:] > 0).sum())

    def _linear_solve(self, G: np.ndarray, R: np.ndarray, lam: float, kmax: int, full: bool = False,
                      lobes: bool = False) -> np.ndarray:
        """``(G_k + lam s diag(w))^-1 R_k`` for the first ``kmax`` coefficients (s = the mean diagonal of G_k, w =
        ``1 + l (l + 1)``, or the lobe weights when ``lobes``), R (K,) or (K, M); the inverse is cached for the
        all-valid metric (``full`` True)."""
        key = (lam, kmax, lobes)
        if full is True and key in self._linear_cache:
            return self._linear_cache[key] @ R[:kmax]
        Gs = G[:kmax, :kmax]
        scale = max(np.trace(Gs) / kmax, 1e-300)
        w = self.lobe_diag if lobes else self.ridge_diag
        A = Gs + (lam * scale) * np.diag(w[:kmax]) + 1e-12 * scale * np.eye(kmax)
        if full is True:
            self._linear_cache[key] = np.linalg.inv(A)
            return self._linear_cache[key] @ R[:kmax]
        return np.linalg.solve(A, R[:kmax])

    def _fit_linear(self, G: np.ndarray, b: np.ndarray, lam: float, kmax: int,
                    full: bool = False, lobes: bool = False) -> tuple[np.ndarray, float]:
        E = np.zeros(self.K)
        E[:kmax] = self._linear_solve(G, b, lam, kmax, full is True, lobes)
        return E, float(E @ G @ E - 2 * b @ E)

    def _fit(self, model: str, G: np.ndarray, b: np.ndarray, full: bool) -> tuple[np.ndarray, float]:
        s = self.settings
        if model == "ls":
            return self._fit_linear(G, b, 0.0, self.K, full)
        if model == "ridge":
            return self._fit_linear(G, b, s.ridge, self.K, full)
        if model == "smooth":
            return self._fit_linear(G, b, s.smooth_ridge, self.K, full)
        if model == "lobes":
            return self._fit_linear(G, b, s.lobe_ridge, self.K, full, lobes=True)
        if model == "sh1":
            return self._fit_linear(G, b, 1e-3, 4, full)
        if model == "sh2":
            return self._fit_linear(G, b, 1e-3, min(9, self.K), full)
        if model == "ambient":
            a = max(b[0] / G[0, 0], 0.0) if G[0, 0] > 0 else 0.0
            E = a * self.e0
            return E, float(E @ G @ E - 2 * b @ E)
        if model == "single":
            return self._fit_single(G, b, full)
        if model == "double":
            E1, _ = self._fit_single(G, b, full)
            return self._fit_double(G, b, full, E1)
        if model == "nonneg":
            return self._fit_nonneg(G, b)
        raise ValueError(f"unknown model {model!r}")

    _NPARAM = {"ambient": 1, "single": 4, "double": 7, "sh1": 4, "sh2": 9}

    def _choose(self, G, b, c, full, n_valid):
        s = self.settings
        if s.choice_rule == "ratio":
            return self._choose_ratio(G, b, c, full)
        if s.choice_rule in ("diffuse", "broad"):
            return self._choose_diffuse(G, b, c, full, n_valid)
        if s.choice_noise == "frame":
            # this frame's own noise level: what the most flexible linear model (all K coefficients) leaves
            Ef, ff = self._fit_linear(G, b, 1e-6, self.K, full)
            sig2 = max((ff + c) / max(n_valid - self.K, 1), 1e-4)
        else:
            sig2 = s.noise_sigma ** 2
        best = None
        E1 = None
        for m in MODELS:
            if m == "sh2" and self.K < 9:
                continue
            k = self._NPARAM.get(m, 0)
            if m == "double":
                if E1 is None:
                    E1, _ = self._fit_single(G, b, full)
                E, f = self._fit_double(G, b, full, E1)
            elif m == "nonneg":
                # ambient + a non-negative cone: 1 + 3 parameters (two angles, one amplitude) per active light
                E, f, n_act = self._nonneg_solution(G, b)
                k = min(1 + 3 * n_act, self.K)
            else:
                E, f = self._fit(m, G, b, full)
                if m == "single":
                    E1 = E
            rss = max(f + c, 0.0)
            score = rss / sig2 + s.penalty * k * math.log(max(n_valid, 2))
            if best is None or score < best[0]:
                best = (score, m, E, f)
        # an ambient-only choice has no direction of its own: the single light's is reported as the dominant one
        return best[1], best[2], best[3], (E1 if best[1] == "ambient" else best[2])

    def _choose_ratio(self, G, b, c, full):
        """``choice_rule="ratio"``: the first of ``choice_models`` unless a later one fits more than
        ``choice_ratio`` times better (residual ratio, scale-free); the single light gives the dominant
        direction of an ambient-only choice."""
        s = self.settings
        best_m, best_E, best_f, E1 = None, None, None, None
        for m in s.choice_models.split(","):
            if m == "sh2" and self.K < 9:
                continue
            E, f = self._fit(m, G, b, full)
            if m == "single":
                E1 = E
            if best_m is None or max(best_f + c, 0.0) > s.choice_ratio * max(f + c, 1e-300):
                best_m, best_E, best_f = m, E, f
        if best_m == "ambient" and E1 is None:
            E1, _ = self._fit_single(G, b, full)
        return best_m, best_E, best_f, (E1 if best_m == "ambient" else best_E)

    def _choose_diffuse(self, G, b, c, full, n_valid):
        """``choice_rule="broad"`` / ``"diffuse"``: the single light ``a e0 + s Y(d)``, replaced by the broad light
        (``choice_broad_model``; "diffuse": smooth) when its ambient share ``1 - Y00 s / a`` is at least
        ``choice_diffuse`` ("broad": ``choice_broad_share``) and the broad light fits at most ``choice_ratio``
        (``choice_broad_ratio``) times worse; "broad" also needs the two lights' directions within
        ``choice_broad_agree_deg`` and the single light's residual RMS at most ``choice_broad_max_rms``, or the
        second set of thresholds ``choice_broad2_*`` (:meth:`_prefer_broad`)."""
        s = self.settings
        E1, f1 = self._fit_single(G, b, full)
        if self._broad_share(E1) < self._share_threshold():
            return "single", E1, f1, E1
        m2 = self._broad_model()
        E2, f2 = self._fit(m2, G, b, full)
        if self._prefer_broad(E1, f1, E2, f2, c, n_valid):
            return m2, E2, f2, (E1 if self._broad_keeps_single_direction() else E2)
        return "single", E1, f1, E1

    def _broad_model(self) -> str:
        s = self.settings
        return s.choice_broad_model if s.choice_rule == "broad" else "smooth"

    def _broad_keeps_single_direction(self) -> bool:
        s = self.settings
        return s.choice_rule == "broad" and s.choice_broad_direction == "single"

    def _share_threshold(self) -> float:
        s = self.settings
        return min(s.choice_broad_share, s.choice_broad2_share) if s.choice_rule == "broad" else s.choice_diffuse

    @staticmethod
    def _broad_share(E1: np.ndarray) -> float:
        amp = float(np.linalg.norm(E1[1:4])) / C1  # s
        return 1.0 - Y00 * amp / E1[0] if E1[0] > 0 else 0.0

    def _prefer_broad(self, E1, f1, E2, f2, c, n_valid, rms1: float | None = None) -> bool:
        """The tests of the broad rule after the ambient share (residuals ``f + c``; ``rms1``: the single light's
        residual RMS in the median-normalised units, default ``sqrt((f1 + c) / n_valid)``, residuals in them):
        either set of thresholds (``choice_broad_*``, ``choice_broad2_*``) passes."""
        s = self.settings
        rss1, rss2 = max(f1 + c, 0.0), max(f2 + c, 0.0)
        if s.choice_rule == "diffuse":
            return rss2 <= s.choice_ratio * max(rss1, 1e-300)
        rms = math.sqrt(rss1 / max(n_valid, 1)) if rms1 is None else rms1
        share = self._broad_share(E1)
        u1, u2 = E1[1:4], E2[1:4]  # band 1: the dominant directions (in the basis order y, z, x)
        n1, n2 = math.sqrt(float(u1 @ u1)), math.sqrt(float(u2 @ u2))
        if n1 == 0 or n2 == 0:
            cos = 1.0 if n1 == 0 else -1.0
        else:
            cos = float(u1 @ u2) / (n1 * n2)
        for min_share, max_rms, ratio, agree in (
                (s.choice_broad_share, s.choice_broad_max_rms, s.choice_broad_ratio, s.choice_broad_agree_deg),
                (s.choice_broad2_share, s.choice_broad2_max_rms, s.choice_broad2_ratio, s.choice_broad2_agree_deg)):
            if (share >= min_share and rms <= max_rms and rss2 <= ratio * max(rss1, 1e-300)
                    and cos >= math.cos(math.radians(agree))):
                return True
        return False

    # ------------------------------------------------------------------ public
    def estimate(self, intensities: np.ndarray, valid: np.ndarray | None = None) -> Estimate:
        """Estimate the light from one face.

        Args:
            intensities: (J,) grey or (J, C) colour intensities in [0, 1] (linear); NaN = missing.
            valid: optional (J,) bool mask of positions to use.

        Returns:
            :class:`Estimate` (never raises for bad pixel values: NaN/inf are treated as missing).

        Example (``T`` a model's (J, K) RTFs):
            >>> est = LightEstimator(T, solver="single", directions=64)
            >>> r = est.estimate(np.full((len(T), 3), np.nan))          # (J, 3) all missing
            >>> r.usable, r.reason, r.sh.shape == (3, T.shape[1])
            (False, 'too few valid positions (0 of ...)', True)
        """
        I = np.asarray(intensities, np.float64)
        if I.ndim == 1:
            I = I[:, None]
        if I.ndim != 2 or I.shape[0] != self.J:
            raise InputError(f"intensities must be (J,) or (J, C) with J = {self.J}, got {np.shape(intensities)}")
        C = I.shape[1]
        s = self.settings
        if s.solver == "single" and not s.robust and C in (1, 3) and self.use_kernel:
            r = self._estimate_single_compiled(I, valid)
            if s.polish and r.usable:
                r = self._polished(I, r)
            return with_directionless_prior(r, s.directionless_direction)
        if self.compiled_auto and C in (1, 3):
            # the broad rule keeps the single light unless it is partly ambient: then one cached linear solve decides
            return self.auto_from_single(I, self._estimate_single_compiled(I, valid))
        if C == 1:
            lum = I[:, 0]
            with np.errstate(invalid="ignore"):
                ok = (lum < s.saturation) & (lum > -0.01)  # False for NaN
        else:
            lum = I[:, :3] @ LUMA if C == 3 else I.mean(1)
            with np.errstate(invalid="ignore"):
                ok = ((I < s.saturation) & (I > -0.01)).all(1)
        if valid is not None:
            ok &= np.asarray(valid, bool)
        n_valid = int(ok.sum())
        fail = self._unusable(C)
        if n_valid < max(self.K + 2, s.min_valid_fraction * self.J):
            return fail(f"{STATUS[STATUS_TOO_FEW]} ({n_valid} of {self.J})")
        full = n_valid == self.J
        lv = lum if full else lum[ok]
        k98 = int(0.98 * (self.J - 1))
        lum0 = lum if full else np.where(np.isfinite(lum), lum, 0.0)
        if np.partition(lum0, k98)[k98] < s.black_level:
            return fail(STATUS[STATUS_TOO_DARK])
        scale = _median(lv)
        if not scale > 1e-4:
            scale = float(np.mean(lv))
            if not scale > 1e-4:
                return fail(STATUS[STATUS_TOO_DARK])
        y = (lum if full else np.where(ok, lum, 0.0)) * (self.sqrt_p / scale)
        w = ok.astype(np.float64)
        model = s.solver
        n_bad = self.J - n_valid
        E_dir = None
        for it in range(s.robust_iterations if s.robust else 1):
            if it == 0 and n_bad <= self.J // 8:
                # all or nearly all positions valid: cached normal equations, downdated by the missing rows
                b = self._Tt @ y  # y is 0 at missing positions
                c = float(y @ y)
                if full:
                    G, fast = self._G_full, True
                else:
                    Tb = self.T[~ok]
                    G, fast = self._G_full - Tb.T @ Tb, Tb
            else:
                Tw = self.T * w[:, None]
                G = self.T.T @ Tw
                b = Tw.T @ y
                c = float((w * y) @ y)
                fast = False
            if s.solver == "auto":
                model, E, f, E_dir = self._choose(G, b, c, fast, int((w > 0).sum()))
            else:
                E, f = self._fit(s.solver, G, b, fast)
                E_dir = E
            if s.robust and it < s.robust_iterations - 1:
                r = (self.T @ E - y)
                rv = r[ok]
                sig = 1.4826 * _median(np.abs(rv - _median(rv))) + 1e-3
                u = r / (4.685 * sig)
                w = np.where(ok & (np.abs(u) < 1), (1 - u * u) ** 2, 0.0)
                if (w > 0).sum() < max(self.K + 2, s.min_valid_fraction * self.J):
                    w = ok.astype(np.float64)
                    break
        rss = max(f + c, 0.0)  # the fit's own residual (before the lobes light's output correction)
        wsum = max(float(w.sum()), 1e-12)
        rms = math.sqrt(rss / wsum)
        calibrate = model == "lobes" and s.lobe_offset is not None
        if calibrate:  # the lobes light's known bias (lobe_offset), removed from what it reports
            E_cal = E @ self.lobe_correction
            E_dir = E_cal if E_dir is E else E_dir
            E_lum, E = E, E_cal
        else:
            E_lum = E
        # colour: the same model per channel
        sh = np.zeros((C, self.K))
        if C == 1:
            sh[0] = E * scale
        else:
            Yc = np.where(ok[:, None], I, 0.0) * (self.sqrt_p / scale)[:, None]  # (J, C), 0 where missing
            if s.robust:  # the final robust weights
                Tw = self.T * w[:, None]
                Gc, Bc, fastc = self.T.T @ Tw, Tw.T @ Yc, False
            else:  # one pass: G already belongs to the valid positions
                Gc, Bc, fastc = G, self._Tt @ Yc, fast
            sh[:] = self._refit_channels(model, Gc, Bc, E_lum, fastc).T * scale
            if calibrate:
                sh[:] = sh @ self.lobe_correction
        d = _ol_dir(E_dir)
        direction = d if d is not None else np.zeros(3)
        E_sum = E_dir if (model in ("lobes", "smooth") and s.solver == "auto"
                          and self._broad_keeps_single_direction()) else E  # the light the summary describes
        intensity = float(np.linalg.norm(E_sum[1:4]) / C1 * scale)
        if not s.robust:  # G belongs to exactly the valid positions
            info = self._lam_ref if full else self._info(G)
        else:
            info = self._info(self.T.T @ (self.T * w[:, None]))
        frac = float(w.sum()) / self.J
        conf = frac * min(1.0, info / max(self._lam_ref, 1e-300)) ** 0.5 / (1.0 + (rms / (2 * s.noise_sigma)) ** 2)
        if d is None:
            conf = 0.0
        conf = float(np.clip(conf, 0.0, 1.0))
        if not np.isfinite(sh).all():
            return fail(STATUS[STATUS_NUMERICAL])
        return with_directionless_prior(Estimate(sh, direction, intensity, float(E_sum[0] * scale), conf, True, "", model,
                                                 rms, w), s.directionless_direction)

    @property
    def compiled_auto(self) -> bool:
        """True when ``auto`` runs as the compiled single light plus :meth:`auto_from_single` (the broad and
        diffuse rules, not robust).

        Example (``T`` a model's (J, K) RTFs):
            >>> LightEstimator(T, solver="auto", directions=64).compiled_auto
            True
        """
        s = self.settings
        return s.solver == "auto" and s.choice_rule in ("broad", "diffuse") and not s.robust and self.use_kernel

    def auto_from_single(self, I: np.ndarray, r1: Estimate) -> Estimate:
        """``auto`` (broad / diffuse rule) from the ``single`` estimate ``r1`` of the same intensities I (J, C),
        C = 1 or 3 (NaN = missing; ``r1.weights`` says which positions were used): ``r1`` unless it is partly
        ambient and the broad light passes the rule's tests; with the directionless prior applied.

        The per-frame path calls it after the fused sampling + single-light kernel (``FaceLightModel``); the
        shapes are not checked here (that path has checked them).

        Example (``T`` a model's (J, K) RTFs):
            >>> from facelight_torch.light.sh_numpy import sh_basis_np
            >>> est = LightEstimator(T, solver="auto", directions=64)
            >>> I = T @ (sh_basis_np(np.array([0.0, 0.0, 1.0]), est.degree) + np.eye(est.K)[0])   # (J,)
            >>> I = (0.5 * I / np.median(I))[:, None]                                           # (J, 1)
            >>> r = est.auto_from_single(I, LightEstimator(T, directions=64).estimate(I))
            >>> r.usable, r.sh.shape == (1, est.K)
            (True, True)
        """
        s = self.settings
        if r1.usable and r1.ambient_share >= self._share_threshold():
            r1 = self._estimate_broad(I, r1)
        return with_directionless_prior(r1, s.directionless_direction)

    def _estimate_single_compiled(self, I: np.ndarray, valid: np.ndarray | None) -> Estimate:
        """The ``single`` solve in one compiled call (:func:`facelight_torch.light.kernels.estimate_single`)."""
        from facelight_torch.light import kernels

        C = I.shape[1]
        sh = np.empty((C, self.K))
        w = np.empty(self.J)
        v = np.ones(self.J, np.bool_) if valid is None else np.ascontiguousarray(valid, np.bool_)
        st = self.settings
        status, dx, dy, dz, inten, amb, conf, rms = kernels.estimate_single(
            np.ascontiguousarray(I), v, self.T, self._Tt, self.sqrt_p, self._G_full, self.Ydirs, self._YG0_full,
            self._yGy_full, self.Yfine, self.fine_nb, self.ridge_diag, self._lam_ref, st.saturation,
            st.black_level, st.min_valid_fraction, st.noise_sigma, LUMA, sh, w, self._YG0_fine, self._yGy_fine,
            self._inv_det_full, self._inv_yy_full)
        if status != STATUS_OK:
            reason = STATUS.get(status, STATUS[STATUS_NUMERICAL])
            if status == STATUS_TOO_FEW:
                reason += f" ({int(w.sum())} of {self.J})"
            return self._unusable(C)(reason)
        return Estimate(sh, np.array([dx, dy, dz]), float(inten), float(amb), float(conf), True, "", "single",
                        float(rms), w)

    def _polished(self, I: np.ndarray, r1: Estimate) -> Estimate:
        """``polish``: the single light ``r1`` at a sub-grid direction. The objective ``f(d)`` (the exact 2 x 2
        non-negative solve per direction) of the refinement grid's directions within 2.5 of its spacings of the
        winner is fitted by a quadratic in tangent-plane coordinates; at its minimum (when the quadratic is convex
        and the minimum within 1.5 spacings) the light is solved again and kept when ``f`` is lower there."""
        C = I.shape[1]
        ok = r1.weights > 0
        d0 = r1.direction
        if not ok.any() or not np.any(d0):
            return r1
        lum = I[:, 0] if C == 1 else I[:, :3] @ LUMA
        scale = _median(lum[ok])
        if not scale > 1e-4:
            return r1
        y = np.where(ok, lum, 0.0) * (self.sqrt_p / scale)
        if ok.all():
            G = self._G_full
        else:
            Tb = self.T[~ok]
            G = self._G_full - Tb.T @ Tb
        b = self._Tt @ y
        h = math.sqrt(4 * math.pi / len(self.fine_dirs))  # the refinement grid's spacing (rad)
        near = np.flatnonzero(self.fine_dirs @ d0 >= math.cos(2.5 * h))
        if len(near) < 6:
            return r1

        def objective(Yc: np.ndarray):
            YG = Yc @ G
            return self._solve2(G[0, 0], YG[:, 0], np.einsum("dk,dk->d", YG, Yc), b[0], Yc @ b)[1:]

        f, a, sc = objective(self.Yfine[near])
        if not (sc[np.argmin(f)] > 0):
            return r1
        e1 = np.cross(d0, [1.0, 0.0, 0.0] if abs(d0[0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(d0, e1)
        D = self.fine_dirs[near]
        u, v = (D @ e1) / h, (D @ e2) / h  # tangent coordinates in grid spacings
        A = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], 1)
        c = np.linalg.lstsq(A, f, rcond=None)[0]
        H = np.array([[2 * c[3], c[4]], [c[4], 2 * c[5]]])
        if not (H[0, 0] > 0 and np.linalg.det(H) > 0):
            return r1
        uv = np.linalg.solve(H, -c[1:3])
        if not np.hypot(*uv) <= 1.5:
            return r1
        d = d0 + h * (uv[0] * e1 + uv[1] * e2)
        d /= np.linalg.norm(d)
        yd = sh_basis_np(d, self.degree)
        fd, ad, sd = (x[0] for x in objective(yd[None]))
        if not (fd < float(np.min(f)) and sd > 0):
            return r1
        E = ad * self.e0 + sd * yd
        if C == 1:
            sh = E[None] * scale
        else:
            Yc = np.where(ok[:, None], I, 0.0) * (self.sqrt_p / scale)[:, None]
            sh = self._refit_channels("single", G, self._Tt @ Yc, E, False).T * scale
        if not np.isfinite(sh).all():
            return r1
        c_ = float(y @ y)
        rms = math.sqrt(max(fd + c_, 0.0) / max(float(ok.sum()), 1e-12))
        return Estimate(sh, d, float(np.linalg.norm(E[1:4]) / C1 * scale), float(E[0] * scale), r1.confidence, True,
                        "", "single", rms, r1.weights)

    def _estimate_broad(self, I: np.ndarray, r1: Estimate) -> Estimate:
        """The broad rule's second step after the compiled single light ``r1`` (partly ambient): the broad light
        (``choice_broad_model``) from the same positions (one cached linear solve when all are valid), kept when
        :meth:`_prefer_broad`.

        Solved in the intensities' own units (every test is scale-free but the single light's residual RMS, which
        ``r1.rms`` gives in the median-normalised units), so the median is not taken again."""
        s = self.settings
        C = I.shape[1]
        w = r1.weights
        n_valid = int(r1.weights.sum())
        full = n_valid == self.J
        if full:
            G = self._G_full
            Yc = I if self._unit_weights else I * self.sqrt_p[:, None]
        else:
            ok = w > 0
            Tb = self.T[~ok]
            G = self._G_full - Tb.T @ Tb
            Yc = np.where(ok[:, None], I, 0.0) * self.sqrt_p[:, None]
        Rc = self._Tt @ Yc  # (K, C)
        b = Rc[:, 0] if C == 1 else Rc @ LUMA
        y = Yc[:, 0] if C == 1 else Yc @ LUMA
        c = float(y @ y)
        E1 = r1.sh[0] if C == 1 else LUMA @ r1.sh
        f1 = float(E1 @ G @ E1 - 2 * b @ E1)
        m2 = self._broad_model()
        if m2 == "lobes":
            X = self._linear_solve(G, Rc, s.lobe_ridge, self.K, full, lobes=True)
        else:
            X = self._linear_solve(G, Rc, s.smooth_ridge, self.K, full)
        E2 = X[:, 0] if C == 1 else X @ LUMA
        f2 = float(E2 @ G @ E2 - 2 * b @ E2)
        if not self._prefer_broad(E1, f1, E2, f2, c, n_valid, rms1=r1.rms):
            return r1
        if m2 == "lobes" and s.lobe_offset is not None:  # its known bias removed from what it reports
            X = self.lobe_correction.T @ X
            E2 = E2 @ self.lobe_correction
        sh = np.ascontiguousarray(X.T)
        if not np.isfinite(sh).all():
            return self._unusable(C)(STATUS[STATUS_NUMERICAL])
        rss1, rss2 = max(f1 + c, 0.0), max(f2 + c, 0.0)
        rms = r1.rms * math.sqrt(rss2 / rss1) if rss1 > 0 else r1.rms  # normalised units, as r1.rms
        info = self._lam_ref if full else self._info(G)
        conf = n_valid / self.J * min(1.0, info / max(self._lam_ref, 1e-300)) ** 0.5 \
            / (1.0 + (rms / (2 * s.noise_sigma)) ** 2)
        if self._broad_keeps_single_direction():  # the single light's summary, the broad light's sh
            conf = float(np.clip(conf, 0.0, 1.0)) if r1.direction.any() else 0.0
            return Estimate(sh, r1.direction, r1.intensity, r1.ambient, conf, True, "", m2, rms, w,
                            _detached(r1))
        d = _ol_dir(E2)
        conf = float(np.clip(conf, 0.0, 1.0)) if d is not None else 0.0
        return Estimate(sh, d if d is not None else np.zeros(3), float(np.linalg.norm(E2[1:4]) / C1),
                        float(E2[0]), conf, True, "", m2, rms, w, _detached(r1))

    def _refit_channels(self, model: str, G: np.ndarray, B: np.ndarray, E_lum: np.ndarray, full) -> np.ndarray:
        """Per-channel lights (K, C) with the luminance model's structure (same directions, own amplitudes)."""
        K, C = B.shape
        if model in ("ls", "ridge", "smooth", "lobes", "sh1", "sh2"):
            return np.stack([self._fit(model, G, B[:, c], full)[0] for c in range(C)], 1)
        if model == "nonneg":
            return np.stack([self._fit_nonneg(G, B[:, c])[0] for c in range(C)], 1)
        if model == "single":
            d1 = _ol_dir(E_lum)
            if d1 is None:
                a = np.maximum(B[0] / max(G[0, 0], 1e-300), 0.0)
                return self.e0[:, None] * a[None]
            y1 = _lobe_of(E_lum)  # Y(d) of the luminance light's direction; own amplitudes per channel
            Gy = G @ y1
            _, _, a, sc = self._solve2(G[0, 0], np.full(C, Gy[0]), np.full(C, y1 @ Gy), B[0], y1 @ B)
            return self.e0[:, None] * a[None] + y1[:, None] * sc[None]
        # double / ambient: non-negative amplitudes of the luminance light's parts (small NNLS)
        from scipy.optimize import nnls

        parts = [self.e0]
        if model == "double":
            parts.append(E_lum)  # per channel: the luminance light's shape plus extra ambient, both >= 0
        Bp = np.stack(parts, 1)
        M = Bp.T @ G @ Bp
        w, V = np.linalg.eigh(M)
        w = np.maximum(w, 1e-12 * max(w[-1], 1e-300))
        A = (V * np.sqrt(w)).T
        out = np.zeros((K, C))
        for c in range(C):
            x, _ = nnls(A, (V / np.sqrt(w)).T @ (Bp.T @ B[:, c]))
            out[:, c] = Bp @ x
        return out

    def _unusable(self, C: int):
        K = self.K

        def fail(reason: str) -> Estimate:
            return Estimate.unusable(C, K, reason)

        return fail


def _detached(r: Estimate) -> Estimate:
    """A copy of the estimate ``r`` that shares no array with it (the fused kernel's outputs are views of buffers
    the next frame overwrites)."""
    return Estimate(np.array(r.sh, np.float64), np.array(r.direction, np.float64), r.intensity, r.ambient,
                    r.confidence, r.usable, r.reason, r.model, r.rms, None if r.weights is None else r.weights.copy())


def _lobe_of(E: np.ndarray) -> np.ndarray:
    """``Y(d)`` of a light ``a e0 + s Y(d)`` (ambient plus one delta light), from the light itself.

    ``Y(d)`` has band 0 equal to Y00 and band-1 norm sqrt(3 / 4 pi), so ``s = |E_1| / c`` and
    ``Y(d) = (E - E_0 e0) / s + Y00 e0``: no basis evaluation needed.
    """
    s = np.linalg.norm(E[1:4]) / C1
    y = E / s
    y[0] = Y00
    return y


def lobe_band_weights(kappa: float, L: int) -> np.ndarray:
    """Per-band ridge weights (L + 1,) of the ``lobes`` model: ``(i_0(kappa) / i_l(kappa))^2``.

    A von Mises-Fisher lobe ``exp(kappa (w . mu - 1))`` has the SH coefficients ``z_l Y_lm(mu)`` with
    ``z_l = 4 pi exp(-kappa) i_l(kappa)`` (Funk-Hecke; ``i_l`` the modified spherical Bessel function), so a light
    made of such lobes at random directions has the per-coefficient variance ``z_l^2 / (4 pi)``: the weights are its
    inverse, relative to band 0.

    Example:
        >>> w = lobe_band_weights(0.75, 4)
        >>> float(w[0]), bool(w[1] < w[2] < w[3] < w[4])
        (1.0, True)
    """
    from scipy.special import spherical_in

    z = spherical_in(np.arange(L + 1), float(kappa))
    return (z[0] / np.maximum(z, 1e-300)) ** 2


def _median(v: np.ndarray) -> float:
    """Median by partial sort (several times faster than np.median for a few hundred values)."""
    n = len(v)
    h = n // 2
    if n % 2:
        return float(np.partition(v, h)[h])
    p = np.partition(v, (h - 1, h))
    return 0.5 * float(p[h - 1] + p[h])


def _ol_dir(E: np.ndarray) -> np.ndarray | None:
    """:func:`~facelight_torch.light.core.dominant_direction`, None where it is undefined."""
    d = dominant_direction(E)
    return d if d.any() else None
