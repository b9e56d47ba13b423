"""Every bad input the core commands can meet gives one clear line naming the file or value, no traceback."""
import os
import subprocess
import sys

import pytest


def run(*args):
    return subprocess.run([sys.executable, "-m", "facelight_torch.cli", *args], capture_output=True, text=True,
                          timeout=300, env=dict(os.environ, PYTHONWARNINGS="ignore"))


def clean_error(r, *needles):
    assert r.returncode != 0, r.stdout
    assert "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in r.stderr, (n, r.stderr)


def test_no_command_prints_help():
    r = run()
    assert r.returncode == 2 and "COMMAND" in r.stdout


def test_train_bad_inputs(tmp_path):
    clean_error(run("train", "--config", str(tmp_path / "none.yaml"), "--out", str(tmp_path / "o")), "none.yaml")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"data: {{source: yale, yale_dir: {tmp_path / 'nodata'}}}\n")
    clean_error(run("train", "--config", str(cfg), "--out", str(tmp_path / "o")), "nodata")
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    cfg.write_text("name: x\n")
    clean_error(run("train", "--config", str(cfg), "--out", str(blocker / "sub")), "blocker")


def test_evaluate_bad_values(tmp_path, yale_dir):
    clean_error(run("evaluate", "yale", "--data", str(yale_dir), "--subjects", "yaleB99"), "yaleB99")
    clean_error(run("evaluate", "yale", "--data", str(yale_dir), "--solver", "magic"), "magic")
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    clean_error(run("evaluate", "yale", "--data", str(yale_dir), "--model", str(empty)), "empty.npz")
    clean_error(run("evaluate", "yale", "--data", str(yale_dir), "--model", str(tmp_path / "missing.npz")),
                "missing.npz")


def test_bench_bad_values(tmp_path):
    clean_error(run("bench", "--out", str(tmp_path / "b"), "--J", "abc"), "--J")
    clean_error(run("bench", "--out", str(tmp_path / "b"), "--L", "7"), "--L")
    clean_error(run("bench", "--out", str(tmp_path / "b"), "--solvers", "single,magic"), "magic")
