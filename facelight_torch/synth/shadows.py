"""Cast shadows and ambient occlusion by ray casting against the face mesh (Embree, :mod:`facelight_torch.synth.embree`)."""
from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["ray_visibility", "ambient_occlusion"]


def ray_visibility(mesh_vertices: np.ndarray, mesh_faces: np.ndarray, points: np.ndarray, normals: np.ndarray,
                   dirs: np.ndarray, offset: float = 0.4, min_cos: float = 0.0) -> np.ndarray:
    """Shadow-ray visibility of directions ``dirs`` (k, 3) from ``points`` (V, 3) against a mesh, (V, k) float.

    Rays start ``offset`` (mesh units) off the surface along the normal and the ray; points whose normal faces
    away (``n.l <= min_cos``) get visibility 0 without a ray. Cast with Embree
    (:class:`facelight_torch.synth.embree.MeshRayCaster`: trimesh's embree ray cast, the same hits, without its
    per-call set-up), or with ``trimesh.ray`` when Embree's library cannot be loaded.
    """
    from facelight_torch.synth import embree

    if embree.available():
        inter: Any = embree.MeshRayCaster(mesh_vertices, mesh_faces)
    else:
        import trimesh
        from trimesh.ray.ray_pyembree import RayMeshIntersector

        inter = RayMeshIntersector(trimesh.Trimesh(np.asarray(mesh_vertices, np.float64), np.asarray(mesh_faces),
                                                   process=False))
    P = np.asarray(points, np.float64)
    N = np.asarray(normals, np.float64)
    D = np.asarray(dirs, np.float64).reshape(-1, 3)
    vis = np.zeros((len(P), len(D)))
    for i, d in enumerate(D):
        front = (N @ d) > min_cos
        if not front.any():
            continue
        o = P[front] + offset * (N[front] + d[None])
        hit = inter.intersects_any(o, np.repeat(d[None], len(o), axis=0))
        vis[front, i] = 1.0 - hit
    if isinstance(inter, embree.MeshRayCaster):
        inter.close()
    return vis


def ambient_occlusion(mesh_vertices: np.ndarray, mesh_faces: np.ndarray, normals: np.ndarray, n_dirs: int = 32,
                      offset: float = 0.4) -> np.ndarray:
    """Cosine-weighted ambient occlusion per vertex of a mesh, (V,) in [0, 1] (1 = fully open).

    ``n_dirs`` fixed well-spread directions; each vertex uses those in its upper hemisphere.
    """
    from facelight_torch.light.sh_numpy import fibonacci_sphere_np

    dirs = fibonacci_sphere_np(n_dirs)
    vis = ray_visibility(mesh_vertices, mesh_faces, mesh_vertices, normals, dirs, offset=offset)
    w = np.clip(normals @ dirs.T, 0, None)
    return (vis * w).sum(1) / np.maximum(w.sum(1), 1e-9)
