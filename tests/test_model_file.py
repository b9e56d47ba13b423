"""Model files: round trip, and clear errors for corrupted, truncated and mismatched files."""
import json
import zipfile

import numpy as np
import pytest

from facelight_torch.errors import ModelFileError
from facelight_torch.light.model import FaceLightModel, default_model_path
from facelight_torch.face.positions import SamplePositions


def small_model(J=40):
    rng = np.random.default_rng(0)
    tri = rng.integers(0, 468, (J, 3))
    bary = rng.dirichlet(np.ones(3), J)
    pos = SamplePositions(tri, bary, rng.normal(size=(J, 2)))
    return FaceLightModel(pos, rng.normal(size=(J, 9)), meta={"name": "tiny"})


def test_round_trip(tmp_path):
    m = small_model()
    p = m.save(tmp_path / "m.npz")
    m2 = FaceLightModel.load(p)
    np.testing.assert_allclose(m2.T, m.T, rtol=1e-6)
    assert m2.meta["name"] == "tiny" and m2.num_points == 40 and m2.degree == 2
    np.testing.assert_allclose(m2.eye_per_spread, m.eye_per_spread, rtol=1e-6)


def test_bundled_default_model_loads():
    m = FaceLightModel.load(default_model_path())
    assert m.num_points >= 100 and m.degree >= 2


@pytest.mark.parametrize("name, config, onnx_solver", [("default", "refine-headpose.yaml", "auto"),
                                                       ("synthetic-only", "synthetic-only.yaml", None)])
def test_bundled_models_search_their_recipes_grid(name, config, onnx_solver):
    """The bundled .npz and .onnx files solve with the estimator settings their recipe's ``facelight train``
    writes: the refinement grid (``fine_factor``) in both files and the config's solver in the .npz; the .onnx has
    the config's solver too, except the bundled ``default.onnx``: the video loop's default, the .npz exported with
    ``solver: auto`` (reports/history.md, the seventh round: "Issue 13 item 4, video")."""
    from pathlib import Path

    from facelight_torch.config import load_config
    from facelight_torch.light.core import load_model
    from train.config import TrainConfig

    root = Path(__file__).resolve().parent.parent
    cfg = load_config(TrainConfig, root / "configs" / config)
    npz = FaceLightModel.load(root / "models" / f"{name}.npz")
    assert (npz.settings.fine_factor, npz.settings.solver) == (cfg.estimator.fine_factor, cfg.estimator.solver)
    onnx_file = root / "models" / f"{name}.onnx"
    if onnx_file.is_file():
        pytest.importorskip("onnxruntime")
        st = load_model(onnx_file).meta["settings"]
        assert (st["fine_factor"], st["solver"]) == (cfg.estimator.fine_factor, onnx_solver or cfg.estimator.solver)


def test_truncated_and_garbage_files(tmp_path):
    p = small_model().save(tmp_path / "m.npz")
    data = p.read_bytes()
    (tmp_path / "t.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="t.npz"):
        FaceLightModel.load(tmp_path / "t.npz")
    (tmp_path / "g.npz").write_bytes(b"hello")
    with pytest.raises(ModelFileError, match="g.npz"):
        FaceLightModel.load(tmp_path / "g.npz")
    with pytest.raises(ModelFileError, match="not found"):
        FaceLightModel.load(tmp_path / "missing.npz")


def _rewrite(path, out, **changes):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    for k, v in changes.items():
        if k in arrays:
            arrays[k] = v
        else:
            meta[k] = v
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(out, **arrays)
    return out


def test_mismatched_files(tmp_path):
    p = small_model().save(tmp_path / "m.npz")
    with pytest.raises(ModelFileError, match="format version"):
        FaceLightModel.load(_rewrite(p, tmp_path / "v.npz", format_version=99))
    with pytest.raises(ModelFileError, match="mismatched"):
        FaceLightModel.load(_rewrite(p, tmp_path / "j.npz", num_points=41))
    with pytest.raises(ModelFileError, match="degree"):
        FaceLightModel.load(_rewrite(p, tmp_path / "k.npz", T=np.zeros((40, 16), np.float32)))
    with pytest.raises(ModelFileError, match="NaN"):
        FaceLightModel.load(_rewrite(p, tmp_path / "n.npz", T=np.full((40, 9), np.nan, np.float32)))


def test_failed_save_keeps_earlier_file(tmp_path, monkeypatch):
    m = small_model()
    p = m.save(tmp_path / "m.npz")
    before = p.read_bytes()

    def boom(*a, **k):
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez", boom)
    with pytest.raises(RuntimeError):
        m.save(p)
    assert p.read_bytes() == before
    assert [f.name for f in tmp_path.iterdir()] == ["m.npz"]  # no temporary left behind
