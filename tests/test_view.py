"""``facelight view``: the page folder, its errors, and (in headless Chromium) that the page follows the video time
and lights its scene from the frame's light (a light from +x brightens the right of the white sphere)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from facelight_torch.apps.view import build_view, screenshot
from facelight_torch.apps.video import VideoWriter
from facelight_torch.cli import main
from facelight_torch.light.sh import project_directional
from facelight_torch.render import web

FPS = 10
N = 30


def _light(d) -> np.ndarray:
    v = torch.tensor(d, dtype=torch.float64)
    e = project_directional(v / v.norm(), 2).numpy().copy()
    e[0] += 0.1
    return np.repeat(e[None], 3, axis=0)


@pytest.fixture()
def fake_run(tmp_path):
    """A run folder: frames 0-14 lit from +x (right), 15-29 from -x (left); a grey video with a frame counter."""
    run = tmp_path / "run"
    run.mkdir()
    rows = []
    for i in range(N):
        d = (1.0, 0.2, 0.6) if i < N // 2 else (-1.0, 0.2, 0.6)
        dn = (np.asarray(d) / np.linalg.norm(d)).tolist()
        rows.append({"frame": i, "t": i / FPS, "face": True, "usable": True, "held": False,
                     "sh": _light(d).tolist(), "direction": dn, "intensity": 1.0, "confidence": 0.5 + i / 100,
                     "raw_direction": dn, "pose": {"rotation": np.eye(3).tolist(), "translation": [0, 0, -500]}})
    (run / "lighting.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    (run / "summary.json").write_text(json.dumps({"object": "glasses", "frames": N}))
    with VideoWriter(run / "augmented.mp4", 160, 120, FPS) as w:
        for i in range(N):
            f = np.full((120, 160, 3), 60, np.uint8)
            f[:, : 5 * (i + 1)] = 200
            w.write(f)
    return run


def test_page_folder_is_self_contained(web_engine, fake_run, tmp_path) -> None:
    out = build_view(fake_run, tmp_path / "view")
    names = {p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()}
    assert {"index.html", "viewer.js", "augmented.mp4", "light.json", "frames.json", "object.json",
            "three/three.module.js"} <= names
    html = (out / "index.html").read_text() + (out / "viewer.js").read_text()
    assert "http://" not in html and "https://" not in html  # nothing fetched from the network at view time
    light = json.loads((out / "light.json").read_text())
    assert light["engine"] == "threejs" and len(light["frames"]) == N
    np.testing.assert_allclose(np.asarray(light["frames"][0]["coefficients"]).T, math.pi * _light((1, .2, .6)),
                               rtol=1e-6)
    meta = json.loads((out / "frames.json").read_text())
    assert meta["object"] == "glasses" and meta["fps"] == pytest.approx(FPS)
    assert json.loads((out / "object.json").read_text())["name"] == "glasses"
    # a second build replaces the first view folder; an unrelated folder is never replaced
    build_view(fake_run, out, object_name="cap")
    assert json.loads((out / "object.json").read_text())["name"] == "cap"
    other = tmp_path / "precious"
    other.mkdir()
    (other / "data.txt").write_text("keep")
    with pytest.raises(Exception, match="not a `facelight view` folder"):
        build_view(fake_run, other)
    assert (other / "data.txt").read_text() == "keep"


def test_view_errors_name_the_file(tmp_path, capsys) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["view", str(empty), "--out", str(tmp_path / "v")]) == 2
    err = capsys.readouterr().err
    assert "lighting.jsonl" in err and "Traceback" not in err
    (empty / "lighting.jsonl").write_text('{"frame": 0, "t": 0}\n')
    assert main(["view", str(empty), "--out", str(tmp_path / "v")]) == 2
    assert "augmented.mp4" in capsys.readouterr().err
    assert main(["view", str(tmp_path / "nope"), "--out", str(tmp_path / "v")]) == 2
    assert "nope" in capsys.readouterr().err
    assert not (tmp_path / "v").exists()


def test_page_follows_video_and_light(web_engine, fake_run, tmp_path) -> None:
    out = build_view(fake_run, tmp_path / "view")
    with web.serve_folder(out) as url:
        pages = web.run_pages([{"url": f"{url}index.html?t=0.5", "screenshot": None},
                               {"url": f"{url}index.html?t=2.2", "screenshot": None},
                               {"url": f"{url}index.html?t=2.2&probeOnly=1", "screenshot": None},
                               {"url": f"{url}index.html?play=1", "screenshot": None}],
                              viewport=(900, 480))
    for p in pages:
        assert p["error"] is None and p["result"], p
        assert not [c for c in p["console"] if c.startswith(("error", "pageerror"))], p["console"]
    a, b, c, d = (p["result"] for p in pages)
    # while the video plays, every presented video frame shows the light of the frame at its media time
    played = np.asarray(d["played"], np.float64)
    assert d["videoOk"] and len(played) >= 5, d
    assert np.all(np.diff(played[:, 1]) >= 0) and played[-1, 1] > played[0, 1]
    np.testing.assert_array_equal(played[:, 1], np.minimum(np.floor(played[:, 0] * FPS + 0.5), N - 1))
    assert a["videoOk"] and a["revision"] == "170"
    assert a["frame"] == 5 and b["frame"] == 22 and c["frame"] == 22
    assert a["confidence"] == pytest.approx(0.55) and b["confidence"] == pytest.approx(0.72)
    assert a["directional"] and b["directional"] and not c["directional"]
    assert a["direction"][0] > 0.8 and b["direction"][0] < -0.8
    s = a["samples"]
    assert s["right"] > s["left"] + 40, s  # lit from the right
    for r in (b, c):
        assert r["samples"]["left"] > r["samples"]["right"] + 40, r["samples"]  # lit from the left
    # the --screenshot path of the command
    state = screenshot(out, tmp_path / "shot.png", at=1.0)
    assert state["frame"] == 10 and (tmp_path / "shot.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_screenshot_shows_the_video_frame_only(web_engine, tmp_path) -> None:
    """`facelight view --screenshot` of a uniform grey clip: the video box holds that grey and nothing else (it
    had Chromium's loading spinner, a black arc, over the video in most screenshots taken right after the seek).
    Reference: the grey level written into the clip (PyAV decodes it back within a few levels)."""
    from PIL import Image

    run = tmp_path / "run"
    run.mkdir()
    sh = _light((1.0, 0.2, 0.6))
    rows = [{"frame": i, "t": i / FPS, "face": True, "usable": True, "held": False, "sh": sh.tolist(),
             "direction": [1, 0, 0], "intensity": 1.0, "confidence": 0.5, "raw_direction": [1, 0, 0],
             "pose": {"rotation": np.eye(3).tolist(), "translation": [0, 0, -500]}} for i in range(N)]
    (run / "lighting.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    with VideoWriter(run / "augmented.mp4", 160, 120, FPS) as w:
        for _ in range(N):
            w.write(np.full((120, 160, 3), 120, np.uint8))
    out = build_view(run, tmp_path / "view")
    for k, at in enumerate((0.9, 1.7, 2.4)):
        shot = tmp_path / f"shot{k}.png"
        screenshot(out, shot, at=at, viewport=(1000, 600))
        im = np.asarray(Image.open(shot).convert("L")).astype(int)
        box = im[60:400, 20:490]  # the video pane (x 12-494, y 46-408 at this viewport), inside its rounded edge
        assert abs(np.median(box) - 120) <= 3 and box.min() >= 110 and box.max() <= 130, (at, box.min(), box.max())


@pytest.mark.parametrize("name", ["shot.jpg", "shots"])
def test_screenshot_name_checked_before_the_page_is_built(fake_run, tmp_path, capsys, name) -> None:
    """`--screenshot` must name a .png file: a folder or another extension is a one-line error naming it before
    anything is built or a browser started (was: playwright's 'determineScreenshotType' stack tail, after the page
    folder had been written); an existing folder of that name is left as it was."""
    target = tmp_path / name
    if not target.suffix:
        target.mkdir()
        (target / "keep.png").write_bytes(b"earlier")
    assert main(["view", str(fake_run), "--out", str(tmp_path / "v"), "--screenshot", str(target)]) == 2
    err = capsys.readouterr().err
    assert str(target) in err and ".png" in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "v").exists()
    if target.is_dir():
        assert [p.name for p in target.iterdir()] == ["keep.png"] and (target / "keep.png").read_bytes() == b"earlier"


def test_page_server_is_quiet_when_the_browser_drops_a_connection(tmp_path) -> None:
    """A client that resets the connection mid-transfer (a <video> seeking, chromium closing) is not an error:
    the server does not call handle_error (which prints a ConnectionResetError traceback on stderr)."""
    import socket
    import struct
    import threading
    import time

    (tmp_path / "big.mp4").write_bytes(b"\0" * (16 << 20))  # larger than the socket buffers: the send blocks
    server = web.make_server(tmp_path)
    errors = []
    server.handle_error = lambda request, address: errors.append(address)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        for rng in ("", "Range: bytes=100-\r\n"):
            s = socket.create_connection(server.server_address)
            s.sendall(f"GET /big.mp4 HTTP/1.1\r\nHost: x\r\n{rng}\r\n".encode())
            assert s.recv(4096).startswith(b"HTTP/1.0 20")
            s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))  # close = reset
            s.close()
        time.sleep(0.5)
    finally:
        server.shutdown()
        server.server_close()
    assert errors == []
