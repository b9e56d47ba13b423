"""Radiance transfer functions (RTFs) of face sample positions: a learnable linear layer.

Position j's RTF ``T_j`` (K SH coefficients) maps the distant light E (K,) to the pixel intensity
``I_j = T_j . E``; it folds in orientation, self-shadowing and (mean) skin reflectance. Stacked, T is (J, K) and
the layer computes ``I = T E`` for grey or RGB light ((C, K) -> (J, C)).

Fitting (Knorr & Kurz 2014, offline step): images of many people under known lights ``y_i`` (K,); intensities are
divided by a per-person albedo factor (the median over the positions of that person's frontally lit image) and
T is the least-squares (optionally ridge) solution of ``T y_i = I_i / a_p`` for every position at once, each
position using only the images where it was observed (NaN = missing).

Example:
    >>> T_true = torch.randn(50, 9)
    >>> Y = torch.randn(200, 9)
    >>> T = fit_rtf(Y @ T_true.T, Y)          # recovers T_true
    >>> layer = RTFLayer.from_matrix(T); I = layer(torch.randn(9))     # (50,)
"""
from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from facelight_torch.errors import InputError
from facelight_torch.light.sh import degree_of

__all__ = ["fit_rtf", "RTFNormalEquations", "RTFLayer", "position_reliability", "select_positions", "person_albedo"]


def fit_rtf(intensities: Tensor | np.ndarray, lights: Tensor | np.ndarray, ridge: float = 0.0,
            weights: Tensor | np.ndarray | None = None) -> Tensor:
    """Closed-form (ridge) least squares for all positions' RTFs.

    Args:
        intensities: (N, J) normalised intensities; NaN marks a missing observation.
        lights: (N, K) SH of each image's light.
        ridge: Tikhonov weight added to each position's Gram matrix (relative to the mean diagonal).
        weights: optional (N,) per-image weights.

    Returns:
        T, (J, K) float64.

    Raises:
        InputError (a ValueError): wrong shapes, or a position observed in fewer than K images.

    Example:
        >>> rng = np.random.default_rng(0)
        >>> lights, T_true = rng.normal(size=(20, 4)), rng.normal(size=(3, 4))
        >>> T = fit_rtf(lights @ T_true.T, lights)
        >>> tuple(T.shape), bool(np.allclose(T.numpy(), T_true))
        ((3, 4), True)
    """
    I = torch.as_tensor(intensities, dtype=torch.float64)
    Y = torch.as_tensor(lights, dtype=torch.float64)
    if I.ndim != 2 or Y.ndim != 2 or I.shape[0] != Y.shape[0]:
        raise InputError(f"intensities (N, J) and lights (N, K) must share N, got {tuple(I.shape)} and {tuple(Y.shape)}")
    degree_of(Y.shape[1])
    if not torch.isfinite(Y).all():
        raise InputError("lights must be finite")
    N, J = I.shape
    K = Y.shape[1]
    m = torch.isfinite(I).to(torch.float64)
    if weights is not None:
        w = torch.as_tensor(weights, dtype=torch.float64)
        if w.shape != (N,):
            raise InputError(f"weights must be (N,) = ({N},), got {tuple(w.shape)}")
        m = m * w[:, None]
    counts = (torch.isfinite(I)).sum(0)
    if int(counts.min()) < K:
        bad = int((counts < K).sum())
        raise InputError(f"{bad} positions are observed in fewer than K={K} images; cannot fit their RTFs")
    Iz = torch.nan_to_num(I, nan=0.0)
    G = torch.einsum("nj,nk,nl->jkl", m, Y, Y)  # (J, K, K)
    b = torch.einsum("nj,nk,nj->jk", m, Y, Iz)  # (J, K)
    if ridge > 0:
        scale = torch.diagonal(G, dim1=1, dim2=2).mean(-1)  # (J,)
        G = G + ridge * scale[:, None, None] * torch.eye(K, dtype=G.dtype)
    else:
        G = G + 1e-12 * torch.eye(K, dtype=G.dtype)
    return torch.linalg.solve(G, b.unsqueeze(-1)).squeeze(-1)


