"""``facelight view DIR --out PAGE_DIR [--serve] [--screenshot PNG]``: judge an estimate in a real engine.

``DIR`` is a ``facelight run`` output folder (``lighting.jsonl``, ``augmented.mp4``, ``summary.json``). The
command writes a self-contained page folder (nothing is fetched at view time):

* ``index.html`` + ``viewer.js`` (from ``facelight_torch/data/viewer/``): the video beside a three.js scene with a
  white diffuse sphere (``MeshLambertMaterial``), a glossy sphere (``MeshStandardMaterial``, roughness 0.2) and
  the run's virtual object (vertex albedo, turned by the frame's head pose), lit per frame; the page follows the
  video's time (``requestVideoFrameCallback``) and shows the frame's direction, intensity and confidence;
* ``augmented.mp4`` (copied), ``light.json`` (``facelight convert --to threejs`` of ``lighting.jsonl``: the page
  builds its ``LightProbe`` from it exactly as the README snippet does), ``frames.json`` (per frame: facelight's
  direction, intensity, confidence, held flag and head rotation), ``object.json`` (the object's mesh);
* ``three/``: the pinned three.js r170 from ``web/node_modules`` (``three.module.js``).

Light in the scene: the ``LightProbe`` alone, or (the checkbox, on by default, ``--probe-only`` turns it off) the
probe minus a delta light along the dominant direction plus a ``DirectionalLight`` carrying that delta: for the
default model (ambient + one directional light) the probe is then the ambient part, the diffuse sphere gets the
exact clamped cosine instead of its degree-2 approximation, and the glossy sphere gets a highlight.

``--serve`` serves the folder on 127.0.0.1 (with HTTP Range requests, so the video seeks) and prints the URL
until Ctrl-C; the page needs a server because browsers do not load ES modules from ``file://``.
``--screenshot PNG`` opens the page in headless Chromium (the engine test's browser), seeks to ``--at`` seconds
and saves a screenshot.

The folder is written under a temporary name and renamed when complete; an existing ``PAGE_DIR`` is replaced only
if it is an earlier ``facelight view`` folder (it holds ``.facelight-view``).

Example:
    $ facelight demo && facelight view facelight-demo --out view --serve
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from facelight_torch.atomic import OutputError, ensure_writable_dir
from facelight_torch.errors import InputError
from facelight_torch.paths import DATA_DIR

__all__ = ["build_view", "screenshot", "serve", "configure_parser", "main"]

VIEWER_DIR = DATA_DIR / "viewer"
MARKER = ".facelight-view"


def _read_run(run_dir: Path) -> tuple[list[dict], dict]:
    lighting = run_dir / "lighting.jsonl"
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: no such folder (expected a `facelight run` output folder)")
    if not lighting.is_file():
        raise InputError(f"{lighting}: no such file (DIR must be a `facelight run` output folder)")
    from facelight_torch.errors import read_jsonl

    rows = read_jsonl(lighting, "lighting file")
    summary: dict = {}
    sp = run_dir / "summary.json"
    if sp.is_file():
        try:
            summary = json.loads(sp.read_text(encoding="utf-8"))
        except json.JSONDecodeError as e:
            raise InputError(f"{sp}: not JSON ({e})") from None
    video = run_dir / "augmented.mp4"
    if not video.is_file():
        raise InputError(f"{video}: no such file (run `facelight run` without --no-video)")
    return rows, summary


def _fps(rows: list[dict]) -> float:
    t = np.array([r["t"] for r in rows if r.get("t") is not None], np.float64)
    dt = np.diff(t)
    dt = dt[dt > 0]
    return float(1.0 / np.median(dt)) if len(dt) else 30.0


def _object_json(name: str) -> dict:
    from facelight_torch.render.compositor import load_asset

    a = load_asset(name, prefer_baked=True)
    r = lambda x, n: [round(float(v), n) for v in np.asarray(x, np.float64).ravel()]  # noqa: E731
    return {"name": a.name, "vertices": r(a.vertices, 3), "normals": r(a.normals, 4), "albedo": r(a.albedo, 4),
            "faces": [int(v) for v in np.asarray(a.faces).ravel()]}


def build_view(run_dir: str | os.PathLike, out_dir: str | os.PathLike, object_name: str | None = None,
               directional: bool = True) -> Path:
    """Write the page folder for a ``facelight run`` output (see the module doc); returns ``out_dir``.

    Raises:
        InputError: ``run_dir`` is not a run folder (names the missing file). OutputError: ``out_dir`` exists and
        is not an earlier view folder, or cannot be written. WebEngineMissing: three.js is not installed.
    """
    from facelight_torch.apps.convert import convert_file
    from facelight_torch.render import web

    run = Path(run_dir)
    rows, summary = _read_run(run)
    three = web.three_files("r170")  # fail before writing anything
    obj = object_name or summary.get("object") or "nose"
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / MARKER).is_file())):
        raise OutputError(f"{out}: exists and is not a `facelight view` folder; not replacing it")
    parent = ensure_writable_dir(out.parent if str(out.parent) else Path("."))
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=parent))
    try:
        for f in ("index.html", "viewer.js"):
            shutil.copyfile(VIEWER_DIR / f, tmp / f)
        shutil.copyfile(run / "augmented.mp4", tmp / "augmented.mp4")
        convert_file(run / "lighting.jsonl", "threejs", tmp / "light.json")
        frames = [{"direction": r.get("direction"), "intensity": r.get("intensity"),
                   "confidence": r.get("confidence"), "held": bool(r.get("held", False)),
                   "rotation": (r.get("pose") or {}).get("rotation")} for r in rows]
        meta = {"source": str(run), "fps": _fps(rows), "directional": bool(directional), "object": obj,
                "three": web.three_release("r170"), "frames": frames}
        (tmp / "frames.json").write_text(json.dumps(meta, allow_nan=False))
        (tmp / "object.json").write_text(json.dumps(_object_json(obj)))
        for rel, src in three.items():
            p = tmp / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, p)
        (tmp / MARKER).write_text("written by `facelight view`; the folder is replaced by the next run\n")
        os.chmod(tmp, 0o755)
        old = None
        if out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=parent))
            os.replace(out, old / out.name)
        os.replace(tmp, out)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def screenshot(page_dir: str | os.PathLike, png: str | os.PathLike, at: float = 1.0,
               viewport: tuple[int, int] = (1000, 600)) -> dict:
    """Open a view folder in headless Chromium, seek to ``at`` seconds, save a PNG; returns the page's state."""
    from facelight_torch.atomic import atomic_path
    from facelight_torch.errors import FacelightError
    from facelight_torch.render import web

    target = Path(png)
    _check_png(target)
    with atomic_path(target) as tmp_png, web.serve_folder(page_dir) as url:
        page = web.run_pages([{"url": f"{url}index.html?t={at}", "screenshot": str(tmp_png.resolve())}],
                             viewport=viewport)[0]
        if page["error"] or not page["result"]:
            raise FacelightError(f"{page_dir}: the page did not load in chromium ({page['error']}); "
                                 f"console: {page['console'][-3:]}")
    return page["result"]


