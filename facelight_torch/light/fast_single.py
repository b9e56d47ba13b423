"""The per-frame ``single`` estimate as a short graph: everything that does not depend on the frame is precomputed.

:class:`FastSingleEstimator` computes the same estimate as :class:`~facelight_torch.light.torch_estimator.
TorchLightEstimator` (solver ``"single"``: ambient + one directional light, both >= 0) for one uint8 BGR frame and
its J sample points, written so that the exported ONNX graph (:mod:`export.fast_graph`, about 260-310 nodes run) needs
no traced bookkeeping:

1. sampling: the 5 footprint taps of all points as one (2, 5, J) tensor, flat pixel indices of the 4 bilinear
   corners plus their weights, one Gather of (4, 5, J) BGR pixels, one weighted sum;
2. validity, the 98th-percentile black test (TopK of the 2 % largest) and the median (TopK of the J // 2 + 1
   smallest valid values);
3. ``B = (W I)^T (T p)``: one MatMul for the luminance and the three colour rows (p = the prior weights);
4. the metric ``G = T^T W T`` is never formed from the J rows: the all-valid terms ``Y G e0`` and
   ``diag(Y G Y^T)`` of every coarse and fine direction are constants, and the m missing rows (found with
   NonZero; m = 0 on most frames) are removed by an exact low-rank downdate (``P = Y T^T`` of the coarse grid
   is a constant too, so the coarse downdate is a Gather);
5. scores of all coarse directions from one MatMul ``Y b`` and the closed-form 2x2 non-negative solve, ArgMin,
   then the fine grid around the winner (its candidate list is a constant table row), the colour amplitudes at
   the chosen direction, and the confidence (smallest eigenvalue of the band-1 block of G in closed form).

Example:
    >>> est = FastSingleEstimator.from_model(model)
    >>> out = est(torch.from_numpy(bgr_uint8), torch.from_numpy(model.points(landmarks).astype(np.float32)))
    >>> tuple(out["direction"].shape), int(out["status"][0])      # 0 = usable
    ((3,), 0)
"""
from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor, nn

from facelight_torch.camera import PIXEL_CENTRE
from facelight_torch.light.core import C1, LUMA, STATUS_NUMERICAL, STATUS_OK, STATUS_TOO_DARK, STATUS_TOO_FEW
from facelight_torch.face.sampling import FOOTPRINT
from facelight_torch.light.estimator import EstimatorSettings, LightEstimator

__all__ = ["FastSingleEstimator"]

_LUMA = tuple(float(w) for w in LUMA)


