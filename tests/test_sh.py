"""SH conventions: orthonormality, band-1 layout, delta-light direction round trip, rotation, pictures."""
import math

import numpy as np
import pytest
import torch

from facelight_torch.light import sh


def gauss_sphere(n_theta=40, n_phi=80):
    """Gauss-Legendre in cos(theta) x uniform phi: exact for polynomials of degree < 2 n_theta."""
    x, w = np.polynomial.legendre.leggauss(n_theta)
    phi = (np.arange(n_phi) + 0.5) * 2 * math.pi / n_phi
    z, p = np.meshgrid(x, phi, indexing="ij")
    r = np.sqrt(1 - z ** 2)
    d = np.stack([r * np.cos(p), r * np.sin(p), z], -1).reshape(-1, 3)
    wt = (w[:, None] * np.full(n_phi, 2 * math.pi / n_phi)[None]).reshape(-1)
    return torch.from_numpy(d), torch.from_numpy(wt)


@pytest.mark.parametrize("L", [0, 1, 2, 3, 4])
def test_orthonormal_by_quadrature(L):
    d, w = gauss_sphere()
    Y = sh.sh_basis(d, L)
    G = (Y * w[:, None]).T @ Y
    assert torch.allclose(G, torch.eye((L + 1) ** 2, dtype=torch.float64), atol=1e-6)


def test_band1_layout_and_constants():
    c = math.sqrt(3 / (4 * math.pi))
    y = sh.sh_basis(torch.tensor([[0.6, 0.0, 0.8], [0.0, 1.0, 0.0]], dtype=torch.float64), 1)
    assert torch.allclose(y[0], torch.tensor([0.5 / math.sqrt(math.pi), 0, 0.8 * c, 0.6 * c], dtype=torch.float64))
    assert torch.allclose(y[1, 1], torch.tensor(c, dtype=torch.float64))


def test_delta_light_direction_round_trip():
    d = sh.fibonacci_sphere(200, torch.float64)
    for L in (1, 2, 4):
        e = sh.project_directional(d, L, 2.5)
        assert torch.allclose(sh.optimal_linear_direction(e), d, atol=1e-10)
        assert torch.allclose(sh.sh_intensity(e), torch.full((200,), 2.5, dtype=torch.float64))


def test_yale_convention_known_light():
    # light on the subject's right (positive azimuth) = image left = -x
    d = sh.azel_to_direction(90.0, 0.0)
    assert torch.allclose(d, torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64), atol=1e-12)
    d = sh.azel_to_direction(0.0, 90.0)
    assert torch.allclose(d, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-12)
    az, el = sh.direction_to_azel(sh.azel_to_direction(torch.tensor([50.0, -110.0]), torch.tensor([-20.0, 65.0])))
    assert torch.allclose(az, torch.tensor([50.0, -110.0], dtype=torch.float64))
    assert torch.allclose(el, torch.tensor([-20.0, 65.0], dtype=torch.float64))


def random_rotation(seed):
    g = torch.Generator().manual_seed(seed)
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


@pytest.mark.parametrize("L", [1, 2, 4])
def test_rotation_equals_evaluation_at_rotated_directions(L):
    g = torch.Generator().manual_seed(L)
    c = torch.randn((L + 1) ** 2, generator=g, dtype=torch.float64)
    R = random_rotation(L)
    w = sh.fibonacci_sphere(300, torch.float64)
    rotated = sh.rotate_sh(c, R)
    # E'(w) = E(R^T w)
    lhs = sh.sh_basis(w, L) @ rotated
    rhs = sh.sh_basis(w @ R, L) @ c  # rows: (R^T w)^T = w^T R
    assert torch.allclose(lhs, rhs, atol=1e-9)
    # a delta light turns with R
    d = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    e = sh.rotate_sh(sh.project_directional(d, L), R)
    assert torch.allclose(sh.optimal_linear_direction(e), R @ d, atol=1e-9)


def test_rotation_batched_and_differentiable():
    R = torch.stack([random_rotation(i) for i in range(4)])
    c = torch.randn(4, 3, 9, dtype=torch.float64, requires_grad=True)
    out = sh.rotate_sh(c, R[:, None])
    assert out.shape == (4, 3, 9)
    out.sum().backward()
    assert torch.isfinite(c.grad).all()


def test_clamped_cosine_irradiance_of_delta_light():
    # irradiance at normal n from a unit delta light at w is max(n.w, 0), approximated by L=2 to ~ within 0.1
    w = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    e = sh.irradiance_from_radiance(sh.project_directional(w, 4))
    n = sh.fibonacci_sphere(500, torch.float64)
    approx = sh.sh_basis(n, 4) @ e
    exact = torch.clamp(n[:, 2], min=0)
    assert (approx - exact).abs().max() < 0.06


def test_latlong_image_colours():
    e = sh.project_directional(torch.tensor([-1.0, 0.0, 0.0], dtype=torch.float64), 2)
    img = sh.latlong_image(e, height=32)
    assert img.shape == (32, 64, 3) and img.dtype == np.uint8
    # the light is on the image's left (-x: longitude -90 deg, a quarter across): strongly red there
    assert img[16, 16, 0] > 200 and img[16, 16, 2] < 50
    # a delta light truncated to L=2 has a negative ring 90 deg away (e.g. straight up): blue there
    assert img[0, 16, 2] > 20 and img[0, 16, 0] == 0


