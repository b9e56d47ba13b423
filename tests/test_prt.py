"""PRT: analytic lobe on an unoccluded sphere, shadowing by an occluder, the content-keyed disk cache."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from facelight_torch.errors import InputError
from facelight_torch.render.prt import compute_transfer, default_cache_dir, vertex_normals
from facelight_torch.light.sh import fibonacci_sphere, project_directional, sh_basis


def _analytic(normals: np.ndarray, degree: int) -> np.ndarray:
    """PRT of an unoccluded vertex by direct quadrature: T_k(n) = integral of Y_k(w) max(n . w, 0) dw over the sphere
    (200k near-uniform directions; no clamped-cosine band constants involved)."""
    w = fibonacci_sphere(200_000, torch.float64).numpy()
    Y = sh_basis(torch.from_numpy(w), degree).numpy()  # (N, K)
    out = np.empty((len(normals), Y.shape[1]))
    for i in range(0, len(normals), 64):
        cos = np.clip(normals[i:i + 64].astype(np.float64) @ w.T, 0.0, None)  # (b, N)
        out[i:i + 64] = cos @ Y * (4 * np.pi / len(w))
    return out


@pytest.mark.parametrize("degree", [2, 4])
def test_unoccluded_sphere_matches_cosine_lobe(degree: int) -> None:
    s = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    n = vertex_normals(s.vertices, s.faces)
    want = _analytic(n, degree)
    # plain Monte Carlo estimator: error ~ pi * |Y| / sqrt(N) at worst, far less with the stratified lattice
    T = compute_transfer(s.vertices, s.faces, degree=degree, rays=256, exact_unoccluded=False, cache=False)
    assert T.shape == (len(s.vertices), (degree + 1) ** 2) and T.dtype == np.float32
    err = np.abs(T - want)
    assert err.max() < 0.03, err.max()
    assert err.mean() < 0.005, err.mean()
    # control-variate estimator: exact where nothing is occluded
    T2 = compute_transfer(s.vertices, s.faces, degree=degree, rays=64, cache=False)
    np.testing.assert_allclose(T2, want, atol=1e-5)
    # T . E = irradiance: E = delta light from +z -> irradiance = max(n.z, 0) (up to band-limiting)
    E = project_directional(torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), degree).numpy()
    irr = T2 @ E
    top = n[:, 2] > 0.99
    assert np.all(np.abs(irr[top] - 1.0) < 0.15)


def test_plane_under_sphere_shadows() -> None:
    s = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    plane = trimesh.creation.box(extents=[30.0, 30.0, 1.0])
    plane.apply_translation([0.0, 0.0, -10.6])  # just under the sphere's bottom
    free = compute_transfer(s.vertices, s.faces, degree=2, rays=128, cache=False)
    occ = compute_transfer(s.vertices, s.faces, occluders=[plane], degree=2, rays=128, cache=False)
    n = vertex_normals(s.vertices, s.faces)
    # light from straight below: the sphere's lower half is lit without the plane, shadowed with it
    E = project_directional(torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64), 2).numpy()
    low = n[:, 2] < -0.5
    assert (free @ E)[low].mean() > 0.5
    assert (occ @ E)[low].mean() < 0.5 * (free @ E)[low].mean()
    # the DC term (ambient occlusion x pi) drops near the plane and not at the top
    assert np.all(occ[low, 0] < free[low, 0] - 0.05)
    top = n[:, 2] > 0.99
    np.testing.assert_allclose(occ[top], free[top], atol=1e-5)
    # plain estimator agrees with the control-variate one within Monte Carlo noise
    plain = compute_transfer(s.vertices, s.faces, occluders=[(plane.vertices, plane.faces)], degree=2, rays=128,
                             exact_unoccluded=False, cache=False)
    assert np.abs(plain - occ).mean() < 0.01


def test_self_shadowing_concave() -> None:
    # two spheres touching: the inner sides shadow each other (object self-occlusion)
    a = trimesh.creation.icosphere(subdivisions=2, radius=5.0)
    b = a.copy()
    b.apply_translation([10.5, 0.0, 0.0])
    m = trimesh.util.concatenate([a, b])
    T = compute_transfer(m.vertices, m.faces, degree=2, rays=128, cache=False)
    n = vertex_normals(m.vertices, m.faces)
    inner = (n[:, 0] > 0.9) & (m.vertices[:, 0] < 5.25)
    assert inner.any() and np.all(T[inner, 0] < 0.8 * np.pi * 0.28209479)


def test_cache_identical_and_keyed_by_content(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("FACELIGHT_CACHE", str(tmp_path))
    assert default_cache_dir() == tmp_path / "prt"
    s = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    plane = trimesh.creation.box(extents=[100.0, 100.0, 1.0])
    plane.apply_translation([0.0, 0.0, -11.0])
    T1 = compute_transfer(s.vertices, s.faces, occluders=[plane], rays=64)
    files = list((tmp_path / "prt").glob("*.npy"))
    assert len(files) == 1 and not list((tmp_path / "prt").glob(".*tmp*"))
    # a cache hit returns the stored array bit for bit (poison the file to prove it is read)
    poisoned = T1.copy()
    poisoned[0, 0] = 123.0
    np.save(files[0], poisoned)
    assert compute_transfer(s.vertices, s.faces, occluders=[plane], rays=64)[0, 0] == 123.0
    np.save(files[0], T1)
    np.testing.assert_array_equal(compute_transfer(s.vertices, s.faces, occluders=[plane], rays=64), T1)
    # any change of content gives a new entry
    compute_transfer(s.vertices, s.faces, occluders=[plane], rays=64, seed=1)
    compute_transfer(s.vertices, s.faces, rays=64)
    v2 = s.vertices.copy()
    v2[0] += 0.01
    compute_transfer(v2, s.faces, occluders=[plane], rays=64)
    assert len(list((tmp_path / "prt").glob("*.npy"))) == 4
    # a corrupt entry is recomputed with a warning
    files[0].write_bytes(b"garbage")
    with pytest.warns(UserWarning, match="unreadable PRT cache"):
        T3 = compute_transfer(s.vertices, s.faces, occluders=[plane], rays=64)
    np.testing.assert_array_equal(T3, T1)


def test_errors_name_the_value() -> None:
    s = trimesh.creation.icosphere(subdivisions=1)
    with pytest.raises(InputError, match="degree"):
        compute_transfer(s.vertices, s.faces, degree=5, cache=False)
    with pytest.raises(InputError, match="out of range"):
        compute_transfer(s.vertices, s.faces + 1000, cache=False)
    with pytest.raises(InputError, match="occluder 0"):
        compute_transfer(s.vertices, s.faces, occluders=["nope"], cache=False)


def test_normals_and_rays_name_bad_shapes():
    import trimesh

    from facelight_torch.errors import InputError
    from facelight_torch.render.prt import RayCaster, vertex_normals

    s = trimesh.creation.icosphere(1)
    with pytest.raises(InputError, match=r"vertices \(V, 3\) and faces \(F, 3\), got \(42, 3\) and \(80, 2\)"):
        vertex_normals(s.vertices, s.faces[:, :2])
    rc = RayCaster([(s.vertices, s.faces)])
    with pytest.raises(InputError, match=r"both be \(N, 3\), got \(2, 3\) and \(3, 3\)"):
        rc.occluded(np.zeros((2, 3)), np.ones((3, 3)))