def _solve2(g00: Tensor, g0y: Tensor, yy: Tensor, b0: Tensor, yb: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``min_{a, s >= 0} [a s] M [a s]^T - 2 (a b0 + s yb)``, ``M = [[g00, g0y], [g0y, yy]]`` (broadcasting).

    The numpy solver's case analysis and tie rule (:func:`facelight_torch.light.kernels._solve2`): the interior
    solution if it is feasible, else light only (a = 0) if it is no worse than ambient only (s = 0).
    Returns (f, a, s).
    """
    det = g00 * yy - g0y * g0y
    det_ok = det > 1e-12 * (g00 * yy)
    inv = 1.0 / torch.where(det_ok, det, 1.0)
    a = (yy * b0 - g0y * yb) * inv
    s = (g00 * yb - g0y * b0) * inv
    f_int = -(a * b0 + s * yb)
    a_only = torch.clamp_min(b0, 0.0) / g00
    s_only = torch.clamp_min(yb, 0.0) / yy
    f_a = -a_only * b0
    f_s = -s_only * yb
    feas = det_ok & (a >= 0) & (s >= 0)
    use_s = f_s <= f_a
    f = torch.where(feas, f_int, torch.minimum(f_s, f_a))
    a = torch.where(feas, a, torch.where(use_s, 0.0, a_only))
    s = torch.where(feas, s, torch.where(use_s, s_only, 0.0))
    return f, a, s


def _sym3_min_eigenvalue(A: Tensor) -> Tensor:
    """Smallest eigenvalue of a symmetric 3x3 matrix (closed form, float32 trigonometry; see
    :func:`facelight_torch.light.torch_estimator.sym3_min_eigenvalue`). For traceless B, ``det B = tr(B^3) / 3``."""
    A = A.to(torch.float32)
    eye = torch.eye(3, dtype=A.dtype)
    q = (A * eye).sum() / 3
    B = A - q * eye
    p2 = (B * B).sum() / 6
    p = torch.sqrt(p2)
    det = (B * (B @ B)).sum() / 3
    r = torch.clamp(det / torch.clamp_min(2 * p2 * p, 1e-30), -1.0, 1.0)
    return q + 2 * p * torch.cos(torch.acos(r) / 3 + 2 * math.pi / 3)


class FastSingleEstimator(nn.Module):
    """One frame's ``single`` estimate with precomputed frame-independent terms (see the module docstring).

    Args:
        T: (J, K) RTF matrix (K = (L + 1)^2, L >= 1).
        settings: estimator settings (``solver`` must be ``"single"``, ``robust`` False).
        position_weights: optional (J,) prior weights (as in :class:`LightEstimator`).
        gamma: camera gamma applied to uint8 / 255 (a 256-entry table).
        footprint, eye_per_spread: sampling radius in eye distances, eye distance / RMS spread of the points.
        dtype: dtype of the solve (sampling is float32).

    Shapes:
        forward(image (H, W, 3) uint8 BGR, points (J, 2) float32) -> dict of ``sh`` (3, K) rows R, G, B,
        ``direction`` (3,), ``intensity`` (1,), ``confidence`` (1,), ``status`` (1,) int32, ``ambient`` (1,),
        ``rms`` (1,) (the interface of :class:`~export.wrapper.EstimatorOnnxModel`).

    Example:
        >>> est = FastSingleEstimator(T, EstimatorSettings(solver="single"))
        >>> out = est(torch.zeros(64, 48, 3, dtype=torch.uint8), torch.rand(T.shape[0], 2) * 40)
        >>> int(out["status"][0])      # a black image
        2
    """

    def __init__(self, T: np.ndarray, settings: EstimatorSettings | None = None,
                 position_weights: np.ndarray | None = None, gamma: float = 1.0, footprint: float = 0.06,
                 eye_per_spread: float = 1.0, dtype: torch.dtype = torch.float64) -> None:
        super().__init__()
        s = settings or EstimatorSettings()
        s.validate()
        if s.solver != "single" or s.robust or s.polish:
            raise ValueError(f"FastSingleEstimator implements solver 'single' without robust weights or polish, got "
                             f"solver={s.solver!r} robust={s.robust} polish={s.polish}")
        if not (math.isfinite(gamma) and gamma > 0):
            raise ValueError(f"gamma must be a finite number > 0, got {gamma!r}")
        ref = LightEstimator(np.asarray(T, np.float64), s, position_weights)  # grids, whitening, caches
        self.settings = s
        self.J, self.K = ref.J, ref.K
        self.degree = ref.degree
        self.cdtype = dtype
        D = len(ref.dirs)
        self.D = D
        t = lambda a, dt=dtype: torch.from_numpy(np.ascontiguousarray(a)).to(dt)  # noqa: E731
        Tw = ref.T  # whitened rows (J, K)
        self.register_buffer("Tw", t(Tw))
        self.register_buffer("Tp", t(Tw * ref.sqrt_p[:, None]))  # b = (W I)^T (T sqrt_p^2)
        self.register_buffer("p", t(ref.sqrt_p ** 2))
        self.register_buffer("G_full", t(ref._G_full))
        self.register_buffer("YdirsT", t(ref.Ydirs.T))
        self.register_buffer("TY", t(Tw @ ref.Ydirs.T))  # (J, D): T Y^T of the coarse grid (row gathers are fast)
        # coarse + fine directions in one table; row d of `cand` = [d, D + fine neighbours of d]
        self.register_buffer("Yall", t(np.concatenate([ref.Ydirs, ref.Yfine])))
        self.register_buffer("dirs_all", t(np.concatenate([ref.dirs, ref.fine_dirs]), torch.float32))
        self.register_buffer("YG0_all", t(np.concatenate([ref._YG0_full, ref._YG0_fine])))
        self.register_buffer("yGy_all", t(np.concatenate([ref._yGy_full, ref._yGy_fine])))
        self.register_buffer("YG0_coarse", t(ref._YG0_full))
        self.register_buffer("yGy_coarse", t(ref._yGy_full))
        cand = np.concatenate([np.arange(D)[:, None], D + ref.fine_nb], 1)
        self.register_buffer("cand", torch.from_numpy(cand.astype(np.int64)))
        # uint8 -> linear: a 256-entry table (the tap mean included), or for gamma 1 one scale in the weights
        self.linear = abs(float(gamma) - 1.0) < 1e-12
        lut = (np.arange(256, dtype=np.float64) / 255.0) ** float(gamma) / len(FOOTPRINT)
        self.register_buffer("lut", torch.from_numpy(lut.astype(np.float32)))
        self.wscale = 1.0 / (255.0 * len(FOOTPRINT)) if self.linear else 1.0
        self.register_buffer("chan", torch.arange(3, dtype=torch.int64).reshape(3, 1, 1, 1))
        self.register_buffer("taps", torch.from_numpy(FOOTPRINT.T.astype(np.float32))[:, :, None])  # (2, 5, 1)
        # (4, 3) BGR channels -> [luminance, R, G, B]
        mix = np.array([[_LUMA[2], _LUMA[1], _LUMA[0]], [0, 0, 1], [0, 1, 0], [1, 0, 0]], np.float64)
        self.register_buffer("mix", t(mix))
        self.register_buffer("pen_fine", t(np.r_[0.0, np.ones(cand.shape[1] - 1)]))
        e0 = torch.zeros(self.K, dtype=dtype)
        e0[0] = 1.0
        self.register_buffer("e0", e0)
        self.radius_per_spread = float(footprint) * float(eye_per_spread)
        self.lam_ref = float(ref._lam_ref)
        self.k_top = self.J - int(0.98 * (self.J - 1))  # the 98th percentile is the smallest of the k_top largest
        self.k_med = self.J // 2 + 1
        self.min_valid = float(max(self.K + 2, s.min_valid_fraction * self.J))

    @staticmethod
    def from_model(model, dtype: torch.dtype = torch.float64) -> "FastSingleEstimator":
        """From a :class:`~facelight_torch.light.model.FaceLightModel`."""
        return FastSingleEstimator(model.T, model.settings, model.position_weights, model.gamma, model.footprint,
                                   model.eye_per_spread, dtype)

    # ------------------------------------------------------------------ sampling
    def sample(self, image: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        """Footprint samples (J, 3) float32 in the image's channel order and inside (J,) bool (as
        :meth:`~facelight_torch.light.torch_estimator.TorchLightEstimator.sample`)."""
        v, inside = self.sample_rows(image, points)
        return v.T, inside

    def sample_rows(self, image: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        """Footprint samples (3, J) float32, rows in the image's channel order (the table's gamma, the tap mean
        included) and inside (J,) bool (the point is finite and every tap lies in the image)."""
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"image must be (H, W, 3), got {tuple(image.shape)}")
        if points.ndim != 2 or tuple(points.shape) != (self.J, 2):
            raise ValueError(f"points must be ({self.J}, 2), got {tuple(points.shape)}")
        P = points.to(torch.float32).T  # (2, J)
        fin = (P - P) == 0  # False for NaN and infinity
        finj = fin.all(0)  # (J,)
        Pz = torch.where(finj, P, 0.0)
        n = finj.to(torch.float32).sum()
        ns = torch.clamp_min(n, 1.0)
        d = (Pz - Pz.sum(1, keepdim=True) / ns) * finj.to(torch.float32)
        spread = torch.sqrt((d * d).sum() / ns) * (n >= 2).to(torch.float32)
        r = torch.clamp(self.radius_per_spread * spread, 0.0, 1e6)
        Pf = torch.where(finj, P, -1e6)  # non-finite -> far outside
        tp = Pf[:, None, :] + (r * self.taps - PIXEL_CENTRE)  # (2, 5, J): every tap, pixel-index coordinates
        Hf = torch.as_tensor(image.shape[0]).to(torch.float32)
        Wf = torch.as_tensor(image.shape[1]).to(torch.float32)
        lim = torch.stack([Wf, Hf]).reshape(2, 1, 1) - 1  # (2, 1, 1)
        inside = ((tp >= 0) & (tp <= lim)).to(torch.float32).amin((0, 1)) > 0  # (J,)
        tc = torch.minimum(torch.clamp_min(tp, 0.0), lim)
        t0 = torch.minimum(torch.floor(tc), torch.clamp_min(lim - 1, 0.0))
        f = tc - t0  # (2, 5, J)
        g = torch.cat([1 - f, f])  # (4, 5, J): 1 - fx, 1 - fy, fx, fy
        w = (g[[0, 2, 0, 2]] * g[[1, 1, 3, 3]]).reshape(20, self.J)  # corner weights x0y0, x1y0, x0y1, x1y1
        # flat byte index of channel 0 at (x0, y0); the other corners and channels are fixed offsets
        W3 = 3 * torch.as_tensor(image.shape[1])
        dx = 3 * torch.clamp(torch.as_tensor(image.shape[1]) - 1, 0, 1)  # x1 = min(x0 + 1, W - 1)
        dy = W3 * torch.clamp(torch.as_tensor(image.shape[0]) - 1, 0, 1)
        t0i = t0.to(torch.int64)
        base = t0i[1] * W3 + t0i[0] * 3  # (5, J)
        off = torch.stack([dx * 0, dx, dy, dx + dy]).reshape(1, 4, 1, 1) + self.chan  # (3, 4, 1, 1)
        idx = (base + off).reshape(-1)  # (3 * 4 * 5 * J,): channel-major, every broadcast on leading axes
        pix = torch.gather(image.reshape(-1), 0, idx)
        if self.linear:
            vals = pix.to(torch.float32)  # the scale 1 / (255 * 5) is in the weights
        else:
            vals = torch.gather(self.lut, 0, pix.to(torch.int64))
        v = (vals.reshape(3, 20, self.J) * (w * self.wscale)).sum(1)  # (3, J) channel rows B, G, R
        return v, inside

    # ------------------------------------------------------------------ the estimate
    def forward(self, image: Tensor, points: Tensor) -> dict:
        """One frame (see the class docstring)."""
        st = self.settings
        dt = self.cdtype
        v32, inside = self.sample_rows(image, points)
        ok = inside & (v32.amax(0) < st.saturation)  # values from the table are finite and >= 0
        okf = ok.to(dt)
        I4 = self.mix @ v32.to(dt)  # (4, J): luminance, R, G, B
        lum = I4[0]
        n = okf.sum()
        p98 = torch.topk(lum * inside.to(dt), self.k_top).values.min()
        low = torch.topk(lum + (1.0 - okf) * 1e30, self.k_med, largest=False).values  # valid values first
        ni = n.to(torch.int64)
        mid = torch.clamp(torch.stack([(ni - 1) // 2, ni // 2]), 0, self.k_med - 1)
        med = low[mid].mean()
        mean = (lum * okf).sum() / torch.clamp_min(n, 1.0)
        scale = torch.where(med > 1e-4, med, mean)
        dark = (p98 < st.black_level) | ~(scale > 1e-4)
        status = torch.where(n < self.min_valid, float(STATUS_TOO_FEW),
                             torch.where(dark, float(STATUS_TOO_DARK), float(STATUS_OK)))
        inv_scale = 1.0 / torch.where(status == STATUS_OK, scale, 1.0)
        # right-hand sides of luminance and R, G, B in one MatMul; c = y^T W y of the luminance
        B4 = ((I4 * okf) @ self.Tp) * inv_scale  # (4, K)
        c = (okf * lum * lum * self.p).sum() * (inv_scale * inv_scale)
        # the m missing rows: exact downdate of the all-valid terms
        bad = torch.nonzero(okf == 0)[:, 0]  # (m,)
        Tb = self.Tw[bad]  # (m, K)
        G = self.G_full - Tb.T @ Tb
        g00 = G[0, 0]
        Pb = self.TY[bad]  # (m, D)
        YG0 = self.YG0_coarse - (Tb[:, :1].T @ Pb)[0]  # 2-D products: onnxruntime's mat-vec is slow
        yGy = self.yGy_coarse - (Pb * Pb).sum(0)
        b = B4[0]
        fco, _, sco = _solve2(g00, YG0, yGy, b[0], (b[None] @ self.YdirsT)[0])
        best = torch.argmin(fco)
        # the fine grid around the winner (candidate 0 = the winner itself), for all four rows
        ci = self.cand[best]  # (1 + n,)
        Yc = self.Yall[ci]  # (1 + n, K)
        Pc = Yc @ Tb.T  # (1 + n, m)
        YG0c = self.YG0_all[ci][:, None] - Pc @ Tb[:, :1]
        yGyc = (self.yGy_all[ci] - (Pc * Pc).sum(1))[:, None]
        fc, ac, sc = _solve2(g00, YG0c, yGyc, B4[:, 0], Yc @ B4.T)  # (1 + n, 4)
        # the fine candidates only count when the coarse winner has a directional part (the numpy rule)
        pen = self.pen_fine * (sco[best] <= 0).to(dt) * 1e30
        i = torch.argmin(fc[:, 0] + pen)
        a, s = ac[i], sc[i]  # (4,)
        Y = Yc[i]
        has = s[0] > 0
        hasf = has.to(dt)
        a = torch.where(has, a, torch.clamp_min(B4[:, 0], 0.0) / g00)  # no light: ambient only per row
        s = s * hasf
        sc_ = 1.0 / inv_scale
        sh = (a[1:, None] * self.e0 + s[1:, None] * Y) * sc_  # (3, K) rows R, G, B
        direction = self.dirs_all[self.cand[best][i]] * has.to(torch.float32)
        intensity = s[0] * Y[1:4].norm() * (sc_ / C1)
        rms = torch.sqrt(torch.clamp_min(fc[i, 0] + c, 0.0) / torch.clamp_min(n, 1e-12))
        info = torch.clamp_min(_sym3_min_eigenvalue(G[1:4, 1:4]), 0.0).to(dt)
        rel = torch.clamp(info * (1.0 / max(self.lam_ref, 1e-300)), max=1.0)
        conf = (n / self.J) * torch.sqrt(rel) / (1.0 + (rms * (0.5 / st.noise_sigma)) ** 2)
        conf = torch.clamp(conf * hasf, 0.0, 1.0)
        tot = sh.sum() + conf + rms
        status = torch.where((status == STATUS_OK) & ~((tot - tot) == 0), float(STATUS_NUMERICAL), status)
        good = status == STATUS_OK
        f32 = torch.float32
        z = torch.zeros((), dtype=f32)
        return {"sh": torch.where(good, sh.to(f32), z), "direction": torch.where(good, direction, z),
                "intensity": torch.where(good, intensity.to(f32), z).reshape(1),
                "confidence": torch.where(good, conf.to(f32), z).reshape(1),
                "status": status.to(torch.int32).reshape(1),
                "ambient": torch.where(good, ((a[0] + s[0] * Y[0]) * sc_).to(f32), z).reshape(1),  # band 0
                "rms": torch.where(good, rms.to(f32), z).reshape(1)}
