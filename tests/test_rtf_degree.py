"""RTFs above degree 4 (``fit.degree`` up to ``MAX_RTF_DEGREE``): the exportable estimator's SH evaluation, the
torch estimator against the numpy one, the training config's bound, and the fit's check of the lights' degree."""
import math

import numpy as np
import pytest
import torch

from facelight_torch.errors import ConfigError, InputError
from facelight_torch.light.estimator import EstimatorSettings, LightEstimator
from facelight_torch.light.rtf import RTFNormalEquations
from facelight_torch.light.sh import clamped_cosine_bands, fibonacci_sphere, sh_basis, sh_basis_np
from facelight_torch.light.sh_numpy import MAX_RTF_DEGREE
from facelight_torch.light.torch_estimator import TorchLightEstimator, monomial_coefficients, monomials


@pytest.mark.parametrize("degree", range(1, MAX_RTF_DEGREE + 1))
def test_monomials_span_the_sh_basis_to_every_supported_degree(degree):
    """``monomials @ monomial_coefficients`` against the Legendre recursion (``sh_basis``), at directions the
    coefficients were not fitted on."""
    g = torch.Generator().manual_seed(degree)
    d = torch.nn.functional.normalize(torch.randn(200, 3, dtype=torch.float64, generator=g), dim=1)
    got = monomials(d, degree) @ monomial_coefficients(degree)
    assert torch.allclose(got, sh_basis(d, degree), atol=1e-9)
    with pytest.raises(InputError, match=f"1..{MAX_RTF_DEGREE}"):
        monomial_coefficients(MAX_RTF_DEGREE + 1)


def _T(L: int, J: int = 300) -> np.ndarray:
    """Lambertian RTFs (irradiance transfer A_l Y_lm(n)) plus a fixed random part in the bands above 2, so
    that every column of a degree-L T is used."""
    n = fibonacci_sphere(2 * J, torch.float64, hemisphere=False).numpy()
    n = n[n[:, 2] > 0.1][:J]
    A = clamped_cosine_bands(L).numpy()
    band = np.array([l for l in range(L + 1) for _ in range(2 * l + 1)])
    T = sh_basis_np(n, L) * A[band] * 0.3
    T[:, 9:] += 0.01 * np.random.default_rng(L).normal(size=(len(T), T.shape[1] - 9))
    return T


@pytest.mark.parametrize("L", [5, 6])
def test_torch_estimator_matches_numpy_above_degree_4(L):
    """The torch (exported) estimator of a degree-5 / 6 T finds the numpy estimator's direction and light, and both
    find the true light of a noise-free face to within the refinement grid's step."""
    T = _T(L)
    s = EstimatorSettings(solver="single")
    ref = LightEstimator(T, s)
    tor = TorchLightEstimator(T, s, dtype=torch.float64)
    rng = np.random.default_rng(7)
    step = math.degrees(math.sqrt(4 * math.pi / (s.fine_factor * 512)))
    for _ in range(5):
        d = rng.normal(size=3) + [0.0, 0.0, 1.5]
        d /= np.linalg.norm(d)
        E = sh_basis_np(d, L)
        E[0] += 0.3
        I = T @ E
        r = ref.estimate(I)
        t = tor.solve(torch.from_numpy(np.repeat(I[None, :, None], 3, axis=2)))
        assert np.allclose(t["direction"][0].numpy(), r.direction, atol=1e-6)
        assert math.degrees(math.acos(min(1.0, float(r.direction @ d)))) < step


def test_training_config_bounds_the_degree(tmp_path):
    from facelight_torch.config import load_config
    from train.config import TrainConfig

    f = tmp_path / "c.yaml"
    f.write_text(f"fit: {{degree: {MAX_RTF_DEGREE}}}\n")
    assert load_config(TrainConfig, f).fit.degree == MAX_RTF_DEGREE
    f.write_text(f"fit: {{degree: {MAX_RTF_DEGREE + 1}}}\n")
    with pytest.raises(ConfigError, match=f"fit.degree must be 1..{MAX_RTF_DEGREE}"):
        load_config(TrainConfig, f)


def test_fit_names_lights_of_another_degree():
    ne = RTFNormalEquations(10, 36)
    with pytest.raises(InputError, match="lights have 25 SH coefficients, the fit needs 36 \\(degree 5\\)"):
        ne.add(np.ones((4, 10)), np.ones((4, 25)))


def test_nested_cv_names_bad_keys_and_data():
    from train.config import TrainConfig
    from train.nested_cv import nested_cv, with_value

    with pytest.raises(ConfigError, match="fit.degre"):
        with_value(TrainConfig(), "fit.degre", 5)
    with pytest.raises(ConfigError, match="SECTION.FIELD"):
        with_value(TrainConfig(), "degree", 5)
    with pytest.raises(ConfigError, match="folds are made from it"):
        nested_cv(TrainConfig(), "cv.folds", [3, 4], None)
    cfg = TrainConfig()
    cfg.data.source = "synthetic"
    with pytest.raises(ConfigError, match="Yale B data alone"):
        nested_cv(cfg, "fit.degree", [4, 5], None)  # fails before anything is read or written
