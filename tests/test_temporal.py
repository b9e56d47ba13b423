"""Temporal light filter: flicker and lag bounds on fixed synthetic sequences, holding and resetting."""
from __future__ import annotations

import numpy as np
import pytest

from facelight_torch.light.core import angle_deg
from facelight_torch.light.temporal import (FilterSettings, LightFilter, direction_of, filter_sequence,
                                            flicker_deg, lag_frames, measure, synthetic_sequence)


def test_measured_flicker_and_lag_bounds() -> None:
    r = measure(verbose=False)
    assert r["flicker_raw_deg"] > 3.0  # the sequence really is noisy
    assert r["flicker_deg"] < 1.0  # ... and the filter removes the flicker
    assert r["flicker_deg"] < 0.3 * r["flicker_raw_deg"]
    assert r["lag_frames"] <= 5  # a 60 deg step is followed within 5 frames (1/6 s at 30 fps)
    assert r["sweep_error_deg"] < r["sweep_raw_error_deg"] + 1.0  # a moving light is followed, not lagged


def test_static_light_converges_to_truth() -> None:
    sh, true = synthetic_sequence("static", 120, noise_deg=4.0, seed=3)
    f = filter_sequence(sh)
    err = angle_deg(direction_of(f)[30:], true[30:])
    assert err.mean() < 2.0 and np.isfinite(f).all()


def test_confidence_and_missing_frames() -> None:
    lf = LightFilter(FilterSettings(reset_after_s=0.5))
    assert lf.update(None, 0.0, 0.0) is None  # nothing yet
    sh, _ = synthetic_sequence("static", 2, noise_deg=0.0)
    a = lf.update(sh[0], 1.0, 0.0)
    np.testing.assert_allclose(a, sh[0])  # the first usable frame is taken as is
    held = lf.update(None, 0.0, 0.1)
    np.testing.assert_allclose(held, a)  # no estimate: held
    nan = np.full_like(sh[0], np.nan)
    np.testing.assert_allclose(lf.update(nan, 1.0, 0.2), a)  # NaN estimate: ignored, held
    assert lf.update(None, 0.0, 0.8) is None  # > reset_after_s without an estimate: dropped
    # a zero-confidence frame does not move the state; a low one moves it less than a confident one
    lf2, lf3 = LightFilter(), LightFilter()
    other, _ = synthetic_sequence("step", 2, noise_deg=0.0)
    for f_, c in ((lf2, 0.2), (lf3, 1.0)):
        f_.update(other[0], 1.0, 0.0)
    b2, b3 = lf2.update(other[1] * 0 + sh[0], 0.2, 1 / 30), lf3.update(sh[0], 1.0, 1 / 30)
    d0 = direction_of(other[0])
    assert angle_deg(direction_of(b2), d0) < angle_deg(direction_of(b3), d0)


def test_intensity_change_is_not_motion() -> None:
    """A change of exposure only scales the light: the direction stays put."""
    sh, _ = synthetic_sequence("static", 60, noise_deg=0.0)
    sh = sh * np.where(np.arange(60) < 30, 1.0, 2.0)[:, None, None]
    f = filter_sequence(sh)
    d = direction_of(f)
    assert angle_deg(d[-1], d[0]) < 1e-6
    assert f[-1, 0, 0] > 1.8 * f[0, 0, 0]  # the scale follows


def test_metric_helpers_and_errors() -> None:
    from facelight_torch.errors import ConfigError, InputError

    d = np.array([[1.0, 0, 0]] * 10)
    assert flicker_deg(d) == pytest.approx(0.0)
    assert lag_frames(d, np.array([1.0, 0, 0]), 0) == 0
    assert lag_frames(d, np.array([0.0, 1, 0]), 0) == 10
    with pytest.raises(ConfigError, match="min_cutoff"):
        LightFilter(FilterSettings(min_cutoff=0.0))
    with pytest.raises(InputError, match="T, C, K"):
        filter_sequence(np.zeros((3, 9)))
    with pytest.raises(InputError, match="unknown sequence"):
        synthetic_sequence("zigzag")


def test_measurements_name_bad_shapes():
    import numpy as np
    import pytest

    from facelight_torch.errors import InputError
    from facelight_torch.light.temporal import flicker_deg, lag_frames

    with pytest.raises(InputError, match=r"directions \(N, 3\), got \(5, 2\)"):
        flicker_deg(np.ones((5, 2)))
    with pytest.raises(InputError, match=r"target must be one direction \(3,\), got \(2, 3\)"):
        lag_frames(np.ones((5, 3)), np.ones((2, 3)), 0)
