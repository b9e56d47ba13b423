"""The evaluate and train commands end to end on a little real data, and their bad-input behaviour."""
import json
import os
import subprocess
import sys



def run(*args, cwd=None):
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    return subprocess.run([sys.executable, "-m", "facelight_torch.cli", *args], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=300)


def test_evaluate_yale_two_subjects(yale_dir, tmp_path):
    out = tmp_path / "res" / "yale.json"
    r = run("evaluate", "yale", "--data", str(yale_dir), "--subjects", "yaleB01,yaleB02", "--json", str(out),
            "--quiet")
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    for key in ("n_images", "n_flagged", "mean_deg", "median_deg", "std_deg", "share_over_75", "azimuth_mae_deg",
                "elevation_mae_deg", "by_abs_azimuth", "seconds_per_image", "per_image"):
        assert key in res
    assert res["n_images"] == 128 and set(res["by_abs_azimuth"]) == {"0-25", "25-60", "60-95", "95-130"}
    # nearly all-ambient estimates are counted and left out only of the "with_direction" summary
    assert res["with_direction"]["n"] + res["n_directionless"] == res["n_evaluated"]
    assert res["n_directionless"] == sum(1 for p in res["per_image"] if p.get("angle_deg") is not None
                                         and not p["has_direction"])
    # error bound on fixed data with the bundled model (these subjects were in its training set)
    assert res["mean_deg"] < 12 and res["median_deg"] < 10
    assert (tmp_path / "res" / "yale.png").stat().st_size > 1000
    assert "angle error" in r.stdout


def test_evaluate_bad_inputs(tmp_path, yale_dir):
    r = run("evaluate", "yale", "--data", str(tmp_path / "nope"))
    assert r.returncode != 0 and "nope" in r.stderr and "Traceback" not in r.stderr
    bad = tmp_path / "y" / "yaleB01"
    bad.mkdir(parents=True)
    (bad / "yaleB01_P00A+000E+00.pgm").write_bytes(b"")
    r = run("evaluate", "yale", "--data", str(bad.parent))
    assert r.returncode != 0 and "no usable" in r.stderr and "Traceback" not in r.stderr


def test_evaluate_unwritable_json_path(tmp_path, yale_dir):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    r = run("evaluate", "yale", "--data", str(yale_dir), "--subjects", "yaleB01", "--json",
            str(blocker / "x.json"))
    assert r.returncode != 0 and "x.json" in r.stderr and "Traceback" not in r.stderr


def test_evaluate_corrupt_model(tmp_path, yale_dir):
    m = tmp_path / "m.npz"
    m.write_bytes(b"PK\x03\x04broken")
    r = run("evaluate", "yale", "--data", str(yale_dir), "--model", str(m))
    assert r.returncode != 0 and "m.npz" in r.stderr and "Traceback" not in r.stderr


def test_train_small_config_with_cv(yale_dir, tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"""name: tiny
data: {{source: yale, yale_dir: {yale_dir}, subjects: [yaleB01, yaleB02, yaleB03, yaleB04]}}
positions: {{num_points: 200}}
cv: {{folds: 2}}
""")
    out = tmp_path / "run"
    r = run("train", "--config", str(cfg), "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr
    meta = json.loads((out / "metadata.json").read_text())
    assert meta["num_points"] == 200 and meta["sh_degree"] == 4 and meta["data"]["subjects"][0] == "yaleB01"
    cv = json.loads((out / "cv.json").read_text())
    assert len(cv["folds"]) == 2 and cv["mean_deg"] < 25  # 2 training subjects only: a loose bound
    assert (out / "model.npz").is_file()


def test_train_config_typo_is_a_clear_error(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("name: x\npositons: {num_points: 10}\n")
    r = run("train", "--config", str(cfg), "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "'positons'" in r.stderr and "did you mean 'positions'" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "o").exists()


def test_evaluate_video_without_any_light_is_an_error(tmp_path, capsys):
    """`facelight evaluate video RUN/lighting.jsonl --static` where no frame has a face (a wrong clip): a one-line
    error naming the file, exit 2 (it printed nothing and exited 0). With frames lit from one fixed direction the
    spread is 0 deg (by hand: every direction equals the mean)."""
    import json

    from facelight_torch.cli import main

    rows = [{"frame": i, "t": i / 30, "face": False, "usable": False, "direction": None, "pose": None}
            for i in range(3)]
    src = tmp_path / "lighting.jsonl"
    src.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert main(["evaluate", "video", str(src), "--static"]) == 2
    err = capsys.readouterr().err
    assert str(src) in err and "3 frames" in err and err.count("\n") == 1 and "Traceback" not in err
    pose = {"rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "translation": [0, 0, -500]}
    rows = [{"frame": i, "t": i / 30, "face": True, "usable": True, "direction": [0.6, 0.0, 0.8], "pose": pose}
            for i in range(5)]
    src.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert main(["evaluate", "video", str(src), "--static"]) == 0
    out = capsys.readouterr().out
    assert "direction: 5 frames; spread 0.00 deg" in out
