"""Torch (ONNX-exportable) light estimator: the numpy ``LightEstimator``'s ``single``, ``ls`` and ``ridge`` solvers.

:class:`TorchLightEstimator` holds the RTF matrix as an :class:`~facelight_torch.light.rtf.RTFLayer` and does one
frame's whole work with tensor ops only (no Python loops over data, no scipy, no data-dependent control flow):

1. sampling a uint8 BGR image at the J sample points with the 5-tap cross footprint, the radius computed from
   the points' RMS spread (:func:`facelight_torch.face.sampling.footprint_radius`);
2. luminance, validity (outside the image / non-finite point, ``>= saturation``, ``< -0.01``), the 98th
   percentile black test and the median normalisation (by ``torch.sort`` + gather);
3. the weighted normal equations ``G = T^T W T``, ``b = T^T W y``, ``c = y^T W y``;
4. ``single``: brute-force search over the coarse Fibonacci grid of the 2x2 non-negative problem in (ambient a,
   directional s), then the same over the 16x finer grid around the best (identical grids and tie rules as the
   numpy solver); ``ls`` / ``ridge``: an unrolled Gauss-Jordan solve (exportable and differentiable);
5. per-channel non-negative amplitudes on ``[e0, Y(d)]`` with the luminance's direction fixed; direction,
   intensity, ambient, RMS and the numpy estimator's confidence (smallest eigenvalue of the band-1 block of G by
   the closed-form 3x3 symmetric eigenvalue formula).

Failures never raise and never produce NaN: too few valid positions, a black face or a numerical failure give
zero ``sh``, zero direction, confidence 0 and a ``status`` code (:data:`STATUS`).

Batched core: :meth:`TorchLightEstimator.solve` works on (B, J, C) intensities; :meth:`forward` is the single
frame ``(image (H, W, 3) uint8 BGR, points (J, 2)) -> dict`` used by the ONNX wrapper. For refinement,
:meth:`TorchLightEstimator.solve_luminance` returns the luminance light differentiably w.r.t. T (the 2x2 solve at
the chosen direction is differentiable; the direction choice itself is an argmin; ``soft_temperature`` adds a
soft-argmin direction over the coarse grid whose weights depend on T).

Example:
    >>> est = TorchLightEstimator.from_model(model)                     # a FaceLightModel
    >>> out = est(torch.from_numpy(bgr_uint8), torch.from_numpy(model.points(landmarks)).float())
    >>> out["sh"].shape, out["direction"].shape, int(out["status"][0])
    (torch.Size([3, 25]), torch.Size([3]), 0)
"""
from __future__ import annotations

import math
from dataclasses import asdict
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor, nn

from facelight_torch.camera import PIXEL_CENTRE
from facelight_torch.errors import ConfigError, InputError
from facelight_torch.light.core import C1, LUMA, STATUS, STATUS_NUMERICAL, STATUS_OK, STATUS_TOO_DARK, STATUS_TOO_FEW
from facelight_torch.light.estimator import EstimatorSettings, LightEstimator
from facelight_torch.light.rtf import RTFLayer
from facelight_torch.face.sampling import DEFAULT_FOOTPRINT, FOOTPRINT
from facelight_torch.light.sh import degree_of, fibonacci_sphere, optimal_linear_direction, sh_basis
from facelight_torch.light.sh_numpy import MAX_RTF_DEGREE

if TYPE_CHECKING:
    from facelight_torch.light.model import FaceLightModel

__all__ = ["TorchLightEstimator", "STATUS", "solve2_nonneg", "sym3_min_eigenvalue", "gauss_jordan_solve"]

TORCH_SOLVERS = ("single", "ls", "ridge")


