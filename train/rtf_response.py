"""Where a render-trained model's RTFs differ from real faces': the response ``T Y(d)`` of a model against RTFs
re-fitted on Yale B at the same positions, per bin of the cosine between the light and each position's effective
normal (the band-1 direction of its RTF), each against its own normal and across; and the effective normals'
best common rotation and what is left after it.

``python -m train.rtf_response --model models/synthetic-only.npz`` (Yale B refit: ``configs/refine-headpose.yaml``'s
data, head-frame labels, closed form; about a minute). The numbers are a diagnosis on Yale B photographs, not a fit:
nothing is tuned with them.

Example:
    >>> effective_normals(np.array([[1.0, 0.0, 2.0, 0.0]]))
    array([[0., 0., 1.]])
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

__all__ = ["effective_normals", "response_table", "main"]

COS_BINS = (-1.0, -0.4, -0.2, -0.1, 0.0, 0.1, 0.2, 0.4, 0.6, 0.8, 1.01)


def effective_normals(T: np.ndarray) -> np.ndarray:
    """Unit band-1 directions (J, 3) (x, y, z) of RTFs ``T`` (J, K >= 4) (SH order y, z, x)."""
    n = np.asarray(T, np.float64)[:, [3, 1, 2]]
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def response_table(T_model: np.ndarray, T_real: np.ndarray, num_dirs: int = 2000) -> dict:
    """Response of two RTF sets (J, K) at the same positions to unit lights (front and sides: d_z > -0.5), binned
    by the cosine of the light with each set's own effective normal, normalised by the response at cos 0.8-1
    (the real set's room-light floor, its response below cos -0.4, subtracted first); plus the best rotation of the
    model's normals onto the real ones (degrees) and the mean angle before and after it."""
    from scipy.spatial.transform import Rotation

    from facelight_torch.light.sh_numpy import fibonacci_sphere_np, sh_basis_np

    K = min(T_model.shape[1], T_real.shape[1])
    L = int(round(K ** 0.5)) - 1
    d = fibonacci_sphere_np(num_dirs)
    d = d[d[:, 2] > -0.5]
    Y = sh_basis_np(d, L)
    nr, nm = effective_normals(T_real), effective_normals(T_model)
    Rr, Rm = Y @ T_real[:, :K].T, Y @ T_model[:, :K].T
    cr, cm = d @ nr.T, d @ nm.T
    floor = Rr[cr < -0.4].mean()
    top_r, top_m = Rr[cr >= 0.8].mean() - floor, Rm[cm >= 0.8].mean()
    rows = []
    for lo, hi in zip(COS_BINS[:-1], COS_BINS[1:]):
        sr, sm = (cr >= lo) & (cr < hi), (cm >= lo) & (cm < hi)
        rows.append({"cos": [lo, hi], "real": float((Rr[sr].mean() - floor) / top_r), "model": float(Rm[sm].mean() / top_m)})
    rot, _ = Rotation.align_vectors(nr, nm)
    ang = np.degrees(np.arccos(np.clip((nr * nm).sum(1), -1, 1)))
    ang2 = np.degrees(np.arccos(np.clip((nr * rot.apply(nm)).sum(1), -1, 1)))
    return {"rows": rows, "rotation_deg": np.degrees(rot.as_rotvec()).tolist(), "normal_angle_mean_deg": float(ang.mean()),
            "after_rotation_mean_deg": float(ang2.mean()), "normal_y_mean": [float(nr[:, 1].mean()), float(nm[:, 1].mean())],
            "normal_x_std": [float(nr[:, 0].std()), float(nm[:, 0].std())]}


def main(argv: list[str] | None = None) -> int:
    from facelight_torch.config import load_config
    from facelight_torch.light.model import FaceLightModel

    from .config import TrainConfig
    from .sim2real import refit_at

    ap = argparse.ArgumentParser(prog="python -m train.rtf_response")
    ap.add_argument("--model", type=Path, default=Path("models/synthetic-only.npz"))
    ap.add_argument("--config", type=Path, default=Path("configs/refine-headpose.yaml"), help="the real data to refit on")
    a = ap.parse_args(argv)
    m = FaceLightModel.load(a.model)
    cfg = load_config(TrainConfig, a.config)
    Tr = refit_at(m.positions, cfg, m.degree)
    ok = np.isfinite(Tr).all(1)
    r = response_table(m.T[ok], Tr[ok])
    print(f"{a.model}: {int(ok.sum())} positions; response / response at cos 0.8-1, each against its own normal")
    print("  cos bin          real   model")
    for row in r["rows"]:
        lo, hi = row["cos"]
        print(f"  [{lo:5.2f}, {hi:5.2f})  {row['real']:6.3f}  {row['model']:6.3f}")
    print(f"  effective normals: mean angle {r['normal_angle_mean_deg']:.1f} deg; best common rotation (rotvec, deg) "
          f"{np.round(r['rotation_deg'], 1).tolist()}, after it {r['after_rotation_mean_deg']:.1f} deg; mean normal y "
          f"real {r['normal_y_mean'][0]:+.3f} model {r['normal_y_mean'][1]:+.3f}; std of normal x real "
          f"{r['normal_x_std'][0]:.3f} model {r['normal_x_std'][1]:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
