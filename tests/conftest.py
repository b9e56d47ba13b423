"""Shared fixtures. Data from ../shared is found through FACELIGHT_SHARED (default: ../shared beside the repo);
tests that need it skip with a clear reason where it is absent."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

from facelight_torch.config import shared_dir  # noqa: E402


@pytest.fixture(scope="session")
def yale_dir() -> Path:
    d = shared_dir() / "data" / "CroppedYale"
    if not d.is_dir():
        pytest.skip(f"Cropped Yale B not found at {d} (set FACELIGHT_SHARED to the folder holding data/CroppedYale)")
    return d


@pytest.fixture(scope="session")
def sfm_dir() -> Path:
    d = shared_dir() / "facemodels" / "sfm"
    if not (d / "sfm_shape_3448.bin").is_file():
        pytest.skip(f"Surrey Face Model not found at {d} (set FACELIGHT_SHARED; get it from the eos project)")
    return d


@pytest.fixture(scope="session")
def web_engine() -> None:
    """Debian's chromium, Node.js, playwright-core and the pinned three.js (r170, r187) from ``scripts/install``:
    skip with the reason where they are absent, but fail in CI (``CI`` set), whose install step must have them."""
    from facelight_torch.render import web

    why = web.missing_parts(tuple(web.THREE_VERSIONS))
    if why is not None:
        if os.environ.get("CI"):
            pytest.fail(f"CI must have the web engine (scripts/install): {why}")
        pytest.skip(f"web engine not installed: {why}")


@pytest.fixture(scope="session")
def studio_frames():
    """The first 12 frames of the real studio clip (512x512 BGR), or skip."""
    p = shared_dir() / "data" / "video" / "studio_talking_head.mp4"
    if not p.is_file():
        pytest.skip(f"studio clip not found at {p} (set FACELIGHT_SHARED to the folder holding data/video)")
    import av

    with av.open(str(p)) as c:
        out = []
        for f in c.decode(c.streams.video[0]):
            out.append(f.to_ndarray(format="bgr24"))
            if len(out) == 12:
                break
    return out


@pytest.fixture(scope="module")
def cache_env(tmp_path_factory):
    """Keep the PRT cache of the test run out of the user's cache."""
    import os

    old = os.environ.get("FACELIGHT_CACHE")
    os.environ["FACELIGHT_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    yield
    if old is None:
        os.environ.pop("FACELIGHT_CACHE", None)
    else:
        os.environ["FACELIGHT_CACHE"] = old
