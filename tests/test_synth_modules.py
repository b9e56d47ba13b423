"""The synth package's module graph: no import circles (counting imports inside functions) and nothing in it
depends on the ``synthetic`` re-export module."""
from __future__ import annotations

import ast
from pathlib import Path

import facelight_torch.synth as synth_pkg

PKG = "facelight_torch.synth"
ROOT = Path(synth_pkg.__file__).parent


def _imports(path: Path) -> set[str]:
    """Modules of the synth package that ``path`` imports anywhere (top level or inside functions)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        else:
            continue
        out |= {n.split(".")[2] for n in names if n.startswith(PKG + ".") and (ROOT / f"{n.split('.')[2]}.py").is_file()}
    return out


def _graph() -> dict[str, set[str]]:
    return {p.stem: _imports(p) - {p.stem} for p in ROOT.glob("*.py") if p.stem != "__init__"}


def test_no_import_cycles():
    g = _graph()
    state: dict[str, int] = {}

    def visit(n: str, stack: list[str]) -> None:
        state[n] = 1
        for m in sorted(g.get(n, ())):
            assert state.get(m) != 1, "import circle: " + " -> ".join(stack + [n, m])
            if m not in state:
                visit(m, stack + [n])
        state[n] = 2

    for n in sorted(g):
        if n not in state:
            visit(n, [])
    # the checker itself sees a circle when there is one
    g["scene"].add("driver")
    state.clear()
    try:
        visit("driver", [])
    except AssertionError as e:
        assert "circle" in str(e)
    else:
        raise AssertionError("cycle check did not find a planted circle")


def test_only_the_facade_imports_the_modules_it_reexports():
    g = _graph()
    users = sorted(n for n, deps in g.items() if "synthetic" in deps)
    assert users == [], f"synth modules importing the re-export module synthetic.py: {users}"
    assert {"renderer", "driver", "shards", "config"} <= g["synthetic"]


def test_render_worker_modules_do_not_import_torch():
    """A render worker's Python side (driver, worker, renderer, scene drawing with Yale lights, shading) runs
    without torch: importing it costs a worker seconds of start-up and ~100 MB."""
    import subprocess
    import sys
    import textwrap

    code = textwrap.dedent("""
        import sys
        import numpy as np
        from facelight_torch.synth import driver, worker, renderer, ray_engine, engine_compare
        from facelight_torch.synth.config import SyntheticConfig
        from facelight_torch.synth.scene import sample_scene
        from facelight_torch.synth.shading import clamped_cosine_np, irradiance_sh, sh_basis_np
        cfg = SyntheticConfig()
        scenes = [sample_scene(cfg, i, 6) for i in range(40)]
        assert sum(len(s.light_dirs) == 1 for s in scenes) > 5
        irradiance_sh(np.ones((3, 9)), np.array([[0.0, 0.0, 1.0]])); sh_basis_np(np.array([0.0, 1.0, 0.0]), 4)
        clamped_cosine_np(4)
        print("torch" in sys.modules)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "False", "a render worker module imports torch"
