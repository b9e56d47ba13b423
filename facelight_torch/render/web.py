"""The web engine: the pinned three.js, Debian's Chromium, a local file server and the page driver.

Used by the engine test (``tests/test_engine_threejs.py``) and by ``facelight view``. Nothing here touches the
network: three.js comes from ``web/node_modules`` (installed by ``scripts/install`` from the committed
``web/package-lock.json``), Chromium is Debian's ``/usr/bin/chromium``, pages are served on 127.0.0.1.

The driver is ``web/drive.mjs`` (Node.js + ``playwright-core``, launched with ``executablePath`` = Debian's
chromium, so nothing downloads a browser): it opens each page, waits until the page sets
``window.facelightDone = true``, returns ``window.facelightResult`` and the console, and can take a screenshot.
Why playwright-core: one npm package with no dependencies, pinned in the same lock file as three.js, that
launches a given Chromium binary (no browser download) and gives waiting, evaluation, console capture and
screenshots; chromedriver + selenium would add a Debian and a PyPI package for the same, and the raw DevTools
protocol would need a WebSocket client and hand-written waiting.

Example:
    >>> WEB_DIR.name
    'web'
"""
from __future__ import annotations

import contextlib
import functools
import http.server
import json
import os
import re
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path
from typing import Iterator

from facelight_torch.errors import FacelightError
from facelight_torch.paths import REPO_DIR

__all__ = ["WEB_DIR", "THREE_VERSIONS", "WebEngineMissing", "three_files", "three_release", "copy_three",
           "find_chromium", "find_node", "missing_parts", "make_server", "serve_folder", "run_pages"]

#: the folder with package.json / package-lock.json (three, playwright-core) and drive.mjs
WEB_DIR = REPO_DIR / "web"
#: three.js releases pinned in web/package.json: name -> npm folder under web/node_modules
THREE_VERSIONS = {"r170": "three", "r187": "three-r187"}

INSTALL_HINT = ("run `bash scripts/install` (it installs Debian's chromium and `npm ci --prefix web`), "
                "or just `npm ci --prefix web` for three.js")


class WebEngineMissing(FacelightError, FileNotFoundError):
    """three.js, Node.js or Chromium is not installed; the message names what and how to install it."""


def three_files(version: str = "r170") -> dict[str, Path]:
    """Files of a pinned three.js to copy into a page folder: relative name -> installed path.

    ``three/three.module.js`` (plus ``three/three.core.js`` from r171 on) and the add-on
    ``three/addons/webxr/XREstimatedLight.js``; a page maps ``"three"`` to ``./three/three.module.js`` and
    ``"three/addons/"`` to ``./three/addons/`` in its import map.

    Raises:
        WebEngineMissing: the version is not installed in ``web/node_modules`` (names the missing file).
    """
    if version not in THREE_VERSIONS:
        raise WebEngineMissing(f"unknown three.js version {version!r}: pinned are {', '.join(THREE_VERSIONS)}")
    root = WEB_DIR / "node_modules" / THREE_VERSIONS[version]
    files = {"three/three.module.js": root / "build" / "three.module.js",
             "three/addons/webxr/XREstimatedLight.js": root / "examples" / "jsm" / "webxr" / "XREstimatedLight.js"}
    core = root / "build" / "three.core.js"
    if core.is_file():
        files["three/three.core.js"] = core
    for p in files.values():
        if not p.is_file():
            raise WebEngineMissing(f"three.js {version} not installed: {p} is missing ({INSTALL_HINT})")
    return files


def three_release(version: str = "r170") -> str:
    """The installed release string of a pinned three.js, e.g. ``"170"`` (read from its module's REVISION)."""
    text = three_files(version)["three/three.module.js"].read_text(encoding="utf-8", errors="replace")
    m = re.search(r"REVISION\s*=\s*'(\d+)", text)
    if m is None and "three/three.core.js" in three_files(version):
        m = re.search(r"REVISION\s*=\s*'(\d+)", three_files(version)["three/three.core.js"].read_text())
    return m.group(1) if m else "?"


def copy_three(dest: str | os.PathLike, version: str = "r170") -> list[Path]:
    """Copy a pinned three.js into ``dest`` (see :func:`three_files`); returns the written paths."""
    out = []
    for rel, src in three_files(version).items():
        p = Path(dest) / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, p)
        out.append(p)
    return out


def find_chromium() -> Path:
    """Debian's Chromium (``$FACELIGHT_CHROMIUM``, else ``chromium`` on PATH); raises WebEngineMissing."""
    env = os.environ.get("FACELIGHT_CHROMIUM")
    for c in ([env] if env else []) + ["chromium", "chromium-browser"]:
        p = shutil.which(c)
        if p:
            return Path(p)
    raise WebEngineMissing(f"chromium not found on PATH ({INSTALL_HINT}; apt-get install chromium)")


def find_node() -> Path:
    """Node.js and the installed playwright-core driver; raises WebEngineMissing."""
    p = shutil.which("node")
    if not p:
        raise WebEngineMissing("node (Node.js) not found on PATH: needed to drive chromium (web/drive.mjs)")
    if not (WEB_DIR / "node_modules" / "playwright-core" / "package.json").is_file():
        raise WebEngineMissing(f"playwright-core not installed in {WEB_DIR / 'node_modules'} ({INSTALL_HINT})")
    return Path(p)