class RTFNormalEquations:
    """The least-squares statistics of :func:`fit_rtf`, accumulated block by block (e.g. one shard of images at a
    time), so that a fit over more images than fit in memory holds only (J, K, K) numbers.

    Per position j: ``G_j = sum_n m_nj y_n y_n^T`` and ``b_j = sum_n m_nj I_nj y_n`` (m_nj = 1 where the
    position is observed in image n, NaN = missing), the count of observations and ``sum_n m_nj I_nj^2``.
    :meth:`solve` gives the same T as :func:`fit_rtf` on the concatenated blocks (the same ridge rule).

    Args:
        num_positions: J.
        num_coeffs: K.

    Example:
        >>> rng = np.random.default_rng(0)
        >>> T_true, Y = rng.normal(size=(5, 9)), rng.normal(size=(60, 9))
        >>> I = Y @ T_true.T; I[3, 2] = np.nan                     # (60, 5), one missing observation
        >>> ne = RTFNormalEquations(5, 9)
        >>> for rows in (slice(0, 25), slice(25, 60)):              # two blocks
        ...     ne.add(I[rows], Y[rows])
        >>> bool(np.allclose(ne.solve(), T_true)), ne.count.tolist()
        (True, [60.0, 60.0, 59.0, 60.0, 60.0])
    """

    def __init__(self, num_positions: int, num_coeffs: int) -> None:
        degree_of(int(num_coeffs))
        J, K = int(num_positions), int(num_coeffs)
        self.G = np.zeros((J, K, K))
        self.b = np.zeros((J, K))
        self.count = np.zeros(J)
        self.sum_sq = np.zeros(J)

    def add(self, intensities: np.ndarray, lights: np.ndarray) -> None:
        """Add a block: intensities (n, J) (NaN = missing) under lights (n, K)."""
        I = np.asarray(intensities, np.float64)
        Y = np.asarray(lights, np.float64)
        J, K = self.b.shape
        if Y.ndim == 2 and Y.shape[1] != K:
            raise InputError(f"lights have {Y.shape[1]} SH coefficients, the fit needs {K} (degree {degree_of(K)}): "
                             "the data's lights must be of the fit's degree")
        if I.ndim != 2 or Y.ndim != 2 or I.shape[0] != Y.shape[0] or I.shape[1] != J:
            raise InputError(f"intensities (n, {J}) and lights (n, {K}) must share n, got {I.shape} and {Y.shape}")
        if not np.isfinite(Y).all():
            raise InputError("lights must be finite")
        m = np.isfinite(I)
        Iz = np.where(m, I, 0.0)
        mf = m.astype(np.float64)
        self.G += (mf.T @ (Y[:, :, None] * Y[:, None, :]).reshape(len(Y), K * K)).reshape(J, K, K)
        self.b += Iz.T @ Y
        self.count += mf.sum(0)
        self.sum_sq += (Iz ** 2).sum(0)

    def solve(self, ridge: float = 0.0, positions: np.ndarray | None = None) -> np.ndarray:
        """T (J', K) float64 of ``positions`` (default all), with :func:`fit_rtf`'s ridge rule.

        Raises:
            InputError (a ValueError): a position observed in fewer than K images.
        """
        idx = np.arange(len(self.b)) if positions is None else np.asarray(positions)
        G, b = self.G[idx], self.b[idx]
        K = b.shape[1]
        if len(idx) and self.count[idx].min() < K:
            bad = int((self.count[idx] < K).sum())
            raise InputError(f"{bad} positions are observed in fewer than K={K} images; cannot fit their RTFs")
        if ridge > 0:
            scale = np.diagonal(G, axis1=1, axis2=2).mean(-1)
            G = G + ridge * scale[:, None, None] * np.eye(K)
        else:
            G = G + 1e-12 * np.eye(K)
        return np.linalg.solve(G, b[..., None])[..., 0]


def person_albedo(intensities: np.ndarray, frontal: np.ndarray | None) -> float:
    """The paper's per-person albedo factor: median over positions of the frontally lit image's intensities.

    Args:
        intensities: (n, J) the person's raw intensities (NaN = missing), used when ``frontal`` is None.
        frontal: (J,) intensities of the person's frontally lit image, or None.

    Falls back to the median over the person's images of each image's 90th percentile when no frontal image
    is available (documented in the model's metadata).

    Example:
        >>> person_albedo(np.zeros((0, 3)), np.array([0.2, 0.4, 0.3]))
        0.3
    """
    if frontal is not None and np.isfinite(frontal).sum() > 0:
        v = float(np.nanmedian(frontal))
        if v > 0:
            return v
    p = np.nanpercentile(intensities, 90, axis=1)
    return float(np.nanmedian(p))


def position_reliability(T: Tensor, intensities: Tensor | np.ndarray, lights: Tensor | np.ndarray) -> np.ndarray:
    """Per-position relative RMS residual of the RTF fit, (J,) float64: lower = the linear model explains it better.

    Args:
        T: (J, K) RTFs.
        intensities: (N, J) observed intensities (NaN = missing).
        lights: (N, K) each image's light.

    Raises:
        InputError: shapes that do not fit together (named in the message).

    Example:
        >>> T, Y = torch.eye(2, 4, dtype=torch.float64), torch.ones(3, 4, dtype=torch.float64)
        >>> I = (Y @ T.T).numpy(); I[:, 1] *= 1.5                 # position 1 is 1.5 x brighter than T predicts
        >>> position_reliability(T, I, Y).round(4)
        array([0.    , 0.3333])
    """
    I = torch.as_tensor(intensities, dtype=torch.float64)
    Y = torch.as_tensor(lights, dtype=torch.float64)
    if (not isinstance(T, Tensor) or T.ndim != 2 or I.ndim != 2 or Y.ndim != 2 or I.shape[0] != Y.shape[0]
            or I.shape[1] != T.shape[0] or Y.shape[1] != T.shape[1]):
        raise InputError(f"position_reliability needs T (J, K) tensor, intensities (N, J) and lights (N, K), got T "
                         f"{tuple(T.shape) if isinstance(T, Tensor) else type(T).__name__}, intensities {tuple(I.shape)}, "
                         f"lights {tuple(Y.shape)}")
    pred = Y @ T.T
    r = (pred - I) ** 2
    ok = torch.isfinite(r)
    rms = torch.sqrt(torch.where(ok, r, 0).sum(0) / ok.sum(0).clamp_min(1))
    scale = torch.sqrt(torch.where(torch.isfinite(I), I ** 2, 0).sum(0) / ok.sum(0).clamp_min(1))
    return (rms / scale.clamp_min(1e-9)).numpy()


