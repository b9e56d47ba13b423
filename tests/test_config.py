"""Typed YAML configs: unknown keys and wrong types are errors naming the key and the file."""
import pytest

from facelight_torch.config import ConfigError, load_config
from train.config import TrainConfig


def test_every_shipped_config_validates():
    """Every file in configs/ is a valid training config or a valid render config (exactly one of the two)."""
    from pathlib import Path

    from facelight_torch.synth.config import SyntheticConfig

    import yaml

    from facelight_torch.config import from_dict, to_dict
    from train.sim2real import deep_update

    root = Path(__file__).resolve().parent.parent
    files = sorted(root.glob("configs/*.yaml"))
    assert {"refine.yaml", "synthetic.yaml", "yale.yaml"} <= {f.name for f in files}
    kinds = {}
    for f in files:
        spec = yaml.safe_load(f.read_text())
        if "ablations" in spec:  # the sim-to-real ablation spec: every ablation's render and training configs
            base_render = deep_update(yaml.safe_load((root / spec["render_base"]).read_text()), spec["render"] or {})
            base_train = deep_update(to_dict(load_config(TrainConfig, root / "configs/synthetic-only.yaml")),
                                     spec.get("train") or {})
            for name, over in spec["ablations"].items():
                from_dict(SyntheticConfig, deep_update(base_render, (over or {}).get("render") or {}), name)
                from_dict(TrainConfig, deep_update(base_train, (over or {}).get("train") or {}), name)
            kinds[f.name] = "ablations"
            continue
        ok = []
        for cls in (TrainConfig, SyntheticConfig):
            try:
                cfg = load_config(cls, f)
            except ConfigError:
                continue
            ok.append(cls.__name__)
            if cls is TrainConfig:
                assert cfg.positions.num_points >= 16
                if cfg.data.render_config is not None:  # a training config's render recipe is valid too
                    load_config(SyntheticConfig, Path(cfg.data.render_config) if Path(cfg.data.render_config)
                                .is_absolute() else f.parent.parent / cfg.data.render_config)
        assert len(ok) == 1, (f.name, ok)
        kinds[f.name] = ok[0]
    assert kinds["synthetic-ablations.yaml"] == "ablations"
    assert kinds["refine.yaml"] == "TrainConfig" and kinds["synthetic.yaml"] == "SyntheticConfig"
    # every shipped file was validated, the refine* and yale* recipes (the default model's) as training configs
    assert sorted(kinds) == [f.name for f in files]
    assert all(k == "TrainConfig" for n, k in kinds.items() if n.startswith(("refine", "yale"))), kinds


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


def test_bad_yaml_is_one_line_with_the_place(tmp_path):
    """PyYAML's own message spans several lines (context, caret); the error is one line naming the file, the
    line and column where the parser stopped (counted by hand for this file: line 3, column 1) and the problem."""
    f = tmp_path / "c.yaml"
    f.write_text("name: x\ndata: [1, 2\n")
    with pytest.raises(ConfigError) as e:
        load_config(TrainConfig, f)
    msg = str(e.value)
    assert "\n" not in msg and str(f) in msg and "line 3, column 1" in msg and "expected ','" in msg
    f.write_text("name: x\n\tfit: 1\n")
    with pytest.raises(ConfigError, match=r"line 2, column 1: .*'\\t'") as e:
        load_config(TrainConfig, f)
    assert "\n" not in str(e.value)
