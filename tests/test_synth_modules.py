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
