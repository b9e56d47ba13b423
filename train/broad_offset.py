"""The broad (``lobes``) light's bias on environment-lit faces, measured on the training renderer's faces.

On faces lit by a whole environment the ``lobes`` light (:class:`~facelight_torch.light.estimator.LightEstimator`)
gets its first band wrong in a systematic way: relative to its band 0 it is too frontal and too low (the RTFs
were fitted on lights from the front; light from behind and below reaches the sampled positions little). The
mean error is larger than its spread over faces, so it is removed from what the lobes light reports
(``EstimatorSettings.lobe_offset``: per channel ``E[1:4] -= offset * E[0]``, band 1 over band 0 in the basis
order y, z, x).

The offset is fitted here on the project's own training renderer (:mod:`facelight_torch.synth.renderer`,
environment-only light: a broad main lobe, weaker lobes and an ambient part, degree-2 SH, attenuated by ambient
occlusion; the default face poses; a linear camera), never on an evaluation set: every face's true light is
turned into the head frame (the estimator's frame) with the render's pose, the model's ``lobes`` light is
estimated from the face's detected landmarks, and the offset is the mean of ``E_est[1:4] / E_est[0] -
E_true[1:4] / E_true[0]`` over the faces (luminance). Measured and used on the independent plain-pyrender scenes of
:mod:`facelight_torch.apps.lightscore` (reports/bench/hard_cases.md, round 4).

Run: ``python -m train.broad_offset --model models/default.npz --out models/default.npz [--faces 240]
[--seed 0]`` (about 1 minute on 2 cores; prints the offset, its spread and the irradiance error before / after on
the renders it was fitted on).

Example:
    >>> est = np.zeros((2, 1, 9)); est[:, 0, 0] = 1.0; est[:, 0, 2] = [0.3, 0.5]    # band-1 z / band 0: 0.3, 0.5
    >>> true = np.zeros((2, 1, 9)); true[:, 0, 0] = 2.0                          # no band 1
    >>> band1_offset(est, true)                                                # mean (y, z, x) error
    array([0. , 0.4, 0. ])
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

__all__ = ["band1_offset", "environment_faces", "fit_broad_offset", "main"]


def band1_offset(est: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Mean band-1-over-band-0 error (3,) (basis order y, z, x) of estimated lights ``est`` against true lights
    ``true``, both (N, C, K) (C = 1 grey or 3 RGB, luminance taken), over the N faces whose true and estimated
    band 0 are > 0."""
    from facelight_torch.errors import InputError
    from facelight_torch.light.core import LUMA

    e, t = np.asarray(est, np.float64), np.asarray(true, np.float64)
    if e.ndim != 3 or t.shape[0] != e.shape[0] or t.shape[1] != e.shape[1] or min(e.shape[2], t.shape[2]) < 4:
        raise InputError(f"est and true must be (N, C, K >= 4) with the same N and C, got {e.shape} and {t.shape}")

    def lum(x):
        return x[:, 0] if x.shape[1] == 1 else np.einsum("c,nck->nk", np.asarray(LUMA, np.float64), x)

    le, lt = lum(e), lum(t)
    ok = (le[:, 0] > 0) & (lt[:, 0] > 0)
    if not ok.any():
        raise InputError("no light with a positive band 0")
    return np.mean(le[ok, 1:4] / le[ok, :1] - lt[ok, 1:4] / lt[ok, :1], axis=0)