def _check_png(path: Path) -> None:
    """The screenshot is a PNG (the browser picks the format by the extension): refuse a folder or another name."""
    if path.is_dir():
        raise InputError(f"--screenshot {path}: is a folder, give a file name ending in .png")
    if path.suffix.lower() != ".png":
        raise InputError(f"--screenshot {path}: the screenshot is a PNG, give a file name ending in .png")


def serve(page_dir: str | os.PathLike, port: int = 0) -> None:
    """Serve the folder on 127.0.0.1 until interrupted, printing the URL."""
    from facelight_torch.render.web import make_server

    import signal

    server = make_server(page_dir, port)
    # stop cleanly on SIGTERM too (and on SIGINT when started in the background, where SIGINT is ignored)
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    print(f"facelight view: serving {page_dir} at http://127.0.0.1:{server.server_address[1]}/ (Ctrl-C to stop)",
          flush=True)
    try:
        server.serve_forever()
    finally:
        with contextlib.suppress(Exception):
            server.server_close()


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``facelight view``."""
    parser.add_argument("dir", help="a `facelight run` output folder (lighting.jsonl, augmented.mp4)")
    parser.add_argument("--out", required=True, help="page folder to write (index.html, video, light, three.js)")
    parser.add_argument("--object", choices=("nose", "glasses", "cap"),
                        help="virtual object (default: the run's, from summary.json)")
    parser.add_argument("--probe-only", action="store_true",
                        help="light the scene with the LightProbe alone (no DirectionalLight split off)")
    parser.add_argument("--serve", action="store_true", help="serve the page on 127.0.0.1 and print the URL")
    parser.add_argument("--port", type=int, default=0, help="port for --serve (default: a free one)")
    parser.add_argument("--screenshot", help="save a PNG of the page taken in headless chromium")
    parser.add_argument("--at", type=float, default=1.0, help="video time (s) of the screenshot (default 1)")


def main(args: argparse.Namespace) -> int:
    """``facelight view``."""
    if not 0 <= args.port <= 65535:
        raise InputError(f"--port must be 0..65535, got {args.port}")
    if args.screenshot:
        _check_png(Path(args.screenshot))  # before the page is built
    out = build_view(args.dir, args.out, args.object, directional=not args.probe_only)
    print(f"wrote {out} (open it through a web server: --serve, or `python -m http.server -d {out}`)")
    if args.screenshot:
        state = screenshot(out, args.screenshot, args.at)
        print(f"wrote {args.screenshot} (frame {state.get('frame')}, video decoded: {state.get('videoOk')})")
    if args.serve:
        try:
            serve(out, args.port)
        except KeyboardInterrupt:
            print("facelight view: stopped", flush=True)
    return 0
