"""Typed YAML configs: unknown keys and wrong types are errors naming the key and the file."""
import pytest

from facelight_torch.config import ConfigError, load_config
from train.config import TrainConfig


def test_shipped_configs_load():
    from pathlib import Path

    for f in sorted(Path(__file__).resolve().parent.parent.glob("configs/*.yaml")):
        if f.name.startswith(("synthetic", "refine")):
            continue  # other config types (validated by their own tests)
        cfg = load_config(TrainConfig, f)
        assert cfg.positions.num_points >= 16


def test_unknown_key_names_key_and_file(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("name: x\nestimator:\n  sovler: single\n")
    with pytest.raises(ConfigError) as e:
        load_config(TrainConfig, f)
    msg = str(e.value)
    assert "c.yaml" in msg and "estimator" in msg and "'sovler'" in msg and "did you mean 'solver'" in msg


def test_wrong_types_and_values(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("positions:\n  num_points: many\n")
    with pytest.raises(ConfigError, match="positions.num_points: expected an integer"):
        load_config(TrainConfig, f)
    f.write_text("estimator:\n  solver: magic\n")
    with pytest.raises(ConfigError, match="solver"):
        load_config(TrainConfig, f)
    f.write_text("data:\n  source: webcam\n")
    with pytest.raises(ConfigError, match="data.source"):
        load_config(TrainConfig, f)
    f.write_text("positions: [1, 2]\n")
    with pytest.raises(ConfigError, match="positions: expected a mapping"):
        load_config(TrainConfig, f)
    f.write_text("fit: {degree: 9}\n")
    with pytest.raises(ConfigError, match="fit.degree"):
        load_config(TrainConfig, f)


def test_bad_yaml_and_missing_file(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(TrainConfig, f)
    with pytest.raises(ConfigError, match="not found"):
        load_config(TrainConfig, tmp_path / "missing.yaml")