def solve2_nonneg(g00: Tensor, g0y: Tensor, yy: Tensor, b0: Tensor, yb: Tensor
                  ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Vectorised ``min_{a, s >= 0} [a s] [[g00, g0y], [g0y, yy]] [a s]^T - 2 (a b0 + s yb)``.

    All inputs broadcast together (e.g. (B, 1) against (B, D)). Returns (f, a, s, a_only) with the broadcast
    shape (``a_only``: the best ambient-only amplitude). Same case analysis as the numpy solver: the interior
    solution if feasible, else the better of ambient-only and directional-only (either may be 0).
    Differentiable where the chosen case is smooth. Not checked (the exported graph's inner step).

    Example:
        >>> one = torch.ones(1, 2, dtype=torch.float64)     # G = [[1, 0], [0, 1]], b = (1, -1) and (1, 2)
        >>> f, a, s, a_only = solve2_nonneg(one[:, :1], 0 * one, one, one[:, :1], torch.tensor([[-1.0, 2.0]]))
        >>> a.tolist(), s.tolist(), f.tolist()               # s = -1 is infeasible: ambient only there
        ([[1.0, 1.0]], [[0.0, 2.0]], [[-1.0, -5.0]])
    """
    det = g00 * yy - g0y * g0y
    det_ok = det > 1e-12 * (g00 * yy)
    inv = 1.0 / torch.where(det_ok, det, torch.ones_like(det))
    a = (yy * b0 - g0y * yb) * inv
    s = (g00 * yb - g0y * b0) * inv
    a_only = torch.clamp_min(b0 / torch.clamp_min(g00, 1e-30), 0.0)
    s_only = torch.clamp_min(yb / torch.clamp_min(yy, 1e-30), 0.0)
    feas = det_ok & (a >= 0) & (s >= 0)
    f_int = a * (a * g00 + 2 * s * g0y - 2 * b0) + s * (s * yy - 2 * yb)
    f_a = a_only * (a_only * g00 - 2 * b0)
    f_s = s_only * (s_only * yy - 2 * yb)
    f = torch.where(feas, f_int, torch.full_like(f_int, float("inf")))
    use_s = f_s < torch.minimum(f, f_a)
    use_a = f_a < f
    zero = torch.zeros_like(f_int)
    a_out = torch.where(use_s, zero, torch.where(use_a, a_only + zero, a))
    s_out = torch.where(use_s, s_only, torch.where(use_a, zero, s))
    f_out = torch.minimum(torch.minimum(f, f_a), f_s)
    return f_out, a_out, s_out, a_only


def sym3_min_eigenvalue(A: Tensor) -> Tensor:
    """Smallest eigenvalue of symmetric 3x3 matrices (..., 3, 3) -> (...,), closed form (exportable).

    Trigonometric solution of the characteristic cubic (Smith 1961): with ``q = tr(A) / 3``, ``B = A - q I``,
    ``p = ||B||_F / sqrt(6)`` and ``r = det(B) / (2 p^3)``, ``lambda_min = q + 2 p cos(acos(r) / 3 + 2 pi / 3)``.

    Example:
        >>> sym3_min_eigenvalue(torch.diag(torch.tensor([3.0, 1.0, 2.0])))
        tensor(1.)
    """
    out_dtype = A.dtype
    A = A.to(torch.float32)  # onnxruntime has no float64 Acos/Cos kernels; 3x3 eigenvalues need no more
    eye = torch.eye(3, dtype=A.dtype)
    q = (A * eye).sum((-1, -2)) / 3
    Bq = A - q[..., None, None] * eye
    p = torch.sqrt((Bq * Bq).sum((-1, -2)) / 6)
    # det of a 3x3 by the rule of Sarrus (ONNX Det has no float64 kernel in onnxruntime)
    det = (Bq[..., 0, 0] * (Bq[..., 1, 1] * Bq[..., 2, 2] - Bq[..., 1, 2] * Bq[..., 2, 1])
           - Bq[..., 0, 1] * (Bq[..., 1, 0] * Bq[..., 2, 2] - Bq[..., 1, 2] * Bq[..., 2, 0])
           + Bq[..., 0, 2] * (Bq[..., 1, 0] * Bq[..., 2, 1] - Bq[..., 1, 1] * Bq[..., 2, 0]))
    r = torch.clamp(det / torch.clamp_min(2 * p * p * p, 1e-30), -1.0, 1.0)
    return (q + 2 * p * torch.cos(torch.acos(r) / 3 + 2 * math.pi / 3)).to(out_dtype)


def gauss_jordan_solve(A: Tensor, b: Tensor) -> Tensor:
    """Solve ``A x = b`` for symmetric positive definite A (..., K, K), b (..., K, R) -> (..., K, R).

    Gauss-Jordan elimination without pivoting, unrolled over the (constant) K: exportable to ONNX (which has no
    linear solver) and differentiable. Meant for the small, regularised normal equations of ls/ridge.

    Example:
        >>> gauss_jordan_solve(torch.tensor([[2.0, 0.0], [0.0, 4.0]]), torch.tensor([[2.0], [2.0]]))
        tensor([[1.0000],
                [0.5000]])
    """
    K = A.shape[-1]
    M = torch.cat([A, b], dim=-1)
    eye = torch.eye(K, dtype=A.dtype, device=A.device)
    for k in range(K):
        piv = M[..., k:k + 1, :] / M[..., k:k + 1, k:k + 1]  # (..., 1, K + R)
        col = M[..., :, k:k + 1]  # (..., K, 1)
        sel = eye[:, k:k + 1]  # (K, 1) unit column (no in-place writes: they export as If nodes)
        M = M - col * piv + sel * piv  # eliminate column k from every row, row k becomes the pivot row
    return M[..., :, K:]


def _monomial_pairs() -> tuple[list[int], list[int]]:
    i, j = np.triu_indices(4)
    return i.tolist(), j.tolist()


def monomials(d: Tensor, degree: int) -> Tensor:
    """Products of ``[1, x, y, z]`` spanning all polynomials of degree <= ``degree`` (<= :data:`MAX_RTF_DEGREE`):
    (..., 3) -> (..., M), M = 4, 10, 40, 100, 400, 1000 for degree 1..6 (products of the degree-2 set, redundant).

    ``sh_basis(d, L) == monomials(d, L) @ C`` for a fixed matrix C (see :func:`monomial_coefficients`): a few
    ops instead of the Legendre recursion, so the graph stays small.

    Example:
        >>> monomials(torch.tensor([[0.5, 0.0, 2.0]]), 1), monomials(torch.zeros(7, 3), 2).shape
        (tensor([[1.0000, 0.5000, 0.0000, 2.0000]]), torch.Size([7, 10]))
    """
    m1 = torch.cat([torch.ones_like(d[..., :1]), d], dim=-1)  # (..., 4)
    if degree <= 1:
        return m1
    i, j = _monomial_pairs()
    m2 = m1[..., i] * m1[..., j]  # (..., 10): all monomials of degree <= 2
    if degree == 2:
        return m2
    return (m2[..., :, None] * monomials(d, degree - 2)[..., None, :]).flatten(-2)


def monomial_coefficients(degree: int) -> Tensor:
    """C (M, K) float64 with ``sh_basis(d, L) = monomials(d, L) @ C`` on the unit sphere (exact to ~1e-14).

    Example:
        >>> d = torch.tensor([[0.6, 0.0, 0.8]], dtype=torch.float64)
        >>> bool(torch.allclose(monomials(d, 2) @ monomial_coefficients(2), sh_basis(d, 2)))
        True
    """
    if not 1 <= degree <= MAX_RTF_DEGREE:
        raise InputError(f"monomial SH evaluation supports degree 1..{MAX_RTF_DEGREE}, got {degree}")
    d = fibonacci_sphere(4000, torch.float64)
    C = torch.linalg.lstsq(monomials(d, degree), sh_basis(d, degree), driver="gelsd").solution
    err = float((monomials(d, degree) @ C - sh_basis(d, degree)).abs().max())
    if err > 1e-9:
        raise RuntimeError(f"monomial SH coefficients are inaccurate ({err:.2e})")
    return C


class TorchLightEstimator(nn.Module):
    """Exportable estimator holding T as an :class:`RTFLayer` (``self.rtf.weight``, (J, K)).

    Args:
        T: (J, K) RTF matrix (K = (L + 1)^2, 1 <= L <= :data:`MAX_RTF_DEGREE`).
        settings: the numpy estimator's settings (``solver`` must be single, ls or ridge; ``robust`` False).
        position_weights: optional (J,) prior weights (as in :class:`LightEstimator`).
        gamma: camera gamma applied to the uint8 / 255 values.
        footprint: sampling radius in eye distances; eye_per_spread: eye distance / RMS spread of the positions.
        dtype: dtype of the solve (float32 for speed/export; float64 for the closest numpy parity).

    Shapes:
        forward(image (H, W, 3) uint8 BGR, points (J, 2) float) -> dict of ``sh`` (3, K) rows R, G, B,
        ``direction`` (3,), ``intensity`` (1,), ``confidence`` (1,), ``status`` (1,) int32, ``ambient`` (1,),
        ``rms`` (1,). solve(I (B, J, C), valid (B, J)) -> the same with a leading B (sh (B, C, K)).

    Example:
        >>> est = TorchLightEstimator(T, EstimatorSettings(solver="single"))
        >>> out = est.solve(torch.rand(4, T.shape[0], 3))       # 4 frames of RGB intensities
        >>> out["sh"].shape
        torch.Size([4, 3, 25])
    """

    def __init__(self, T: np.ndarray | Tensor, settings: EstimatorSettings | None = None,
                 position_weights: np.ndarray | None = None, gamma: float = 1.0, footprint: float = DEFAULT_FOOTPRINT,
                 eye_per_spread: float = 1.0, dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        T64 = np.asarray(T.detach().cpu().numpy() if isinstance(T, Tensor) else T, np.float64)
        s = settings or EstimatorSettings()
        s.validate()
        if s.solver not in TORCH_SOLVERS:
            raise ConfigError(f"TorchLightEstimator supports solvers {TORCH_SOLVERS}, got {s.solver!r} "
                             "(use the numpy LightEstimator for the others)")
        if s.robust:
            raise ConfigError("TorchLightEstimator does not implement robust=True (use the numpy LightEstimator)")
        if s.polish:
            raise ConfigError("TorchLightEstimator does not implement polish=True (numpy only: use the numpy "
                             "LightEstimator, or the model with_settings(polish=False))")
        if not (math.isfinite(gamma) and gamma > 0):
            raise ConfigError(f"gamma must be a finite number > 0, got {gamma!r}")
        if T64.ndim != 2 or degree_of(T64.shape[1]) > MAX_RTF_DEGREE:
            raise InputError(f"T must be (J, K) with K = (L + 1)^2, 1 <= L <= {MAX_RTF_DEGREE}, got {T64.shape}")
        ref = LightEstimator(T64, s, position_weights)  # same grids, whitening and reference information
        self.settings = s
        self.solver = s.solver
        self.degree = ref.degree
        self.J, self.K = T64.shape
        self.gamma = float(gamma)
        self.footprint = float(footprint)
        self.eye_per_spread = float(eye_per_spread)
        self.cdtype = dtype
        self.weighted = position_weights is not None
        self.rtf = RTFLayer.from_matrix(T64)
        f32 = torch.float32
        self.register_buffer("sqrt_p", torch.from_numpy(ref.sqrt_p).to(f32))
        self.register_buffer("Ydirs", torch.from_numpy(ref.Ydirs).to(dtype))
        self.register_buffer("dirs", torch.from_numpy(ref.dirs).to(dtype))
        self.register_buffer("fine_dirs", torch.from_numpy(ref.fine_dirs).to(dtype))
        # indices < 16 * directions: int16 keeps the exported file small (cast after the row gather)
        nb_dtype = np.int16 if ref.fine_nb.max() < 32767 else np.int32
        self.register_buffer("fine_nb", torch.from_numpy(ref.fine_nb.astype(nb_dtype)))
        self.register_buffer("ridge_diag", torch.from_numpy(ref.ridge_diag).to(dtype))
        self.register_buffer("mono_C", monomial_coefficients(self.degree).to(dtype))
        self.register_buffer("taps", torch.from_numpy(FOOTPRINT).to(f32)[:, None, :])  # (5, 1, 2)
        luma = LUMA.tolist()
        # (C, 4) maps channels to [luminance, R, G, B]: for RGB input and for BGR input (the image path)
        self.register_buffer("mix_rgb", torch.tensor([[luma[0], 1, 0, 0], [luma[1], 0, 1, 0], [luma[2], 0, 0, 1]],
                                                     dtype=f32))
        self.register_buffer("mix_bgr", torch.tensor([[luma[2], 0, 0, 1], [luma[1], 0, 1, 0], [luma[0], 1, 0, 0]],
                                                     dtype=f32))
        self.register_buffer("corner", torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], dtype=f32))
        e0 = torch.zeros(self.K, dtype=dtype)
        e0[0] = 1.0
        self.register_buffer("e0", e0)
        self.lam_ref = float(ref._lam_ref)
        self.k98 = int(0.98 * (self.J - 1))
        self.min_valid = float(max(self.K + 2, s.min_valid_fraction * self.J))

    # ------------------------------------------------------------------ construction
    @staticmethod
    def from_model(model: "FaceLightModel", dtype: torch.dtype = torch.float32) -> "TorchLightEstimator":
        """From a :class:`~facelight_torch.light.model.FaceLightModel` (T, settings, gamma, footprint, weights).

        Example:
            >>> TorchLightEstimator.from_model(model).T.shape == model.T.shape      # (J, K)
            True
        """
        return TorchLightEstimator(model.T, model.settings, model.position_weights, model.gamma, model.footprint,
                                   model.eye_per_spread, dtype)

    @property
    def T(self) -> Tensor:
        """The RTF matrix (J, K) (the trainable parameter)."""
        return self.rtf.weight

    def _Tw(self) -> Tensor:
        T = self.T.to(self.cdtype)
        return T * self.sqrt_p.to(self.cdtype)[:, None] if self.weighted else T

    # ------------------------------------------------------------------ sampling
    def radius(self, points: Tensor) -> Tensor:
        """Footprint radius in pixels from the points' (J, 2) RMS spread (non-finite points ignored), (1, 1)
        (0 with fewer than 2 points).

        Example (``model`` a FaceLightModel):
            >>> est = TorchLightEstimator.from_model(model)
            >>> p = torch.tensor([[0.0, 0.0], [2.0, 0.0], [float("nan"), 0.0]])    # spread 1 px
            >>> bool(torch.allclose(est.radius(p), torch.tensor([[est.footprint * est.eye_per_spread]])))
            True
        """
        t = points.sum(-1, keepdim=True)
        fin = (t - t) == 0  # (J, 1): False for NaN and infinity
        finf = fin.to(points.dtype)
        p = torch.where(fin, points, torch.zeros_like(points))
        n = finf.sum()
        ns = torch.clamp_min(n, 1.0)
        c = p.sum(0, keepdim=True) / ns
        d2 = (((p - c) ** 2) * finf).sum()
        spread = torch.sqrt(d2 / ns) * (n >= 2).to(points.dtype)
        r = (self.footprint * self.eye_per_spread) * spread
        return torch.clamp(r, 0.0, 1e6).reshape(1, 1)

    def sample(self, image: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        """5-tap footprint samples of a uint8 image.

        Args:
            image: (H, W, C) uint8 (BGR for C = 3: channels are kept in order).
            points: (J, 2) pixel x, y (NaN / outside = missing).

        Returns:
            values (J, C) in [0, 1] (linearised by gamma, channel order of the image; finite but meaningless where
            invalid) and valid (J,) bool (point finite and all taps inside the image).
        """
        if image.ndim != 3:
            raise InputError(f"image must be (H, W, C), got {tuple(image.shape)}")
        if points.ndim != 2 or points.shape[-1] != 2:
            raise InputError(f"points must be (J, 2), got {tuple(points.shape)}")
        points = points.to(torch.float32)
        C = image.shape[2]
        t = points.sum(-1, keepdim=True)
        fin = (t - t) == 0  # (J, 1)
        p = torch.where(fin, points, torch.full_like(points, -1e6))  # non-finite -> far outside
        r = self.radius(points)[0]  # (1,)
        # x and y as separate (5, J) rows: broadcasts over a trailing axis of length 2 are slow in onnxruntime
        tx = p[:, 0][None, :] + (r * self.taps[:, 0, 0:1] - PIXEL_CENTRE)  # (5, J), pixel-index coordinates
        ty = p[:, 1][None, :] + (r * self.taps[:, 0, 1:2] - PIXEL_CENTRE)
        Wf = torch.as_tensor(image.shape[1]).to(torch.float32)
        Hf = torch.as_tensor(image.shape[0]).to(torch.float32)
        inside = (tx >= 0) & (ty >= 0) & (tx <= Wf - 1) & (ty <= Hf - 1)
        txc = torch.minimum(torch.clamp_min(tx, 0.0), Wf - 1)
        tyc = torch.minimum(torch.clamp_min(ty, 0.0), Hf - 1)
        x0 = torch.minimum(torch.floor(txc), torch.clamp_min(Wf - 2, 0.0))
        y0 = torch.minimum(torch.floor(tyc), torch.clamp_min(Hf - 2, 0.0))
        fx, fy = txc - x0, tyc - y0
        x1 = torch.minimum(x0 + 1, Wf - 1)
        y1 = torch.minimum(y0 + 1, Hf - 1)
        r0, r1 = y0 * Wf, y1 * Wf
        idx = torch.stack([r0 + x0, r0 + x1, r1 + x0, r1 + x1]).to(torch.int64)  # (4, 5, J)
        # flat uint8 indices per channel (C, 4, 5, J): keeps every broadcast on leading axes (fast in onnxruntime)
        chan = torch.arange(C, dtype=torch.int64).reshape(-1, 1, 1, 1)
        vals = image.reshape(-1)[idx[None] * C + chan].to(torch.float32)  # (C, 4, 5, J)
        if self.gamma != 1.0:
            vals = (vals * (1.0 / 255.0)) ** self.gamma
            scale = 1.0 / 5.0
        else:
            scale = 1.0 / (255.0 * 5.0)
        gx, gy = 1 - fx, 1 - fy
        w = torch.stack([gx * gy, fx * gy, gx * fy, fx * fy]) * scale  # (4, 5, J), includes the tap mean
        v = (vals * w).sum((1, 2)).T  # (J, C)
        ok = inside.all(0)
        return v, ok

    # ------------------------------------------------------------------ solving
    def normalise(self, I: Tensor, sample_valid: Tensor | None = None, bgr: bool = False) -> dict:
        """Validity, black test and median normalisation for (B, J, C) intensities (C = 1 or 3).

        Returns ``y4`` (B, J, 1 or 4): [luminance, R, G, B] divided by the median luminance, 0 where missing;
        ``ok`` (B, J) float 0/1, ``n`` (B,) valid count, ``scale`` (B,), ``status`` (B,) int32 (0, 1 or 2).
        """
        s = self.settings
        if I.ndim != 3 or I.shape[1] != self.J or I.shape[2] not in (1, 3):
            raise InputError(f"intensities must be (B, J={self.J}, 1 or 3), got {tuple(I.shape)}")
        I = I.to(self.cdtype)
        C = I.shape[2]
        t = I.sum(-1)
        fin = (t - t) == 0
        if sample_valid is not None:
            fin = fin & sample_valid
        I = torch.where(fin[..., None], I, torch.zeros_like(I))
        if C == 3:
            I4 = I @ (self.mix_bgr if bgr else self.mix_rgb).to(self.cdtype)  # (B, J, 4)
            okb = fin & (I.amax(-1) < s.saturation) & (I.amin(-1) > -0.01)
        else:
            I4 = I
            okb = fin & (I[..., 0] < s.saturation) & (I[..., 0] > -0.01)
        lum = I4[..., 0]  # 0 where not finite (the numpy p98 convention)
        ok = okb.to(self.cdtype)
        n = ok.sum(-1)  # (B,)
        p98 = torch.topk(lum, self.J - self.k98, dim=-1).values[:, -1]
        srt = torch.topk(lum + (1.0 - ok) * 1e30, self.J, dim=-1, largest=False).values  # valid values first
        ni = n.to(torch.int64)
        mid = torch.stack([(ni - 1) // 2, ni // 2], -1).clamp(0, self.J - 1)  # (B, 2)
        med = srt.gather(1, mid).mean(-1)
        mean = (lum * ok).sum(-1) / torch.clamp_min(n, 1.0)
        scale = torch.where(med > 1e-4, med, mean)
        few = n < self.min_valid
        dark = (p98 < s.black_level) | ~(scale > 1e-4)
        status = torch.where(few, torch.full_like(n, float(STATUS_TOO_FEW)),
                             torch.where(dark, torch.full_like(n, float(STATUS_TOO_DARK)), torch.zeros_like(n)))
        scale = torch.where(status == STATUS_OK, scale, torch.ones_like(scale))
        y4 = I4 * (ok / scale[:, None])[..., None]
        if self.weighted:
            y4 = y4 * self.sqrt_p.to(self.cdtype)[None, :, None]
        return {"y4": y4, "ok": ok, "n": n, "scale": scale, "status": status.to(torch.int32)}

    def fine_basis(self, d: Tensor) -> Tensor:
        """SH basis (..., K) of unit directions (..., 3) by the monomial matrix (few ops).

        Example (``model`` a FaceLightModel):
            >>> est = TorchLightEstimator.from_model(model)
            >>> d = torch.tensor([[0.0, 0.0, 1.0]])
            >>> bool(torch.allclose(est.fine_basis(d), sh_basis(d, est.degree), atol=1e-6))
            True
        """
        return monomials(d, self.degree) @ self.mono_C

    def _single(self, G: Tensor, B4: Tensor, c: Tensor, soft_temperature: float = 0.0) -> dict:
        """Ambient + one directional light (both >= 0).

        G (B, K, K); B4 (B, R, K) right-hand sides, row 0 the luminance (others: colour channels solved with
        the luminance's direction fixed); c (B,). Returns E (B, K), f (B,), a (B, R), s (B, R), Y (B, K),
        direction (B, 3) and optionally soft_direction (B, 3).
        """
        Y = self.Ydirs  # (D, K)
        b = B4[:, 0, :]  # (B, K)
        YG = Y @ G  # (B, D, K)
        yGy = (YG * Y).sum(-1)  # (B, D)
        g00 = G[:, 0, 0][:, None]  # (B, 1)
        b0 = b[:, 0:1]
        yb = b @ Y.T  # (B, D)
        f, a, s, _ = solve2_nonneg(g00, YG[..., 0], yGy, b0, yb)
        best = torch.argmin(f.detach(), dim=1)  # (B,) first minimum, as np.argmin
        # candidates: the best coarse direction first (kept on ties), then the fine grid around it
        s_best = s.gather(1, best[:, None])  # (B, 1)
        idx = self.fine_nb[best].to(torch.int64)  # (B, n)
        dc = torch.cat([self.dirs[best][:, None, :], self.fine_dirs[idx]], dim=1)  # (B, 1 + n, 3)
        Yc = torch.cat([Y[best][:, None, :], self.fine_basis(dc[:, 1:])], dim=1)  # (B, 1 + n, K)
        YGc = Yc @ G  # (B, 1 + n, K)
        yy = (YGc * Yc).sum(-1)[:, None, :]  # (B, 1, 1 + n)
        rhs = B4 @ Yc.transpose(1, 2)  # (B, R, 1 + n)
        fc, ac, sc, a_only = solve2_nonneg(g00[..., None], YGc[..., 0][:, None, :], yy, B4[..., 0:1], rhs)
        # the refinement only applies when the coarse best has a directional part (numpy rule)
        pen = torch.cat([torch.zeros_like(s_best), (s_best <= 0).to(fc.dtype).expand(-1, idx.shape[1]) * 1e30], 1)
        i = torch.argmin((fc[:, 0, :] + pen).detach(), dim=1)  # (B,)
        ii = i[:, None, None].expand(-1, B4.shape[1], 1)
        a_i, s_i = ac.gather(2, ii)[..., 0], sc.gather(2, ii)[..., 0]  # (B, R)
        f_i = fc[:, 0, :].gather(1, i[:, None])[:, 0]
        Ysel = Yc.gather(1, i[:, None, None].expand(-1, 1, self.K))[:, 0]  # (B, K)
        dsel = dc.gather(1, i[:, None, None].expand(-1, 1, 3))[:, 0]  # (B, 3)
        has = s_i[:, 0:1] > 0
        # colour rows: with no directional part in the luminance, ambient only (numpy's [e0] basis)
        a_i = torch.where(has, a_i, a_only[..., 0])
        s_i = s_i * has.to(s_i.dtype)
        E = a_i[:, 0:1] * self.e0.to(G.dtype) + s_i[:, 0:1] * Ysel
        out = {"E": E, "f": f_i, "a": a_i, "s": s_i, "Y": Ysel, "direction": dsel * has.to(dsel.dtype)}
        if soft_temperature > 0:
            # soft-argmin over the coarse grid (the weights depend on T): a differentiable direction for training
            rss = f + c[:, None]
            rmin = rss.detach().min(dim=1, keepdim=True).values
            tau = soft_temperature * torch.maximum(rmin, 1e-6 * c[:, None].detach() + 1e-12)
            p = torch.softmax(-(rss - rmin) / tau, dim=1)  # (B, D): directions within ~(1 + t) of the best
            dvec = (p * s) @ self.dirs
            out["soft_direction"] = dvec / torch.clamp_min(dvec.norm(dim=-1, keepdim=True), 1e-12)
        return out

    def _linear(self, G: Tensor, b: Tensor) -> Tensor:
        """ls / ridge solution (B, R, K) for G (B, K, K) and right-hand sides b (B, R, K)."""
        lam = self.settings.ridge if self.solver == "ridge" else 0.0
        eye = torch.eye(self.K, dtype=G.dtype)
        # mean of the diagonal, written without torch.diagonal (it exports as an If node with a float32 branch)
        scale = torch.clamp_min((G * eye).sum((-1, -2)) / self.K, 1e-30)[:, None, None]  # (B, 1, 1)
        A = G + scale * ((lam * self.ridge_diag) * eye + 1e-12 * eye)  # diag() has no ONNX export
        return gauss_jordan_solve(A, b.transpose(1, 2)).transpose(1, 2)

    def solve_normalised(self, y4: Tensor, ok: Tensor, soft_temperature: float = 0.0) -> dict:
        """Light for normalised intensities y4 (B, J, R) (column 0 luminance) and weights ok (B, J).

        Returns E (B, K) luminance light, f (B,) objective without c, c (B,), G (B, K, K), B4 (B, R, K),
        Erows (B, R, K) per-row lights, direction (B, 3) (zeros when undefined) and, for single, a, s, Y and
        optionally soft_direction. Differentiable w.r.t. ``self.T`` at the chosen direction.

        Example (``T`` a model's (J, K) RTFs):
            >>> est = TorchLightEstimator(T, EstimatorSettings(solver="single", directions=64))
            >>> out = est.solve_normalised(torch.rand(2, len(T), 4), torch.ones(2, len(T)))
            >>> out["E"].shape == (2, T.shape[1]), out["direction"].shape
            (True, torch.Size([2, 3]))
        """
        Tw = self._Tw()  # (J, K)
        G = (Tw.T * ok[:, None, :]) @ Tw  # (B, K, K)
        B4 = y4.transpose(1, 2) @ Tw  # (B, R, K)
        y = y4[..., 0]
        c = (y * y).sum(-1)
        if self.solver == "single":
            out = self._single(G, B4, c, soft_temperature)
            out["Erows"] = out["a"][..., None] * self.e0.to(G.dtype) + out["s"][..., None] * out["Y"][:, None, :]
        else:
            Er = self._linear(G, B4)
            E = Er[:, 0]
            f = (E[:, None, :] @ G @ E[:, :, None])[:, 0, 0] - 2 * (B4[:, 0] * E).sum(-1)
            out = {"E": E, "f": f, "Erows": Er, "direction": optimal_linear_direction(E)}
        out.update(G=G, B4=B4, c=c)
        return out

    def solve(self, I: Tensor, sample_valid: Tensor | None = None, bgr: bool = False) -> dict:
        """The full per-frame estimate for (B, J, C) intensities (C = 1 grey, or 3: RGB, BGR if ``bgr``).

        Returns a dict of tensors: ``sh`` (B, C, K) (rows R, G, B), ``direction`` (B, 3), ``intensity`` (B,),
        ``ambient`` (B,), ``confidence`` (B,), ``rms`` (B,), ``status`` (B,) int32, ``weights`` (B, J).

        Example (``T`` a model's (J, K) RTFs):
            >>> est = TorchLightEstimator(T, EstimatorSettings(solver="single", directions=64))
            >>> out = est.solve(torch.full((1, len(T), 1), float("nan")))        # (B, J, 1) nothing observed
            >>> out["status"].tolist(), out["sh"].shape == (1, 1, T.shape[1])
            ([1], True)
        """
        nrm = self.normalise(I, sample_valid, bgr)
        ok, n, scale, status = nrm["ok"], nrm["n"], nrm["scale"], nrm["status"]
        out = self.solve_normalised(nrm["y4"], ok)
        E, f, c, G = out["E"], out["f"], out["c"], out["G"]
        Er = out["Erows"]
        sh = (Er[:, 1:] if Er.shape[1] > 1 else Er) * scale[:, None, None]
        direction = out["direction"]
        has = (direction * direction).sum(-1) > 0.5
        intensity = E[:, 1:4].norm(dim=-1) * (scale / C1)
        rms = torch.sqrt(torch.clamp_min(f + c, 0.0) / torch.clamp_min(n, 1e-12))
        info = torch.clamp_min(sym3_min_eigenvalue(G[:, 1:4, 1:4].detach()), 0.0)
        rel = torch.clamp(info * (1.0 / max(self.lam_ref, 1e-300)), max=1.0)
        conf = (n * (1.0 / self.J)) * torch.sqrt(rel) / (1.0 + (rms * (0.5 / self.settings.noise_sigma)) ** 2)
        conf = torch.clamp(conf * has.to(conf.dtype), 0.0, 1.0)
        t = sh.sum((1, 2)) + conf + rms
        finite = (t - t) == 0
        status = torch.where((status == STATUS_OK) & ~finite, torch.full_like(status, STATUS_NUMERICAL), status)
        good = status == STATUS_OK
        z = torch.zeros_like(conf)
        return {
            "sh": torch.where(good[:, None, None], sh, torch.zeros_like(sh)),
            "direction": torch.where(good[:, None], direction, torch.zeros_like(direction)),
            "intensity": torch.where(good, intensity, z),
            "ambient": torch.where(good, E[:, 0] * scale, z),
            "confidence": torch.where(good, conf, z),
            "rms": torch.where(good, rms, z),
            "status": status,
            "weights": ok * good[:, None].to(ok.dtype),
        }

    def forward(self, image: Tensor, points: Tensor) -> dict:
        """One frame: image (H, W, 3) uint8 BGR, points (J, 2) -> dict (see the class docstring; sh rows R, G, B).

        Example (``frame`` a uint8 BGR (H, W, 3) frame, ``landmarks`` its (468, 2) FaceMesh landmarks):
            >>> est = TorchLightEstimator.from_model(model)
            >>> out = est(torch.from_numpy(frame), torch.from_numpy(model.points(landmarks)).float())
            >>> sorted(out), out["status"].dtype
            (['ambient', 'confidence', 'direction', 'intensity', 'rms', 'sh', 'status'], torch.int32)
        """
        v, ok = self.sample(image, points)  # (J, 3) BGR
        o = self.solve(v[None], ok[None], bgr=True)
        f32 = torch.float32
        return {"sh": o["sh"][0].to(f32), "direction": o["direction"][0].to(f32),
                "intensity": o["intensity"].to(f32), "confidence": o["confidence"].to(f32),
                "status": o["status"], "ambient": o["ambient"].to(f32), "rms": o["rms"].to(f32)}

    def settings_dict(self) -> dict:
        """The settings as a plain dict (stored in exported files)."""
        return asdict(self.settings)