def missing_parts(versions: tuple[str, ...] = ("r170",)) -> str | None:
    """None when chromium, node, playwright-core and the given three.js versions are installed, else why not."""
    try:
        find_chromium()
        find_node()
        for v in versions:
            three_files(v)
    except WebEngineMissing as e:
        return str(e)
    return None


class _Handler(http.server.SimpleHTTPRequestHandler):
    """Static files with HTTP Range support (browsers seek in a <video> with Range requests)."""

    extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map, ".js": "text/javascript",
                      ".mjs": "text/javascript", ".mp4": "video/mp4", ".json": "application/json"}

    def log_message(self, format: str, *args) -> None:  # noqa: A002 - quiet
        pass

    def handle(self) -> None:
        try:
            super().handle()
        except (ConnectionResetError, BrokenPipeError):
            pass  # the browser dropped the connection (a <video> seeking, a page closed): not an error to print

    def end_headers(self) -> None:
        self.send_header("Cache-Control", "no-store")
        self.send_header("Accept-Ranges", "bytes")
        super().end_headers()

    def send_head(self):  # noqa: ANN201 - stdlib signature
        rng = self.headers.get("Range")
        path = Path(self.translate_path(self.path))
        if not rng or not path.is_file():
            return super().send_head()
        m = re.fullmatch(r"bytes=(\d*)-(\d*)", rng.strip())
        size = path.stat().st_size
        if not m or (not m.group(1) and not m.group(2)):
            return super().send_head()
        if m.group(1):
            start = int(m.group(1))
            end = min(int(m.group(2)), size - 1) if m.group(2) else size - 1
        else:
            start, end = max(size - int(m.group(2)), 0), size - 1
        if start >= size or start > end:
            self.send_response(416)
            self.send_header("Content-Range", f"bytes */{size}")
            self.end_headers()
            return None
        f = open(path, "rb")  # noqa: SIM115 - closed by copyfile's caller
        f.seek(start)
        self.send_response(206)
        self.send_header("Content-Type", self.guess_type(str(path)))
        self.send_header("Content-Range", f"bytes {start}-{end}/{size}")
        self.send_header("Content-Length", str(end - start + 1))
        self.end_headers()
        self._remaining = end - start + 1
        return f

    def copyfile(self, source, outputfile) -> None:  # noqa: ANN001
        n = getattr(self, "_remaining", None)
        if n is None:
            return super().copyfile(source, outputfile)
        self._remaining = None
        while n > 0:
            buf = source.read(min(n, 1 << 16))
            if not buf:
                break
            outputfile.write(buf)
            n -= len(buf)


def make_server(folder: str | os.PathLike, port: int = 0) -> http.server.ThreadingHTTPServer:
    """An HTTP server for ``folder`` on 127.0.0.1 (``port`` 0 = a free one); call ``serve_forever()``."""
    handler = functools.partial(_Handler, directory=str(folder))
    try:
        server = http.server.ThreadingHTTPServer(("127.0.0.1", port), handler)
    except OSError as e:
        raise FacelightError(f"cannot serve on 127.0.0.1:{port} ({e.strerror or e})") from None
    server.daemon_threads = True
    return server


@contextlib.contextmanager
def serve_folder(folder: str | os.PathLike, port: int = 0) -> Iterator[str]:
    """Serve ``folder`` on 127.0.0.1 in a background thread; yields the base URL (``http://127.0.0.1:P/``)."""
    server = make_server(folder, port)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=5)


def run_pages(pages: list[dict], viewport: tuple[int, int] = (800, 600), timeout_s: float = 30.0) -> list[dict]:
    """Open pages in headless Chromium and return what each left in ``window.facelightResult``.

    Args:
        pages: ``[{"url": str, "screenshot": path or None}]``.
        viewport: browser viewport (width, height) in CSS pixels.
        timeout_s: how long each page may take to set ``window.facelightDone``.

    Returns:
        one dict per page: ``url``, ``result`` (the page's JSON value), ``error`` (None, or why the wait failed),
        ``console`` (list of "type: text" lines, page errors included), ``screenshot``.

    Raises:
        WebEngineMissing: chromium, node or playwright-core is missing. FacelightError: the driver failed.
    """
    chromium = find_chromium()
    node = find_node()
    with tempfile.TemporaryDirectory(prefix="facelight-chromium-") as tmp:
        spec = {"chromium": str(chromium), "timeout_ms": int(timeout_s * 1000), "viewport": list(viewport),
                "user_data_dir": str(Path(tmp) / "profile"), "pages": pages}
        spec_path = Path(tmp) / "spec.json"
        spec_path.write_text(json.dumps(spec))
        try:
            proc = subprocess.run([str(node), str(WEB_DIR / "drive.mjs"), str(spec_path)], capture_output=True,
                                  text=True, timeout=timeout_s * len(pages) + 60, cwd=str(WEB_DIR))
        except subprocess.TimeoutExpired:
            raise FacelightError(f"web/drive.mjs: chromium did not finish within {timeout_s * len(pages) + 60:.0f} s"
                                 ) from None
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        raise FacelightError(f"web/drive.mjs failed (exit {proc.returncode}): {' | '.join(tail)}")
    try:
        return json.loads(proc.stdout.strip().splitlines()[-1])["pages"]
    except (IndexError, json.JSONDecodeError, KeyError):
        raise FacelightError(f"web/drive.mjs printed no result: {(proc.stderr or proc.stdout)[-300:]!r}") from None
