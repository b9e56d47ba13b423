"""Layering: the core package ``facelight_torch`` never imports the training package ``train``.

The command line reaches training commands (``facelight train``, ``facelight bench``) only through its lazy
dispatch table (module names as strings, imported when that command runs), so the check is both static (no
import statement naming ``train`` anywhere in ``facelight_torch``, inside functions too) and dynamic (importing
every module of ``facelight_torch`` in a fresh interpreter leaves ``train`` out of ``sys.modules``).
"""
from __future__ import annotations

import ast
import os
import subprocess
import sys
from pathlib import Path

import facelight_torch

ROOT = Path(facelight_torch.__file__).parent


def _train_imports(path: Path, root: Path = ROOT.parent) -> list[str]:
    """``file:line`` of every import statement in ``path`` that names the ``train`` package."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        if any(n == "train" or n.startswith("train.") for n in names):
            out.append(f"{path.relative_to(root)}:{node.lineno}")
    return out


def test_no_module_of_the_core_imports_train():
    bad = [hit for p in sorted(ROOT.rglob("*.py")) for hit in _train_imports(p)]
    assert bad == [], f"facelight_torch imports train at {bad}"


def test_the_static_check_sees_a_train_import(tmp_path):
    p = tmp_path / "planted.py"
    p.write_text("def f():\n    from train.fit import fit_model\n    import train.pipeline as tp\n")
    assert _train_imports(p, tmp_path) == ["planted.py:2", "planted.py:3"]


def test_the_cli_reaches_train_only_by_its_lazy_dispatch():
    from facelight_torch.cli import COMMANDS

    lazy = sorted(cmd for cmd, (mod, _) in COMMANDS.items() if mod.split(".")[0] == "train")
    assert lazy == ["bench", "train"]


def test_importing_every_core_module_leaves_train_unloaded():
    code = (
        "import importlib, pkgutil, sys\n"
        "import facelight_torch\n"
        "names = [m.name for m in pkgutil.walk_packages(facelight_torch.__path__, 'facelight_torch.')]\n"
        "for n in names:\n"
        "    importlib.import_module(n)\n"
        "bad = sorted(m for m in sys.modules if m == 'train' or m.startswith('train.'))\n"
        "print(len(names), bad)\n"
        "sys.exit(1 if bad or len(names) < 40 else 0)\n"
    )
    env = dict(os.environ, PYOPENGL_PLATFORM="egl", GLOG_minloglevel="2")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, f"{r.stdout[-500:]}\n{r.stderr[-2000:]}"
