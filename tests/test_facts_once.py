"""A fact is written once: the code (strings and comments left out) of ``facelight_torch``, ``train`` and
``export`` states each of these constants and formulas in exactly one module, the one that owns it."""
from __future__ import annotations

import io
import re
import tokenize
from functools import lru_cache
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("facelight_torch", "train", "export")


@lru_cache(maxsize=None)
def _code(path: Path) -> str:
    """The file's tokens without docstrings and comments (other string literals stay: they can be facts)."""
    out, prev = [], tokenize.NEWLINE
    toks = list(tokenize.generate_tokens(io.StringIO(path.read_text()).readline))
    for i, tok in enumerate(toks):
        nxt = toks[i + 1].type if i + 1 < len(toks) else tokenize.ENDMARKER
        lone = prev in (tokenize.NEWLINE, tokenize.NL, tokenize.INDENT, tokenize.DEDENT) and nxt in (
            tokenize.NEWLINE, tokenize.ENDMARKER)
        if tok.type == tokenize.COMMENT or (tok.type == tokenize.STRING and lone):
            continue
        out.append(tok.string)
        if tok.type not in (tokenize.NL, tokenize.COMMENT):
            prev = tok.type
    return " ".join(out)


def _files() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py"))


#: fact -> (pattern over the code, the one module allowed to state it)
FACTS = {
    "luma weights": (r"0\s*\.\s*2126|0\s*\.\s*7152|0\s*\.\s*0722", "facelight_torch/light/core.py"),
    "band-1 constant sqrt(3 / (4 pi))": (r"sqrt\s*\(\s*3(\s*\.\s*0)?\s*/\s*\(\s*4", "facelight_torch/light/core.py"),
    "band-0 constant 1 / (2 sqrt(pi))": (r"0\s*\.\s*5\s*/\s*(math|np)\s*\.\s*sqrt\s*\(\s*(math|np)\s*\.\s*pi",
                                         "facelight_torch/light/core.py"),
    "sqrt(4 pi)": (r"sqrt\s*\(\s*4(\s*\.\s*0)?\s*\*\s*(math|np)\s*\.\s*pi\s*\)", "facelight_torch/light/core.py"),
    "status reasons": (r"too few valid positions|face too dark", "facelight_torch/light/core.py"),
    "status code values": (r"STATUS_OK\s*,\s*STATUS_TOO_FEW\s*,[^=\n]*=", "facelight_torch/light/core.py"),
    "angle between directions (a dot product clipped to [-1, 1])": (
        r"clip\s*\(\s*(np\s*\.\s*)?(sum|dot)\s*\(.*,\s*-\s*1|clip\s*\([^,()]*@[^,()]*,\s*-\s*1",
        "facelight_torch/light/core.py"),
    "angle of a rotation": (r"(arccos|acos)\s*\(.*trace", "facelight_torch/camera.py"),
    "FACE_OVAL indices": (r"10\s*,\s*21\s*,\s*54\s*,\s*58", "facelight_torch/face/landmarks.py"),
    "pixel centre": (r"PIXEL_CENTRE\s*=", "facelight_torch/camera.py"),
    "Euler order": (r"def rotation_from_euler", "facelight_torch/camera.py"),
}


@pytest.mark.parametrize("fact", sorted(FACTS))
def test_fact_is_written_once(fact):
    pattern, owner = FACTS[fact]
    rx = re.compile(pattern)
    where = sorted({str(p.relative_to(REPO)) for p in _files() if rx.search(_code(p))})
    assert where == [owner], f"{fact}: stated in {where}, should be only in {owner}"


def test_the_scan_sees_code_but_not_docstrings(tmp_path):
    p = tmp_path / "planted.py"
    p.write_text('"""LUMA = (0.2126, 0.7152, 0.0722)"""\n# 0.2126\nw = [0.2126, 0.7152]\n'
                 'def f():\n    """face too dark"""\n    return "face too dark"\n')
    code = _code(p)
    assert len(re.findall(FACTS["luma weights"][0], code)) == 2
    assert len(re.findall(FACTS["status reasons"][0], code)) == 1