def environment_faces(n: int, seed: int = 0, progress: bool = True):
    """``n`` faces of the training renderer under environment-only light (default poses, linear camera): yields
    ``(image (H, W, 3) uint8 BGR, landmarks (468, 2) px or NaN, sh_head (3, 25))`` with the true light turned into
    the head frame by the render's pose. Needs the Surrey Face Model and EGL."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from tqdm import tqdm

    from facelight_torch.face.head_frame import head_pose
    from facelight_torch.light.sh_numpy import sh_rotation_np
    from facelight_torch.synth.config import SyntheticConfig
    from facelight_torch.synth.renderer import FaceRenderer

    cfg = SyntheticConfig()
    cfg.seed = int(seed)
    cfg.light.yale_prob = cfg.light.sphere_prob = cfg.light.multi_prob = 0.0
    cfg.light.environment_prob = 1.0
    cfg.camera.gamma_range = (1.0, 1.0)  # the model's gamma is 1 (a linear camera, as Yale B)
    with FaceRenderer(cfg) as r:
        for i in tqdm(range(n), desc="environment faces", disable=not progress):
            o = r.render(i)
            R_head = head_pose(np.asarray(o["rotation"], np.float64))
            sh = np.asarray(o["sh"], np.float64)
            yield o["image"], np.asarray(o["landmarks"], np.float64), sh @ sh_rotation_np(R_head.T, 4)


def fit_broad_offset(model, n: int = 240, seed: int = 0, progress: bool = True) -> tuple[np.ndarray, dict]:
    """The lobes light's mean band-1 error (3,) on ``n`` environment-lit training-renderer faces (see the module
    doc), estimated with ``model``'s T (its own ``lobe_offset`` ignored), and a dict of figures: ``faces`` used,
    ``sd`` (3,) of the per-face errors, sphere irradiance errors ``irradiance_before`` / ``irradiance_after``
    (mean relative RMS after the best scale, camera-facing half sphere of the head frame)."""
    from facelight_torch.light.scoring import best_scale, relative_rms, sh_irradiance, sphere_normals

    m = model.with_settings(solver="lobes", lobe_offset=None)
    ests, trues = [], []
    for img, lm, sh in environment_faces(n, seed, progress):
        if not np.isfinite(lm).all():
            continue
        r = m.estimate_image(img, lm)
        if r.usable:
            ests.append(r.sh)
            trues.append(sh[:, :r.sh.shape[1]])
    if len(ests) < 10:
        from facelight_torch.errors import FacelightError

        raise FacelightError(f"broad offset: only {len(ests)} of {n} faces usable")
    est, true = np.stack(ests), np.stack(trues)
    off = band1_offset(est, true)
    per = np.array([band1_offset(est[i:i + 1], true[i:i + 1]) for i in range(len(est))])
    N = sphere_normals()
    corr = est.copy()
    corr[:, :, 1:4] -= corr[:, :, :1] * off[None, None]

    def irr(E):
        out = []
        for e, t in zip(E, true):
            a, b = sh_irradiance(N, e[:, :9]), sh_irradiance(N, t[:, :9])
            out.append(relative_rms(best_scale(a, b) * a, b))
        return float(np.mean(out))

    return off, {"faces": len(est), "sd": per.std(0), "irradiance_before": irr(est), "irradiance_after": irr(corr)}


def main(argv: list[str] | None = None) -> int:
    from facelight_torch.light.model import FaceLightModel

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True, help="model file (.npz)")
    p.add_argument("--out", required=True, help="the model with the fitted lobe_offset (.npz; may be --model)")
    p.add_argument("--faces", type=int, default=240)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quiet", action="store_true")
    a = p.parse_args(argv)
    model = FaceLightModel.load(a.model)
    off, st = fit_broad_offset(model, a.faces, a.seed, progress=not a.quiet)
    model.with_settings(lobe_offset=[round(float(v), 4) for v in off]).save(a.out)
    print(f"lobe_offset (y, z, x) = {np.round(off, 4).tolist()} (sd over faces {np.round(st['sd'], 3).tolist()}) "
          f"from {st['faces']} of {a.faces} environment faces (seed {a.seed}); lobes irradiance error on them "
          f"{st['irradiance_before']:.3f} -> {st['irradiance_after']:.3f}; wrote {a.out}", file=sys.stdout)
    return 0


if __name__ == "__main__":
    from facelight_torch.errors import one_line_errors

    with one_line_errors("python -m train.broad_offset"):
        raise SystemExit(main())
