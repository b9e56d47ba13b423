"""Closed-form RTF fit and the RTF layer."""
import numpy as np
import pytest
import torch

from facelight_torch.light.rtf import RTFLayer, fit_rtf, person_albedo, select_positions
from facelight_torch.light.sh import fibonacci_sphere, sh_basis


def test_fit_recovers_known_T_exactly():
    g = torch.Generator().manual_seed(0)
    T_true = torch.randn(80, 9, generator=g, dtype=torch.float64)
    Y = sh_basis(fibonacci_sphere(64, torch.float64), 2)  # 64 directional lights, like Yale B
    I = Y @ T_true.T
    T = fit_rtf(I, Y)
    assert torch.allclose(T, T_true, atol=1e-8)


def test_fit_with_missing_observations_per_position():
    g = torch.Generator().manual_seed(1)
    T_true = torch.randn(30, 4, generator=g, dtype=torch.float64)
    Y = torch.randn(100, 4, generator=g, dtype=torch.float64)
    I = Y @ T_true.T
    I[torch.rand(I.shape, generator=g) < 0.3] = float("nan")
    assert torch.allclose(fit_rtf(I, Y), T_true, atol=1e-8)


def test_ridge_shrinks_and_errors():
    Y = torch.randn(50, 9, dtype=torch.float64)
    I = Y @ torch.ones(9, 5, dtype=torch.float64)
    assert fit_rtf(I, Y, ridge=10.0).norm() < fit_rtf(I, Y).norm()
    with pytest.raises(ValueError, match="share N"):
        fit_rtf(I[:10], Y)
    I2 = I.clone()
    I2[:46, 0] = float("nan")
    with pytest.raises(ValueError, match="fewer than K"):
        fit_rtf(I2, Y)


def test_layer_forward_shapes():
    T = torch.randn(20, 9)
    layer = RTFLayer.from_matrix(T)
    assert layer(torch.randn(9)).shape == (20,)
    assert layer(torch.randn(3, 9)).shape == (20, 3)
    assert layer(torch.randn(4, 3, 9)).shape == (4, 20, 3)
    with pytest.raises(ValueError, match="9 SH coefficients"):
        layer(torch.randn(3, 4))
    Y = torch.randn(40, 9, dtype=torch.float64)
    layer2 = RTFLayer(20, 2).fit_(Y @ T.double().T, Y)
    assert torch.allclose(layer2.weight, T, atol=1e-5)


def test_person_albedo_and_selection():
    frontal = np.array([0.2, 0.4, np.nan, 0.6])
    assert person_albedo(np.zeros((2, 4)), frontal) == pytest.approx(0.4)
    assert np.array_equal(select_positions(np.array([3.0, 1.0, 2.0, 0.5]), 2), [1, 3])


def test_bad_shapes_are_named():
    from facelight_torch.errors import InputError
    from facelight_torch.light.rtf import position_reliability

    with pytest.raises(InputError, match=r"T must be a \(J, K\) matrix, got shape \(9,\)"):
        RTFLayer.from_matrix(np.ones(9))
    T, Y = torch.ones(5, 9, dtype=torch.float64), torch.ones(4, 9)
    with pytest.raises(InputError, match=r"intensities \(4, 6\)"):
        position_reliability(T, np.ones((4, 6)), Y)
    with pytest.raises(InputError, match=r"got T ndarray"):
        position_reliability(np.ones((5, 9)), np.ones((4, 5)), Y)
