"""Derive the SFM <-> FaceMesh correspondence (:mod:`facelight_torch.synth.correspondence`) from renders.

Synthetic faces (random identities, neutral expression, frontal pose, soft near-frontal light) are rendered with
:class:`facelight_torch.synth.renderer.FaceRenderer`; FaceMesh is run on each render and the camera ray through
every detected landmark is cast onto the mesh (embree via ``trimesh.ray``). The hit points are carried to the mean
shape through their triangle + barycentrics, averaged over the renders (median per coordinate), and snapped to
the closest point of the mean surface.

Example:
    $ python -m facelight_torch.synth.correspondence_build --views 24
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from facelight_torch.errors import FacelightError
from facelight_torch.light.core import UNIFORM_SH0
from facelight_torch.synth.correspondence import NUM_LANDMARKS, Correspondence, default_path, save_correspondence

__all__ = ["cast_landmarks", "build_correspondence", "main"]


def _closest_on_mesh(mesh_v: np.ndarray, faces: np.ndarray, pts: np.ndarray, k: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Closest surface point of a mesh to each point: (triangle ids (n,), barycentric (n, 3))."""
    import trimesh

    tri_of_vertex = [[] for _ in range(len(mesh_v))]
    for t, f in enumerate(faces):
        for v in f:
            tri_of_vertex[v].append(t)
    out_t = np.zeros(len(pts), np.int64)
    out_b = np.zeros((len(pts), 3))
    for i, p in enumerate(pts):
        near = np.argsort(np.linalg.norm(mesh_v - p, axis=1))[:k]
        cand = np.unique(np.concatenate([tri_of_vertex[v] for v in near]))
        tris = mesh_v[faces[cand]]
        cp = trimesh.triangles.closest_point(tris, np.repeat(p[None], len(cand), axis=0))
        j = int(np.argmin(np.linalg.norm(cp - p, axis=1)))
        out_t[i] = cand[j]
        out_b[i] = trimesh.triangles.points_to_barycentric(tris[j:j + 1], cp[j:j + 1])[0]
    out_b = np.clip(out_b, 0, None)
    out_b /= out_b.sum(axis=1, keepdims=True)
    return out_t, out_b


def cast_landmarks(renderer, verts_cam: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cast camera rays through pixel positions ``uv`` (n, 2) onto the camera-frame SFM mesh ``verts_cam``.

    Returns (hit mask (n,), triangle ids (n,), barycentric (n, 3)); rows without a hit are zero.
    """
    import trimesh
    from trimesh.ray.ray_pyembree import RayMeshIntersector

    faces = renderer.fm.triangles
    mesh = trimesh.Trimesh(verts_cam, faces, process=False)
    d = renderer.camera.ray(uv)
    o = np.zeros_like(d)
    loc, idx_ray, idx_tri = RayMeshIntersector(mesh).intersects_location(o, d, multiple_hits=False)
    hit = np.zeros(len(uv), bool)
    tris = np.zeros(len(uv), np.int64)
    bary = np.zeros((len(uv), 3))
    hit[idx_ray] = True
    tris[idx_ray] = idx_tri
    if len(idx_ray):
        bary[idx_ray] = trimesh.triangles.points_to_barycentric(verts_cam[faces[idx_tri]], loc)
    return hit, tris, bary


def build_correspondence(model_dir: str | Path | None = None, views: int = 24, seed: int = 12345,
                         verbose: bool = True) -> Correspondence:
    """Derive the correspondence from ``views`` renders (see the module docstring). Takes ~1 s per 8 views."""
    from facelight_torch.synth.config import SyntheticConfig
    from facelight_torch.synth.renderer import FaceRenderer

    cfg = SyntheticConfig(seed=seed, images_per_identity=1)
    cfg = replace(
        cfg,
        face=replace(cfg.face, expression_prob=0.0, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, shape_sigma=0.8),
        camera=replace(cfg.camera, jpeg_prob=0.0, shift_jitter_px=0.0, scale_jitter=0.0, read_noise_range=(0.001, 0.001),
                       shot_noise_range=(0.0, 0.0), exposure_jitter=0.0, exposure_target_range=(0.8, 0.8),
                       background_range=(0.15, 0.15)),
    )
    from facelight_torch.light.sh import azel_to_direction

    with FaceRenderer(cfg, model_dir, correspondence=None) as r:
        mean = r.fm.mean.astype(np.float64)
        faces = r.fm.triangles
        samples = [[] for _ in range(NUM_LANDMARKS)]
        rng = np.random.default_rng(seed)
        n_ok = 0
        for i in range(views):
            sc = r.sample_scene(i)
            az, el = rng.uniform(-20, 20), rng.uniform(-10, 25)
            sc.light_dirs = azel_to_direction(float(az), float(el)).numpy().reshape(1, 3)
            sc.light_rgb = np.full((1, 3), 1.0)
            sc.env_sh = np.zeros_like(sc.env_sh)
            sc.env_sh[:, 0] = 0.5 / np.pi * UNIFORM_SH0
            out = r.render(sc)
            if not np.isfinite(out["landmarks"]).all():
                continue
            n_ok += 1
            ident = r.identity(sc.identity)
            base = r.fm.shape(ident.coeffs, sc.expression.astype(np.float32)).astype(np.float64)
            verts, _ = r.place(base, sc)
            hit, tris, bary = cast_landmarks(r, verts, out["landmarks"].astype(np.float64))
            on_mean = np.einsum("nk,nkd->nd", bary, mean[faces[tris]])
            for k in np.nonzero(hit)[0]:
                samples[k].append(on_mean[k])
        if n_ok == 0:
            raise FacelightError("FaceMesh found no face in any correspondence render; cannot build the correspondence")
        hits = np.array([len(s) for s in samples], np.int32)
        missing = np.nonzero(hits == 0)[0]
        if len(missing):
            raise FacelightError(f"landmarks {missing.tolist()[:10]}... never hit the SFM mesh in {n_ok} renders")
        avg = np.stack([np.median(np.stack(s), axis=0) for s in samples])
        spread = np.array([np.median(np.linalg.norm(np.stack(s) - a, axis=1)) for s, a in zip(samples, avg)], np.float32)
        tris, bary = _closest_on_mesh(mean, faces, avg)
    if verbose:
        print(f"correspondence from {n_ok}/{views} renders: hits per landmark min {hits.min()}, "
              f"spread median {np.median(spread):.2f} mm, 95th {np.percentile(spread, 95):.2f} mm")
    return Correspondence(tris.astype(np.int32), bary.astype(np.float32), hits, spread)


def main(argv: list[str] | None = None) -> int:
    """``python -m facelight_torch.synth.correspondence_build [--views N] [--out PATH]``: rebuild the bundled file."""
    ap = argparse.ArgumentParser(prog="python -m facelight_torch.synth.correspondence_build", description=__doc__.split("\n")[0])
    ap.add_argument("--views", type=int, default=24, help="number of renders to average (default 24)")
    ap.add_argument("--seed", type=int, default=12345)
    ap.add_argument("--model-dir", default=None, help="SFM folder (default: shared_dir()/facemodels/sfm)")
    ap.add_argument("--out", default=None, help=f"output path (default {default_path()})")
    a = ap.parse_args(argv)
    try:
        c = build_correspondence(a.model_dir, a.views, a.seed)
        p = save_correspondence(c, a.out)
    except FacelightError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {p} ({p.stat().st_size} bytes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