def select_positions(score: np.ndarray, num: int) -> np.ndarray:
    """Indices (num,) int of the ``num`` positions with the lowest ``score`` (J,) (the paper's percentile rule),
    sorted.

    Example:
        >>> select_positions(np.array([0.3, 0.1, 0.2, 0.9]), 2)
        array([1, 2])
    """
    score = np.asarray(score)
    if num <= 0:
        raise InputError(f"number of positions must be positive, got {num}")
    if num >= len(score):
        return np.arange(len(score))
    return np.sort(np.argsort(score, kind="stable")[:num])


class RTFLayer(nn.Module):
    """The (J, K) RTF matrix as a learnable linear layer: light (..., K) or (..., C, K) -> intensities.

    Args:
        num_points: J.
        degree: SH degree L (K = (L + 1)^2).

    Shapes:
        forward(sh (K,)) -> (J,); forward(sh (C, K)) -> (J, C); forward(sh (B, C, K)) -> (B, J, C).

    Example:
        >>> layer = RTFLayer(5, degree=1)
        >>> layer(torch.ones(4)).shape, layer(torch.ones(3, 4)).shape, layer(torch.ones(2, 3, 4)).shape
        (torch.Size([5]), torch.Size([5, 3]), torch.Size([2, 5, 3]))
    """

    def __init__(self, num_points: int, degree: int = 2) -> None:
        super().__init__()
        if num_points <= 0:
            raise InputError(f"num_points must be positive, got {num_points}")
        self.degree = int(degree)
        K = (self.degree + 1) ** 2
        self.weight = nn.Parameter(torch.zeros(num_points, K))

    @property
    def num_points(self) -> int:
        """J, the number of positions (rows of the (J, K) weight)."""
        return int(self.weight.shape[0])

    @staticmethod
    def from_matrix(T: Tensor | np.ndarray) -> "RTFLayer":
        """A layer holding ``T`` (J, K) (stored as float32); :class:`~facelight_torch.errors.InputError` unless
        ``T`` is 2-D with K = (L + 1)^2 columns.

        Example:
            >>> RTFLayer.from_matrix(np.ones((7, 9)))
            RTFLayer(num_points=7, degree=2)
        """
        T = torch.as_tensor(T, dtype=torch.float32)
        if T.ndim != 2 or T.shape[0] < 1:
            raise InputError(f"T must be a (J, K) matrix, got shape {tuple(T.shape)}")
        layer = RTFLayer(T.shape[0], degree_of(T.shape[1]))
        with torch.no_grad():
            layer.weight.copy_(T)
        return layer

    @torch.no_grad()
    def fit_(self, intensities: Tensor | np.ndarray, lights: Tensor | np.ndarray, ridge: float = 0.0) -> "RTFLayer":
        """Set the weights to the closed-form fit of intensities (N, J) under lights (N, K) (see :func:`fit_rtf`);
        returns self.

        Example:
            >>> Y = torch.randn(30, 4, dtype=torch.float64)
            >>> layer = RTFLayer(2, degree=1).fit_(Y @ torch.eye(2, 4, dtype=torch.float64).T, Y)
            >>> layer.weight.detach().round(decimals=4) + 0.0
            tensor([[1., 0., 0., 0.],
                    [0., 1., 0., 0.]])
        """
        T = fit_rtf(intensities, lights, ridge)
        if T.shape != self.weight.shape:
            raise InputError(f"fit gives {tuple(T.shape)}, layer holds {tuple(self.weight.shape)}")
        self.weight.copy_(T.to(self.weight.dtype))
        return self

    def forward(self, sh: Tensor) -> Tensor:
        """Intensities ``T E``: light (K,) -> (J,), (C, K) -> (J, C), (B, C, K) -> (B, J, C)."""
        K = self.weight.shape[1]
        if sh.shape[-1] != K:
            raise InputError(f"light must have {K} SH coefficients in its last dimension, got {tuple(sh.shape)}")
        if sh.ndim == 1:
            return self.weight @ sh
        out = torch.einsum("jk,...ck->...jc", self.weight.to(sh.dtype), sh)
        return out

    def extra_repr(self) -> str:
        """``num_points=J, degree=L`` in the module's repr."""
        return f"num_points={self.num_points}, degree={self.degree}"
