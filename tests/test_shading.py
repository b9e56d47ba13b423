"""SH shading: manual dot products, batching, dense maps, gradients, errors."""
import pytest
import torch

from facelight_torch.light.shading import SHShading, SHShadingImage, sh_shading, sh_shading_image


def test_matches_manual_dot_products():
    g = torch.Generator().manual_seed(0)
    T = torch.randn(17, 9, generator=g, dtype=torch.float64)
    E = torch.randn(3, 9, generator=g, dtype=torch.float64)
    out = sh_shading(T, E)
    assert out.shape == (17, 3)
    for n in range(17):
        for c in range(3):
            assert torch.isclose(out[n, c], (T[n] * E[c]).sum())
    assert torch.allclose(sh_shading(T, E[0]), out[:, :1])  # grey light (K,) -> (N, 1)
    assert torch.allclose(SHShading()(T, E), out)


def test_batched_and_dense_maps():
    g = torch.Generator().manual_seed(1)
    T = torch.randn(2, 5, 4, generator=g)
    E = torch.randn(2, 3, 4, generator=g)
    out = sh_shading(T, E)
    assert out.shape == (2, 5, 3)
    assert torch.allclose(out[1], sh_shading(T[1], E[1]), atol=1e-6)
    maps = torch.randn(2, 6, 7, 4, generator=g)
    img = sh_shading_image(maps, E)
    assert img.shape == (2, 3, 6, 7)
    assert torch.allclose(img[1, 2, 3, 4], (maps[1, 3, 4] * E[1, 2]).sum(), atol=1e-6)
    assert SHShadingImage()(maps[0], E[0]).shape == (1, 3, 6, 7)


def test_gradients():
    g = torch.Generator().manual_seed(2)
    T = torch.randn(6, 9, generator=g, dtype=torch.float64, requires_grad=True)
    E = torch.randn(3, 9, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(sh_shading, (T, E))
    M = torch.randn(3, 4, 9, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(sh_shading_image, (M, E))


def test_errors():
    with pytest.raises(ValueError, match="K=9"):
        sh_shading(torch.zeros(3, 9), torch.zeros(3, 4))
    with pytest.raises(TypeError, match="floating"):
        sh_shading(torch.zeros(3, 9, dtype=torch.long), torch.zeros(3, 9))
    with pytest.raises(TypeError, match="torch.Tensor"):
        sh_shading([[0.0]], torch.zeros(3, 1))
    with pytest.raises(ValueError, match="transfer_map"):
        sh_shading_image(torch.zeros(9), torch.zeros(3, 9))
    with pytest.raises(ValueError, match="batch"):
        sh_shading(torch.zeros(2, 5, 4), torch.zeros(3, 3, 4))
