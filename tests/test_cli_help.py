"""What a new user reads first: `facelight --help` and each sub-command's `--help`."""
from __future__ import annotations

import argparse
import importlib

import pytest

from facelight_torch.cli import COMMANDS, main


@pytest.mark.parametrize("cmd", sorted(COMMANDS))
def test_every_subcommand_help_says_what_it_does_and_every_option(cmd, capsys) -> None:
    """`facelight CMD --help` exits 0, opens with what the command does (the line `facelight --help` lists for it)
    and has a help text for every option (argparse prints a bare flag otherwise)."""
    with pytest.raises(SystemExit) as e:
        main([cmd, "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    first = COMMANDS[cmd][1]
    assert " ".join(out.split()).lower().count(first.lower()) == 1, out  # the description, wrapped
    parser = argparse.ArgumentParser()
    importlib.import_module(COMMANDS[cmd][0]).configure_parser(parser)
    bare = [a.option_strings or a.dest for a in parser._actions if not a.help and a.dest != "help"]
    assert bare == [], f"facelight {cmd}: options without help: {bare}"


def test_head_frame_calibration_module_has_a_help() -> None:
    """`python -m facelight_torch.face.head_frame --help` (a README command) prints its usage and exits 0; it ran
    the whole calibration (MediaPipe on the yaleB-poses frames) instead."""
    import os
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "facelight_torch.face.head_frame", "--help"], capture_output=True,
                       text=True, timeout=120, env={**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)})
    assert r.returncode == 0 and r.stdout.startswith("usage:") and "P00 frames" not in r.stdout, r.stdout + r.stderr


def test_train_pipeline_errors_are_one_line(tmp_path) -> None:
    """`python -m train.pipeline --rescore FOLDS --config C` (a README command) with a folder that holds no fold
    models, or a config with a typo: one error line naming the folder / the key, exit 2, no traceback (it printed
    the FacelightError's traceback)."""
    import os
    import subprocess
    import sys

    from facelight_torch.paths import REPO_DIR

    bad = tmp_path / "c.yaml"
    bad.write_text("fit:\n  rigde: 0.1\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    for cfg, needle in ((REPO_DIR / "configs" / "refine-headpose.yaml", str(tmp_path / "none")), (bad, "rigde")):
        r = subprocess.run([sys.executable, "-m", "train.pipeline", "--rescore", str(tmp_path / "none"), "--config",
                            str(cfg)], capture_output=True, text=True, timeout=300, env=env)
        err = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(err) == 1 and needle in err[0] and "Traceback" not in r.stderr, r.stderr
    for mod, args in (("train.broad_offset", ["--model", str(tmp_path / "none.npz"), "--out", str(tmp_path / "o.npz")]),
                      ("train.refine_study", ["--evaluate", "--config", str(bad)])):
        r = subprocess.run([sys.executable, "-m", mod, *args], capture_output=True, text=True, timeout=300, env=env)
        err = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(err) == 1 and err[0].startswith(f"python -m {mod}: error: "), r.stderr
        assert ("none.npz" in err[0] or "rigde" in err[0]) and "Traceback" not in r.stderr, r.stderr
