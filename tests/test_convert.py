"""Engine layouts of the light: a light from +x lands where each engine expects it; round trips; file errors."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from facelight_torch.apps.convert import convert_file, convert_light
from facelight_torch.light.sh import project_directional, sh_basis


def _three_basis(d: np.ndarray) -> np.ndarray:
    """three.js SphericalHarmonics3.getAt basis (constants copied from its source)."""
    x, y, z = d
    return np.array([0.282095, 0.488603 * y, 0.488603 * z, 0.488603 * x, 1.092548 * x * y, 1.092548 * y * z,
                     0.315392 * (3 * z * z - 1), 1.092548 * x * z, 0.546274 * (x * x - y * y)])


def _light(d, rgb=(1.0, 0.5, 0.25), ambient=0.2) -> np.ndarray:
    v = torch.tensor(d, dtype=torch.float64)
    e = project_directional(v / v.norm(), 2).numpy()
    e[0] += ambient
    return np.asarray(rgb)[:, None] * e[None]


def test_three_basis_matches_ours() -> None:
    rng = np.random.default_rng(0)
    for d in rng.standard_normal((20, 3)):
        d /= np.linalg.norm(d)
        np.testing.assert_allclose(_three_basis(d), sh_basis(torch.from_numpy(d[None]), 2).numpy()[0], atol=1e-5)


@pytest.mark.parametrize("engine", ["threejs", "webxr", "arkit"])
def test_light_from_plus_x(engine: str) -> None:
    sh = _light((1.0, 0.0, 0.0))
    out = convert_light(sh, np.array([1.0, 0, 0]), 1.0, engine)
    if engine == "threejs":
        C = np.asarray(out["coefficients"])  # (9, 3)
    elif engine == "webxr":
        C = np.asarray(out["sphericalHarmonicsCoefficients"]).reshape(9, 3)  # interleaved triplets
        assert [out["primaryLightDirection"][k] for k in "xyzw"] == pytest.approx([1, 0, 0, 0])
        assert out["primaryLightIntensity"]["x"] > out["primaryLightIntensity"]["y"] > out["primaryLightIntensity"]["z"]
    else:
        C = np.asarray(out["sphericalHarmonicsCoefficients"]).reshape(3, 9).T  # R, G, B planes
        assert out["primaryLightDirection"] == pytest.approx([-1, 0, 0])  # travels from +x toward -x
        assert out["primaryLightIntensity"] > 0
    assert C.shape == (9, 3)
    # evaluated with three.js' basis, the radiance is largest toward +x (red channel)
    dirs = {"+x": [1, 0, 0], "-x": [-1, 0, 0], "+y": [0, 1, 0], "+z": [0, 0, 1], "-z": [0, 0, -1]}
    val = {k: _three_basis(np.array(v, float)) @ C[:, 0] for k, v in dirs.items()}
    assert max(val, key=val.get) == "+x" and val["+x"] > val["-x"] + 0.5
    # scaled by pi (engines shade with albedo / pi), red twice green
    np.testing.assert_allclose(C[:, 0], math.pi * sh[0], rtol=1e-6)
    np.testing.assert_allclose(C[:, 1], 0.5 * C[:, 0], rtol=1e-6)


def test_rotation_into_world() -> None:
    """A camera turned 90 deg to the left (about +y): a light at camera +x is at world -z."""
    R = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])  # camera -> world: x_cam -> -z_world... check below
    assert np.allclose(R @ [1, 0, 0], [0, 0, -1])
    out = convert_light(_light((1, 0, 0)), np.array([1.0, 0, 0]), 1.0, "threejs", rotation=R)
    C = np.asarray(out["coefficients"])
    np.testing.assert_allclose(out["primaryLightDirection"], [0, 0, -1], atol=1e-9)
    val = {k: _three_basis(np.array(v, float)) @ C[:, 0] for k, v in {"-z": [0, 0, -1], "+x": [1, 0, 0]}.items()}
    assert val["-z"] > val["+x"] + 0.5
    with pytest.raises(Exception, match="rotation"):
        convert_light(_light((1, 0, 0)), np.array([1.0, 0, 0]), 1.0, "threejs", rotation=np.eye(3) * 2)


def test_file_round_trip(tmp_path) -> None:
    rows = []
    for i, d in enumerate([(1, 0, 0), (0, 1, 0), (0, 0, 1)]):
        sh = _light(d)
        rows.append({"frame": i, "t": i / 30, "face": True, "sh": sh.tolist(), "direction": list(map(float, d)),
                     "intensity": 1.0, "confidence": 0.9})
    rows.append({"frame": 3, "t": 0.1, "face": False, "sh": None, "direction": None, "intensity": None})
    src = tmp_path / "lighting.jsonl"
    src.write_text("".join(json.dumps(r) + "\n" for r in rows))
    for engine in ("threejs", "webxr", "arkit"):
        out = convert_file(src, engine)
        doc = json.loads(out.read_text())
        assert doc["engine"] == engine and len(doc["frames"]) == 4
        assert doc["frames"][3]["light"] is False
        for r, f in zip(rows[:3], doc["frames"][:3]):
            if engine == "threejs":
                back = np.asarray(f["coefficients"]).T
            elif engine == "webxr":
                back = np.asarray(f["sphericalHarmonicsCoefficients"]).reshape(9, 3).T
            else:
                back = np.asarray(f["sphericalHarmonicsCoefficients"]).reshape(3, 9)
            np.testing.assert_allclose(back / math.pi, r["sh"], rtol=1e-6, atol=1e-12)


def test_convert_cli_errors(tmp_path, capsys) -> None:
    from facelight_torch.cli import main

    assert main(["convert", str(tmp_path / "missing.jsonl"), "--to", "webxr"]) == 2
    err = capsys.readouterr().err
    assert "missing.jsonl" in err and "Traceback" not in err
    empty = tmp_path / "empty.jsonl"
    empty.write_text("")
    assert main(["convert", str(empty), "--to", "arkit"]) == 2
    assert "empty" in capsys.readouterr().err
    bad = tmp_path / "bad.jsonl"
    bad.write_text("{not json\n")
    assert main(["convert", str(bad), "--to", "threejs"]) == 2
    assert "line 1" in capsys.readouterr().err


def test_convert_out_is_a_folder_is_an_error(tmp_path, capsys) -> None:
    """`--out` naming an existing folder: a one-line error naming it (was an IsADirectoryError traceback from the
    final rename), exit 2, and the folder and what it holds are left as they were."""
    import hashlib

    from facelight_torch.cli import main

    src = tmp_path / "lighting.jsonl"
    sh = np.zeros((3, 9))
    sh[:, 0] = 1.0
    src.write_text(json.dumps({"frame": 0, "t": 0.0, "face": True, "usable": True, "sh": sh.tolist()}) + "\n")
    folder = tmp_path / "page"
    folder.mkdir()
    (folder / "keep.txt").write_text("earlier output\n")
    before = hashlib.md5((folder / "keep.txt").read_bytes()).hexdigest()
    assert main(["convert", str(src), "--to", "threejs", "--out", str(folder)]) == 2
    err = capsys.readouterr().err
    assert str(folder) in err and "folder" in err and "Traceback" not in err and err.count("\n") == 1
    assert sorted(p.name for p in folder.iterdir()) == ["keep.txt"]
    assert hashlib.md5((folder / "keep.txt").read_bytes()).hexdigest() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["lighting.jsonl", "page"]  # no temp file left


def test_atomic_path_refuses_a_folder(tmp_path) -> None:
    from facelight_torch.atomic import OutputError, write_text

    (tmp_path / "d").mkdir()
    with pytest.raises(OutputError, match="is a folder"):
        write_text(tmp_path / "d", "x")
    assert list((tmp_path / "d").iterdir()) == [] and sorted(p.name for p in tmp_path.iterdir()) == ["d"]