def test_bad_inputs():
    with pytest.raises(ValueError):
        sh.sh_basis(torch.zeros(4, 2), 2)
    with pytest.raises(TypeError):
        sh.sh_basis(torch.zeros(4, 3, dtype=torch.long), 2)
    with pytest.raises(ValueError):
        sh.sh_basis(torch.zeros(4, 3), 9)
    with pytest.raises(ValueError):
        sh.degree_of(10)
    with pytest.raises(ValueError):
        sh.rotate_sh(torch.zeros(9), torch.eye(2))


def test_numpy_rotation_turns_a_delta_light():
    """rotate_sh_np of a delta light's SH equals the SH of the rotated direction (an analytic reference)."""
    from facelight_torch.light.sh_numpy import fibonacci_sphere_np, rotate_sh_np, sh_basis_np

    rng = np.random.default_rng(0)
    Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    R = Q * np.sign(np.linalg.det(Q))
    for d in fibonacci_sphere_np(7):
        for L in (2, 4):
            assert np.allclose(rotate_sh_np(sh_basis_np(d, L), R), sh_basis_np(R @ d, L), atol=1e-10)


@pytest.mark.parametrize("L", [2, 4, 8])
def test_closed_form_rotation_equals_quadrature_of_the_turned_radiance(L):
    """rotate_sh_np / sh_rotation_np / rotate_sh against an independent reference: sample the turned radiance
    E(R^T w) on a Gauss quadrature and project it back onto the basis (exact for band-limited lights)."""
    from facelight_torch.light.sh_numpy import rotate_sh_np, sh_basis_np, sh_rotation_np

    rng = np.random.default_rng(L)
    d, wt = (a.numpy() for a in gauss_sphere(L + 2, 2 * L + 4))
    for _ in range(5):
        Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
        R = Q * np.sign(np.linalg.det(Q))
        E = rng.standard_normal((3, (L + 1) ** 2))
        turned = sh_basis_np(d @ R, L) @ E.T  # (N, 3): E(R^T w_n)
        ref = (sh_basis_np(d, L) * wt[:, None]).T @ turned  # (K, 3) projection
        assert np.allclose(rotate_sh_np(E, R), ref.T, atol=1e-10)
        assert np.allclose(E @ sh_rotation_np(R, L), ref.T, atol=1e-10)
        assert np.allclose(sh.rotate_sh(torch.from_numpy(E), torch.from_numpy(R)).numpy(), ref.T, atol=1e-10)
        D = sh_rotation_np(R, L)
        assert np.allclose(D.T, sh_rotation_np(R.T, L), atol=1e-12)  # the inverse turn is the transpose


def test_degree2_rotation_equals_quadrature_of_the_turned_radiance():
    """Degree2Rotation (the video loop's per-frame (9, 9) matrix) against the same independent reference as the
    closed form above (the turned radiance sampled on a Gauss quadrature and projected back), and its transpose
    turns back; the reused output array does not keep an earlier frame's entries."""
    from facelight_torch.light.sh_numpy import Degree2Rotation, sh_basis_np

    rot = Degree2Rotation()
    rng = np.random.default_rng(7)
    d, wt = (a.numpy() for a in gauss_sphere(4, 8))
    for _ in range(10):
        Q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
        R = Q * np.sign(np.linalg.det(Q))
        E = rng.standard_normal((3, 9))
        ref = ((sh_basis_np(d, 2) * wt[:, None]).T @ (sh_basis_np(d @ R, 2) @ E.T)).T
        D = rot(R)
        assert np.allclose(E @ D, ref, atol=1e-10)
        assert np.allclose((E @ D) @ D.T, E, atol=1e-12)
    assert np.allclose(rot(np.eye(3)), np.eye(9), atol=1e-15)
    with pytest.raises(ValueError, match="R must be"):
        rot(np.eye(4))


def test_bad_inputs_are_named():
    from facelight_torch.errors import InputError

    with pytest.raises(InputError, match=r"floating-point tensor \(\.\.\., K\), got list"):
        sh.irradiance_from_radiance([1.0, 0.0, 0.0, 0.0])
    with pytest.raises(InputError, match=r"torch.int64"):
        sh.irradiance_from_radiance(torch.ones(4, dtype=torch.int64))
    with pytest.raises(InputError, match=r"shape \(\.\.\., 3\), got \(4, 2\)"):
        sh.direction_to_azel(np.ones((4, 2)))


def test_shape_errors_are_the_projects_input_error():
    """The SH functions' shape and degree errors are InputError (a ValueError, as before), naming the value."""
    from facelight_torch.errors import InputError
    from facelight_torch.light.sh_numpy import degree_of, rotate_sh_np, sh_basis_np

    with pytest.raises(InputError, match=r"directions must have shape \(\.\.\., 3\), got \(2, 2\)"):
        sh.sh_basis(torch.zeros(2, 2), 1)
    with pytest.raises(InputError, match=r"directions must have shape \(\.\.\., 3\), got \(4,\)"):
        sh_basis_np(np.zeros(4), 1)
    with pytest.raises(InputError, match=r"^8 is not a number of SH coefficients"):
        degree_of(8)
    with pytest.raises(InputError, match=r"R must be \(3, 3\), got \(2, 2\)"):
        rotate_sh_np(np.zeros(9), np.eye(2))
    with pytest.raises(InputError, match=r"sh must be \(K,\) or \(3, K\), got \(2, 3, 9\)"):
        sh.latlong_image(torch.zeros(2, 3, 9))
