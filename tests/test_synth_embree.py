"""The render's shadow rays through Embree's C API (``synth/embree.py``) against trimesh's own embree ray cast (the
path they replace, ``trimesh.ray.ray_pyembree``): the same hits ray for ray, the same visibility and ambient
occlusion; and the freckles over a k-d tree against every vertex x every spot."""
from __future__ import annotations

import numpy as np
import pytest

trimesh = pytest.importorskip("trimesh")
from trimesh.ray.ray_pyembree import RayMeshIntersector  # noqa: E402

from facelight_torch.synth import embree, shadows  # noqa: E402

pytestmark = pytest.mark.skipif(not embree.available(), reason="Embree 4 library of embreex not found")


def _bumpy_sphere(seed: int = 0) -> trimesh.Trimesh:
    """An icosphere (radius ~50, like a face in mm) with random bumps: rays graze, hit and miss it."""
    m = trimesh.creation.icosphere(subdivisions=3, radius=50.0)
    rng = np.random.default_rng(seed)
    v = m.vertices * (1 + 0.15 * rng.random((len(m.vertices), 1)))
    return trimesh.Trimesh(v + np.array([3.0, -7.0, -900.0]), m.faces, process=False)


@pytest.mark.parametrize("n", [1, 15, 16, 17, 1000, 4097])
def test_hits_equal_trimesh_ray_for_ray(n):
    """Random rays from around and inside the mesh; counts around the 16-ray packets' edges."""
    mesh = _bumpy_sphere(n)
    rng = np.random.default_rng(n)
    o = mesh.vertices[rng.integers(0, len(mesh.vertices), n)] + rng.normal(0, 8.0, (n, 3))
    d = rng.normal(0, 1, (n, 3)) * rng.uniform(0.1, 5.0, (n, 1))  # not unit: both unitise
    ref = RayMeshIntersector(mesh).intersects_any(o, d)
    with embree.MeshRayCaster(mesh.vertices, mesh.faces) as caster:
        got = caster.intersects_any(o, d)
    assert got.dtype == bool and got.shape == (n,)
    np.testing.assert_array_equal(got, ref)
    assert 0 < ref.sum() < n or n < 20  # the set has hits and misses


def _reference_visibility(V, F, P, N, D, offset=0.4):
    """ray_visibility as it was written on trimesh (one RayMeshIntersector per call)."""
    inter = RayMeshIntersector(trimesh.Trimesh(np.asarray(V, np.float64), np.asarray(F), process=False))
    vis = np.zeros((len(P), len(D)))
    for i, d in enumerate(D):
        front = (N @ d) > 0
        if front.any():
            o = P[front] + offset * (N[front] + d[None])
            vis[front, i] = 1.0 - inter.intersects_any(o, np.repeat(d[None], len(o), axis=0))
    return vis


def test_visibility_and_ambient_occlusion_equal_trimesh():
    mesh = _bumpy_sphere(3)
    V, F = mesh.vertices, mesh.faces
    N = np.asarray(mesh.vertex_normals)
    D = np.array([[0.3, 0.8, 0.5], [-0.9, 0.1, 0.42], [0.0, 0.0, 1.0]])
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    vis = shadows.ray_visibility(V, F, V, N, D)
    ref = _reference_visibility(V, F, V, N, D)
    np.testing.assert_array_equal(vis, ref)
    assert 0 < (ref[(N @ D.T) > 0] == 0).sum()  # the bumps cast shadows
    from facelight_torch.light.sh_numpy import fibonacci_sphere_np

    dirs = fibonacci_sphere_np(16)
    ao = shadows.ambient_occlusion(V, F, N, 16)
    w = np.clip(N @ dirs.T, 0, None)
    ref_ao = (_reference_visibility(V, F, V, N, dirs) * w).sum(1) / np.maximum(w.sum(1), 1e-9)
    np.testing.assert_array_equal(ao, ref_ao)


