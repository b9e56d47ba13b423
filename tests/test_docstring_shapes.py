"""Every public function or method of the packages whose signature takes or returns arrays (annotated
``np.ndarray`` or ``Tensor``) says the shapes in its docstring (kornia style).

A simple heuristic: the docstring (for ``__init__`` of a dataclass and ``forward``/``__call__`` of a module, the
class docstring counts too) must hold a shape such as ``(N, 3)``, ``(J,)``, ``(..., 3)``, ``(3, K)``,
``(height, 2 height, 3)`` or ``(...)``, or say "any shape".
"""
from __future__ import annotations

import importlib
import inspect
import os
import pkgutil
import re

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

PACKAGES = ("facelight_torch", "train", "export")
_DIM = (r"(?:>=\s*|<=\s*)?(?:\d+\s*\*?\s*(?=[A-Za-z(]))?(?:\.\.\.|[A-Za-z_][A-Za-z0-9_']*|\d+)"
        r"(?:\s*[-+*/]\s*(?:\d+|[A-Za-z_]\w*|\([^()]*\)))*")
SHAPE = re.compile(r"\(\s*" + _DIM + r"\s*,(?:\s*" + _DIM + r"\s*,)*\s*(?:" + _DIM + r")?\s*\)|\(\.\.\.\)|any shape")
ARRAY = re.compile(r"\b(ndarray|Tensor|NDArray)\b")


def _modules():
    for pkg in PACKAGES:
        p = importlib.import_module(pkg)
        yield p
        for m in pkgutil.walk_packages(p.__path__, pkg + "."):
            yield importlib.import_module(m.name)


def _public_callables():
    """(qualified name, function, owning class or None) of every public function and method defined in the
    packages."""
    for mod in _modules():
        for name, obj in vars(mod).items():
            if name.startswith("_") or getattr(obj, "__module__", None) != mod.__name__:
                continue
            if inspect.isfunction(obj):
                yield f"{mod.__name__}.{name}", obj, None
            elif inspect.isclass(obj):
                for mname, m in vars(obj).items():
                    if mname.startswith("_") and mname not in ("__init__", "__call__"):
                        continue
                    f = m.fget if isinstance(m, property) else getattr(m, "__func__", m)
                    if inspect.isfunction(f):
                        yield f"{mod.__name__}.{name}.{mname}", f, obj


def _missing(items) -> list[str]:
    bad = []
    for qname, f, cls in items:
        annotations = " ".join(str(v) for v in getattr(f, "__annotations__", {}).values())
        if not ARRAY.search(annotations):
            continue
        doc = inspect.getdoc(f) or ""
        if cls is not None and f.__name__ in ("__init__", "__call__", "forward"):
            doc += "\n" + (inspect.getdoc(cls) or "")
        if not SHAPE.search(doc):
            bad.append(qname)
    return bad


def test_every_public_array_function_documents_shapes():
    items = list(_public_callables())
    assert len(items) > 300  # the walk saw the packages
    bad = _missing(items)
    assert bad == [], f"{len(bad)} public functions take or return arrays without a shape in the docstring: {bad}"


def test_the_heuristic():
    def good(x: "np.ndarray") -> "np.ndarray":
        """Points (N, 2) -> (N,)."""

    def also_good(x: "Tensor") -> "Tensor":
        """Directions (..., 3), a map (height, 2 height, 3)."""

    def bad(x: "np.ndarray") -> float:
        """The mean of x."""

    def untyped(x):
        """No arrays in the signature: not checked."""

    found = _missing([(f.__name__, f, None) for f in (good, also_good, bad, untyped)])
    assert found == ["bad"]