def test_the_face_model_shadows_equal_trimesh(sfm_dir):
    """The SFM mean face, as the renderer casts (subdivided points against the base mesh), three lights."""
    from facelight_torch.synth.facemodel import FaceModel
    from facelight_torch.synth.mesh import MeshTopology

    fm = FaceModel.load(sfm_dir)
    topo = MeshTopology(fm.triangles, fm.num_vertices, 1)
    base = fm.mean.astype(np.float64) + np.array([0.0, 0.0, -1000.0])
    P, N = topo.subdivide_vertices(base), topo.normals(base)
    D = np.array([[0.7, 0.2, 0.68], [-0.5, 0.6, 0.62], [0.05, -0.3, 0.95]])
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    np.testing.assert_array_equal(shadows.ray_visibility(base, fm.triangles, P, N, D),
                                  _reference_visibility(base, fm.triangles, P, N, D))


def test_bad_input_and_closed_caster():
    mesh = _bumpy_sphere()
    with pytest.raises(ValueError, match="vertices must be"):
        embree.MeshRayCaster(mesh.vertices[:, :2], mesh.faces)
    caster = embree.MeshRayCaster(mesh.vertices, mesh.faces)
    with pytest.raises(ValueError, match="origins and directions"):
        caster.intersects_any(np.zeros((3, 3)), np.ones((2, 3)))
    caster.close()
    with pytest.raises(RuntimeError, match="closed"):
        caster.intersects_any(np.zeros((1, 3)), np.ones((1, 3)))


def test_spots_equal_every_vertex_against_every_spot():
    """The k-d tree's spots against the definition: the largest amp exp(-(d/r)^2) over all spots, per vertex."""
    from facelight_torch.synth.skin import SPOT_REACH, _spots

    rng = np.random.default_rng(5)
    pos = rng.uniform(-60, 60, (6000, 3)) * np.array([1.0, 1.3, 0.4])
    weight = rng.random(6000)
    for seed, n in ((1, 40), (2, 199), (3, 1)):
        got = _spots(np.random.default_rng(seed), pos, weight, n, (0.6, 1.8))
        r = np.random.default_rng(seed)  # the same draws, in the same order
        w = weight / weight.sum()
        centres = pos[r.choice(len(pos), size=n, p=w)]
        radii, amp = r.uniform(0.6, 1.8, n), r.uniform(0.4, 1.0, n)
        d = np.linalg.norm(pos[:, None, :] - centres[None], axis=2)
        ref = (np.exp(-(d / radii) ** 2) * amp).max(axis=1)
        near = ref > np.exp(-SPOT_REACH ** 2)
        np.testing.assert_array_equal(got[near], ref[near])  # bit for bit where a spot reaches
        assert np.abs(got[~near] - ref[~near]).max(initial=0) <= np.exp(-SPOT_REACH ** 2)
        assert near.sum() > n  # the spots cover vertices
    assert not _spots(np.random.default_rng(0), pos, np.zeros(6000), 10, (0.6, 1.8)).any()


def test_trimesh_fallback_gives_the_same_visibility(monkeypatch):
    """Without Embree's library, ray_visibility casts with trimesh, as before: the same answers."""
    mesh = _bumpy_sphere(7)
    N = np.asarray(mesh.vertex_normals)
    D = np.array([[0.0, 0.6, 0.8], [0.8, 0.0, 0.6]])
    direct = shadows.ray_visibility(mesh.vertices, mesh.faces, mesh.vertices, N, D)
    monkeypatch.setattr(embree, "available", lambda: False)
    np.testing.assert_array_equal(shadows.ray_visibility(mesh.vertices, mesh.faces, mesh.vertices, N, D), direct)


def test_face_model_shape_names_bad_coefficients(sfm_dir):
    from facelight_torch.errors import InputError
    from facelight_torch.synth.facemodel import FaceModel

    fm = FaceModel.load(sfm_dir)
    E = len(fm.blendshapes)
    with pytest.raises(InputError, match=rf"expression weights must be \(E',\) with E' <= {E}, got \({E + 1},\)"):
        fm.shape(None, np.zeros(E + 1))
