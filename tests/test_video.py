"""`facelight run`: outputs on a short clip of the bundled recording, the overlay on the face, frames without a
face, input errors (named, no traceback), atomic outputs. Needs nothing from ../shared."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from facelight_torch.synth.recording import DEMO_DIR

FRAMES = 120  # the demo's static-light segment: the head sweeps its whole yaw / pitch range in it


def _write_video(path: Path, frames: list[np.ndarray], fps: int = 30) -> Path:
    from facelight_torch.apps.video import VideoWriter

    with VideoWriter(path, frames[0].shape[1], frames[0].shape[0], fps) as w:
        for f in frames:
            w.write(f)
    return path


def _decode(path: Path, n: int | None = None) -> list[np.ndarray]:
    import av

    out = []
    with av.open(str(path)) as c:
        for i, f in enumerate(c.decode(video=0)):
            if n is not None and i >= n:
                break
            out.append(f.to_ndarray(format="bgr24"))
    return out


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    from facelight_torch.apps.video import run_video

    out = tmp_path_factory.mktemp("run")
    s = run_video(DEMO_DIR / "demo.mp4", out, object_name="nose", max_frames=FRAMES, gamma=2.2, progress=False)
    return out, s


def _finite(x) -> bool:
    if isinstance(x, dict):
        return all(_finite(v) for v in x.values())
    if isinstance(x, list):
        return all(_finite(v) for v in x)
    if isinstance(x, float):
        return math.isfinite(x)
    return True


def test_outputs_and_fields(demo_run) -> None:
    out, s = demo_run
    for name in ("augmented.mp4", "lighting.jsonl", "summary.json"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0
    assert not list(out.glob(".*tmp*"))  # no temporary files left
    rows = [json.loads(x) for x in (out / "lighting.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in rows] == list(range(FRAMES))
    assert all(r["face"] for r in rows)
    for r in rows:
        assert {"frame", "t", "face", "sh", "direction", "intensity", "confidence", "pose"} <= set(r)
        assert np.asarray(r["sh"]).shape == (3, 9)
        assert abs(np.linalg.norm(r["direction"]) - 1) < 1e-4
        assert np.asarray(r["pose"]["rotation"]).shape == (3, 3) and len(r["pose"]["translation"]) == 3
        assert _finite(r)
        assert 0.0 <= r["ambient_share"] <= 1.0
    # the recording is lit by one lamp (plus a weak ambient): every frame's light has a direction to report
    assert all(r["has_direction"] for r in rows)
    assert rows[1]["t"] == pytest.approx(1 / 30, abs=1e-3)
    summ = json.loads((out / "summary.json").read_text())
    assert summ["frames"] == FRAMES and summ["frames_with_face"] == FRAMES
    assert set(summ["stage_ms"]) >= {"decode", "track", "estimate", "filter", "render", "encode"}
    assert summ["fps"] > 0 and "libx264" in summ["encoder"] and summ["model_path"]
    assert _finite(summ)
    assert len(_decode(out / "augmented.mp4")) == FRAMES


def test_light_direction_is_close_to_truth(demo_run) -> None:
    from facelight_torch.synth.recording import load_ground_truth
    from facelight_torch.light.core import angle_deg

    out, _ = demo_run
    gt = load_ground_truth()
    rows = [json.loads(x) for x in (out / "lighting.jsonl").read_text().splitlines()]
    err = [float(angle_deg(np.asarray(r["direction"]), np.asarray(gt[r["frame"]]["light_direction"]))) for r in rows]
    assert np.mean(err) < 20.0


def test_overlay_drawn_on_the_face(demo_run) -> None:
    """The object changes pixels inside the face box, nothing outside it but the light inset."""
    out, _ = demo_run
    src = _decode(DEMO_DIR / "demo.mp4", FRAMES)
    aug = _decode(out / "augmented.mp4", FRAMES)
    rows = [json.loads(x) for x in (out / "lighting.jsonl").read_text().splitlines()]
    i = FRAMES // 2
    diff = np.abs(aug[i].astype(int) - src[i].astype(int)).max(axis=2)
    # face box from the tracked pose: the head origin +- 100 mm projected with f = 640
    t = np.asarray(rows[i]["pose"]["translation"])
    u, v = 320 + 640 * t[0] / -t[2], 240 - 640 * t[1] / -t[2]
    r = 640 * 100 / -t[2]
    box = np.zeros_like(diff, bool)
    box[int(v - r):int(v + r), int(u - r):int(u + r)] = True
    inset = np.zeros_like(diff, bool)
    inset[:70, 640 - 170:] = True
    assert (diff[box] > 40).sum() > 300  # the red ball
    outside = ~box & ~inset
    assert (diff[outside] > 40).sum() < 50  # only coding noise elsewhere
    assert (diff[inset] > 40).sum() > 1000  # the inset is drawn


@pytest.mark.parametrize("kind", ["black", "noise"])
def test_frames_without_a_face(tmp_path, kind: str) -> None:
    from facelight_torch.cli import main

    rng = np.random.default_rng(0)
    frames = [np.zeros((240, 320, 3), np.uint8) if kind == "black" else
              rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for _ in range(6)]
    src = _write_video(tmp_path / f"{kind}.mp4", frames)
    assert main(["run", str(src), "--out", str(tmp_path / "out"), "--quiet"]) == 0
    rows = [json.loads(x) for x in (tmp_path / "out" / "lighting.jsonl").read_text().splitlines()]
    assert len(rows) == 6
    for r in rows:
        assert r["face"] is False and r["sh"] is None and r["direction"] is None and r["pose"] is None
        assert r["has_direction"] is False and r["ambient_share"] is None
    s = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert s["frames_with_face"] == 0 and (tmp_path / "out" / "augmented.mp4").is_file()


def test_bad_inputs_named_without_traceback(tmp_path, capsys) -> None:
    from facelight_torch.cli import main

    empty = tmp_path / "empty.mp4"
    empty.write_bytes(b"")
    text = tmp_path / "notes.mp4"
    text.write_text("this is not a video\n" * 20)
    nothing = tmp_path / "nothing"
    nothing.mkdir()
    cases = [(tmp_path / "missing.mp4", "missing.mp4"), (empty, "empty"), (text, "notes.mp4"),
             (nothing, "no images")]
    for path, needle in cases:
        assert main(["run", str(path), "--out", str(tmp_path / "o"), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err, err
    assert main(["run", "--camera", "9", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "camera 9" in err and "Traceback" not in err


def test_bad_model_leaves_no_output_folder(tmp_path, capsys) -> None:
    """A corrupt model file is named in one error line, and the run makes no (empty) output folder."""
    from facelight_torch.cli import main

    for name, data in (("bad.onnx", b"junk"), ("bad.npz", b"PK\x03\x04 not a zip")):
        bad = tmp_path / name
        bad.write_bytes(data)
        out = tmp_path / f"out-{name}"
        assert main(["run", str(DEMO_DIR / "demo.mp4"), "--out", str(out), "--model", str(bad), "--max-frames", "2",
                     "--quiet"]) == 2
        err = capsys.readouterr().err
        assert name in err and "Traceback" not in err, err
        assert not out.exists()


@pytest.mark.parametrize("where", ["tracker", "source"])
def test_failed_run_keeps_earlier_outputs(tmp_path, capsys, monkeypatch, where) -> None:
    """A run that fails mid-way leaves the earlier summary.json alone and no temp files: the tracker raises on the
    third frame (sequential loop), or reading the third image raises (the pipelined loop: on its decode + track
    thread, passed on in stream order)."""
    import cv2

    from facelight_torch.cli import main
    from facelight_torch.errors import InputError
    from facelight_torch.face import tracking

    out = tmp_path / "out"
    out.mkdir()
    (out / "summary.json").write_text('{"earlier": true}\n')
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(_decode(DEMO_DIR / "demo.mp4", 3)):
        cv2.imwrite(str(folder / f"{i:03d}.png"), f)
    calls = []
    if where == "tracker":
        update = tracking.HeadTracker.update

        def failing(self, frame):
            calls.append(1)
            if len(calls) == 3:
                raise InputError("frame 002.png: simulated failure")
            return update(self, frame)

        monkeypatch.setattr(tracking.HeadTracker, "update", failing)
        args = ["--no-pipeline"]
    else:
        imread = cv2.imread

        def failing_read(path, *a):
            calls.append(1)
            if path.endswith("002.png"):
                raise InputError("frame 002.png: simulated failure")
            return imread(path, *a)

        monkeypatch.setattr(cv2, "imread", failing_read)
        args = []
    assert main(["run", str(folder), "--out", str(out), "--quiet", *args]) == 2
    assert len(calls) == 3
    err = capsys.readouterr().err
    assert "002.png" in err and "Traceback" not in err
    assert json.loads((out / "summary.json").read_text()) == {"earlier": True}
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]
    monkeypatch.undo()
    assert main(["run", str(folder), "--out", str(out), "--quiet", "--no-video"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == 3 and s["encoder"] is None and not (out / "augmented.mp4").exists()


def test_folder_skips_corrupt_and_other_size_images(tmp_path, capsys) -> None:
    """One corrupt image and one image of another size in a folder: each is skipped with a warning naming it and
    counted in summary.json; the other frames are all processed (the documented rule: skip, do not resize)."""
    import cv2

    from facelight_torch.cli import main

    folder = tmp_path / "frames"
    folder.mkdir()
    src = _decode(DEMO_DIR / "demo.mp4", 6)
    for i, f in enumerate(src):
        cv2.imwrite(str(folder / f"{i:03d}.png"), f)
    (folder / "002.png").write_bytes(b"\x89PNG broken")
    h, w = src[0].shape[:2]
    cv2.imwrite(str(folder / "004.png"), cv2.resize(src[4], (w // 2, h // 2)))
    out = tmp_path / "out"
    assert main(["run", str(folder), "--out", str(out), "--quiet", "--no-video"]) == 0
    err = capsys.readouterr().err
    assert "002.png" in err and "004.png" in err and "Traceback" not in err
    s = json.loads((out / "summary.json").read_text())
    assert s["frames"] == 4 and s["frames_skipped"] == 2
    assert [Path(k["frame"]).name for k in s["skipped"]] == ["002.png", "004.png"]
    assert (s["width"], s["height"]) == (w, h)
    recs = [json.loads(x) for x in (out / "lighting.jsonl").read_text().splitlines()]
    assert len(recs) == 4 and sum(r["face"] for r in recs) == 4


def test_folder_with_a_corrupt_first_image(tmp_path, capsys) -> None:
    """A corrupt first image is skipped too: the first readable one sets the size."""
    import cv2

    from facelight_torch.apps.video import run_video

    folder = tmp_path / "frames"
    folder.mkdir()
    for i, f in enumerate(_decode(DEMO_DIR / "demo.mp4", 3)):
        cv2.imwrite(str(folder / f"{i + 1:03d}.png"), f)
    (folder / "000.png").write_bytes(b"")
    s = run_video(folder, tmp_path / "out", video=False, progress=False)
    assert s["frames"] == 3 and s["frames_skipped"] == 1
    assert "000.png" in capsys.readouterr().err


def test_truncated_video_keeps_decoded_frames(tmp_path, capsys) -> None:
    """A video cut short keeps the frames decoded before the cut and says so."""
    from facelight_torch.apps.video import run_video

    import av

    full = tmp_path / "full.mp4"
    frames = _decode(DEMO_DIR / "demo.mp4", 30)
    with av.open(str(full), "w", format="mp4", options={"movflags": "faststart"}) as c:  # index first
        st = c.add_stream("mpeg4", rate=30)
        st.width, st.height, st.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        for f in frames:
            for pkt in st.encode(av.VideoFrame.from_ndarray(f, format="bgr24")):
                c.mux(pkt)
        for pkt in st.encode():
            c.mux(pkt)
    data = full.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    try:
        s = run_video(cut, tmp_path / "out", video=False, progress=False)
    except Exception as e:  # the container index may sit at the end of the file: then nothing is decodable
        pytest.skip(f"this truncated file is not decodable at all ({e})")
    err = capsys.readouterr().err
    assert 0 < s["frames"] < 30
    assert s["input_notes"] and str(s["frames"]) in s["input_notes"][0] and "warning" in err


def test_gamma_lut() -> None:
    from facelight_torch.apps.video import gamma_lut

    assert gamma_lut(1.0, 1.0) is None
    lut = gamma_lut(2.2, 1.0)
    # display value 128 of a gamma-2.2 camera is linear 0.2195 (worked by hand): level 56 for a linear model
    assert lut[0] == 0 and lut[255] == 255 and lut[128] == 56 and lut[64] == 12 and lut[200] == 149
    assert (np.diff(lut.astype(int)) >= 0).all()  # monotone
    back = gamma_lut(1.0, 2.2)  # and back: within one level of the identity above the dark end
    assert np.abs(back[lut[40:]].astype(int) - np.arange(40, 256)).max() <= 2


def test_pipelined_loop_matches_sequential(tmp_path) -> None:
    """Decode (its own thread) + track ahead of the rest on a second thread (the default) give the same outputs, bit for bit, as
    the sequential loop (--no-pipeline, the reference); so does drawing frame n (compositor slot n % 2) before
    frame n - 1 is read back and resolving frame n's MSAA drawing only when frame n + 1 is drawn, which the
    pipelined loop does."""
    import av

    from facelight_torch.apps.video import run_video
    from facelight_torch.errors import InputError

    runs = {}
    for pipe in (True, False):
        d = tmp_path / f"pipe-{pipe}"
        s = run_video(DEMO_DIR / "demo.mp4", d, max_frames=12, gamma=2.2, progress=False, pipeline=pipe)
        with av.open(str(d / "augmented.mp4")) as c:
            frames = [f.to_ndarray(format="bgr24") for f in c.decode(video=0)]
        runs[pipe] = ((d / "lighting.jsonl").read_text(), frames, s, (d / "augmented.mp4").read_bytes())
    assert runs[True][0] == runs[False][0]
    assert len(runs[True][1]) == len(runs[False][1]) == 12
    assert all(np.array_equal(a, b) for a, b in zip(runs[True][1], runs[False][1]))
    assert runs[True][3] == runs[False][3]  # the encoded file too
    p = runs[True][2]["pipeline"]
    assert p["enabled"] and p["front"] == "thread" and 0.0 <= p["overlap_fraction"] <= 1.0
    q = runs[False][2]["pipeline"]
    assert not q["enabled"] and q["overlap_fraction"] == 0.0 and runs[True][2]["peak_rss_mb"] > 0
    s = runs[True][2]
    assert s["thread_cpu_ms"]["facelight-track"] > 0 and s["thread_cpu_ms"]["main"] > 0
    assert s["thread_cpu_ms"]["facelight-dec"] > 0  # decoding on its own thread
    assert set(s["stage_cpu_ms"]) == set(s["stage_ms"]) and s["cpu_ms_per_frame"] > 0
    if Path("/proc/thread-self/schedstat").is_file():  # Linux: the front thread's run-queue wait is reported
        assert "facelight-track" in s["thread_runqueue_ms"]
        assert all(v >= 0 for v in s["thread_runqueue_ms"].values())
    with pytest.raises(InputError, match="pipeline must be True or False"):
        run_video(DEMO_DIR / "demo.mp4", tmp_path / "bad", max_frames=1, progress=False, pipeline="process")


def test_onnx_inference_imports_neither_torch_nor_kornia(tmp_path) -> None:
    """`facelight demo` / `run` with the ONNX model, in a fresh interpreter: torch and kornia never imported;
    once the disk cache holds the geometry, neither matplotlib, pyrender, trimesh nor scipy."""
    import os
    import subprocess
    import sys

    from facelight_torch.paths import MODELS_DIR

    onnx_model = MODELS_DIR / "default.onnx"
    if not onnx_model.is_file():
        pytest.skip(f"{onnx_model} is not there")
    code = ("import sys\n"
            "from facelight_torch.apps.demo import run_demo\n"
            f"run_demo({str(tmp_path / 'demo')!r}, model={str(onnx_model)!r}, max_frames=3, progress=False)\n"
            "bad = sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'kornia'})\n"
            "print('IMPORTED', bad)\n")
    env = dict(os.environ, PYOPENGL_PLATFORM=os.environ.get("PYOPENGL_PLATFORM", "egl"), GLOG_minloglevel="2",
               FACELIGHT_CACHE=str(tmp_path / "cache"))
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "IMPORTED []" in r.stdout, r.stdout
    # with the geometry cache filled by that run: none of the heavy libraries the loop does not need either, nor
    # the modules the loop was made lean of (issue 12, resident memory): PyOpenGL's whole API (render/gl.py),
    # tqdm with the progress bar off (its package __init__ runs importlib.metadata), the other MediaPipe solutions' code, YAML, the numpy estimator
    unused = ("OpenGL.GL", "tqdm.cli", "importlib.metadata", "multiprocessing", "urllib.request", "attr", "yaml",
              "mediapipe.python.solutions.pose", "facelight_torch.light.model", "facelight_torch.light.estimator")
    lean = code.replace("{'torch', 'kornia'}", "{'torch', 'kornia', 'matplotlib', 'pyrender', 'trimesh', 'scipy'}")
    lean += f"print('UNUSED', sorted(set(sys.modules) & set({unused!r})))\n"
    r = subprocess.run([sys.executable, "-c", lean], capture_output=True, text=True, env=env, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "IMPORTED []" in r.stdout, r.stdout
    assert "UNUSED []" in r.stdout, r.stdout


def test_light_path_filters_the_degree_two_part_as_the_full_light() -> None:
    """LightPath turns and filters only the degree-2 part of a degree-4 estimate: the same filtered light and
    head-frame light as turning the whole (3, 25) estimate with the closed form (sh_rotation_np) and filtering
    all 25 coefficients (the filter works per coefficient; its scale and speed read bands 0 and 1), over a
    sequence with turning poses, an unusable frame and a frame without a face."""
    from types import SimpleNamespace

    from facelight_torch.apps.video import LightPath
    from facelight_torch.camera import rotation_from_euler
    from facelight_torch.light.core import Estimate
    from facelight_torch.light.sh_numpy import sh_rotation_np
    from facelight_torch.light.temporal import LightFilter

    rng = np.random.default_rng(3)
    model = SimpleNamespace(degree=4)
    lp, ref = LightPath(model), LightFilter()
    for i in range(40):
        t = i / 30.0
        R = rotation_from_euler(*(rng.uniform(-30, 30, 3)))
        sh = rng.standard_normal((3, 25)) * 0.1
        sh[:, 0] += 1.0
        sh[:, 3] += 0.8 + 0.1 * i / 40
        est = Estimate(sh, np.array([1.0, 0.0, 0.0]), 1.0, 1.0, 0.7, i != 17)
        face = i != 25  # the loop has no estimate for a frame without a face
        usable, sh_cam, sh_f, sh_head = lp.filter(est if face else None, R if face else None, t)
        D = sh_rotation_np(R, 4)
        want = ref.update(sh @ D if usable else None, 0.7 if usable else 0.0, t)
        assert usable == (i not in (17, 25))
        assert np.allclose(sh_f, want[:, :9], rtol=0, atol=1e-12)
        if face:
            assert np.allclose(sh_head, want[:, :9] @ D[:9, :9].T, rtol=0, atol=1e-12)
        else:
            assert sh_head is None


@pytest.mark.parametrize("kind", ["onnx", "npz", "two-pass"])
def test_light_path_reencodes_what_the_estimator_reads(kind) -> None:
    """With a gamma table LightPath re-encodes only the pixels the estimator can read, into a buffer whose other
    pixels are stale (here: random): the estimates equal, bit for bit, those of the model on the whole frame
    re-encoded with cv2.LUT, over turning demo frames (with the previous frame's landmark pull removed, and with
    the model's own two-pass pull, which keeps the wider face box)."""
    import cv2

    from facelight_torch.apps.video import LightPath, gamma_lut, model_gamma, resolve_model
    from facelight_torch.face.tracking import HeadTracker
    from facelight_torch.paths import MODELS_DIR

    model, _, _ = resolve_model(MODELS_DIR / ("default.npz" if kind == "npz" else "default.onnx"))
    lut = gamma_lut(2.2, model_gamma(model))
    pull = model.pull if getattr(model, "use_pull", False) else None
    m = model if kind == "two-pass" else (model.one_pass() if pull is not None else model)
    lp = LightPath(m, pull, "two-pass" if kind == "two-pass" else "previous", lut=lut)
    lp._lut_frame = np.random.default_rng(0).integers(0, 256, (480, 640, 3), np.uint8)  # stale elsewhere
    import av

    with av.open(str(DEMO_DIR / "demo.mp4")) as c, HeadTracker(focal=640.0) as tr:
        for i, f in zip(range(60), c.decode(video=0)):
            if i % 6:
                continue
            frame = f.to_ndarray(format="bgr24")
            res = tr.update(frame)
            lm = res.landmarks
            if pull is not None and lp.prev_dir is not None and kind != "two-pass":
                lm = pull.remove(lm, res.rotation.T @ lp.prev_dir)
            want = m.estimate_image(cv2.LUT(frame, lut), lm)
            got = lp.estimate(frame, res.landmarks, res.rotation, i / 30.0)
            assert got.usable and want.usable
            np.testing.assert_array_equal(got.sh, want.sh)
            np.testing.assert_array_equal(got.direction, want.direction)
            assert got.confidence == want.confidence
            lp.prev_dir = want.direction @ res.rotation.T  # the next frame's pull (camera frame)


def test_video_writer_bytes_equal_plain_pyav(tmp_path) -> None:
    """The writer (I420 by OpenCV, one reused PyAV frame) writes the same file, byte for byte, as PyAV encoding
    a new frame per picture from the same I420 planes with the same libx264 options."""
    import io

    import av
    import cv2

    from facelight_torch.apps.video import VideoWriter

    frames = _decode(DEMO_DIR / "demo.mp4", 20)
    with VideoWriter(tmp_path / "w.mp4", 640, 480, 30, threaded=True) as w:
        for f in frames:
            w.write(f.copy())
    buf = io.BytesIO()
    with av.open(buf, mode="w", format="mp4") as o:
        s = o.add_stream("libx264", rate=30)
        s.width, s.height, s.pix_fmt = 640, 480, "yuv420p"
        s.options = {"crf": "23", "preset": "ultrafast"}
        s.codec_context.thread_count = 1
        for f in frames:
            for p in s.encode(av.VideoFrame.from_ndarray(cv2.cvtColor(f, cv2.COLOR_BGR2YUV_I420), format="yuv420p")):
                o.mux(p)
        for p in s.encode():
            o.mux(p)
    assert (tmp_path / "w.mp4").read_bytes() == buf.getvalue()


def _video_with_bad_packets(path: Path, frames: list[np.ndarray], bad: tuple[int, ...]) -> Path:
    """An mpeg4 .mp4 of ``frames`` whose packets ``bad`` (stream order) carry random bytes instead of their data:
    the decoder refuses those, the container stays valid."""
    import av

    rng = np.random.default_rng(0)
    with av.open(str(path), "w", format="mp4") as c:
        st = c.add_stream("mpeg4", rate=30)
        st.width, st.height, st.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        st.codec_context.gop_size = 5
        packets = [p for f in frames for p in st.encode(av.VideoFrame.from_ndarray(f, format="bgr24"))]
        packets += list(st.encode())
        for k, p in enumerate(packets):
            if k in bad:
                q = av.Packet(bytes(rng.integers(0, 256, p.size, dtype=np.uint8)))
                q.pts, q.dts, q.time_base, q.stream = p.pts, p.dts, p.time_base, st
                p = q
            c.mux(p)
    return path


def test_video_with_a_bad_packet_skips_and_counts_it(tmp_path, capsys) -> None:
    """A packet in the middle of a video that the decoder refuses is one bad frame: skipped, warned about (the
    file named), counted in summary.json and in the printed summary; the frames after it are still processed
    (before, the stream ended there). Independent reference: the frame count PyAV decodes from the intact file."""
    from facelight_torch.cli import main

    frames = _decode(DEMO_DIR / "demo.mp4", 20)
    clip = _video_with_bad_packets(tmp_path / "clip.mp4", frames, bad=(12,))
    out = tmp_path / "out"
    assert main(["run", str(clip), "--out", str(out), "--quiet", "--no-video"]) == 0
    cap = capsys.readouterr()
    assert "clip.mp4 packet 12" in cap.err and "Traceback" not in cap.err
    s = json.loads((out / "summary.json").read_text())
    assert s["frames_skipped"] == 1 and "clip.mp4 packet 12" in s["skipped"][0]["frame"]
    assert s["frames"] >= 15  # 19 of 20 decode; FFmpeg may drop a frame or two that referenced the bad one
    assert "1 input frame skipped" in cap.out
    recs = (out / "lighting.jsonl").read_text().splitlines()
    assert len(recs) == s["frames"]


def test_bad_input_leaves_no_output_folder(tmp_path, capsys) -> None:
    """`facelight run missing.mp4 --out DIR` fails without creating DIR (a typo should not leave folders behind)."""
    from facelight_torch.cli import main

    out = tmp_path / "results"
    assert main(["run", str(tmp_path / "missing.mp4"), "--out", str(out), "--quiet"]) == 2
    assert "missing.mp4" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("fps", ["0", "-1", "nan"])
def test_folder_fps_must_be_positive(tmp_path, capsys, fps) -> None:
    """`--fps` of an image folder: 0 was a ZeroDivisionError traceback, -1 gave negative frame times; both are a
    one-line error naming the value, exit 2, and no output folder."""
    import cv2

    from facelight_torch.cli import main

    folder = tmp_path / "frames"
    folder.mkdir()
    cv2.imwrite(str(folder / "000.png"), np.full((64, 64, 3), 90, np.uint8))
    assert main(["run", str(folder), "--out", str(tmp_path / "out"), "--fps", fps, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"--fps must be a positive number, got {float(fps)}" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_missing_camera_is_one_line(tmp_path, capfd) -> None:
    """`facelight run --camera 9` with no such device: exactly our one error line on stderr (fd level: OpenCV's
    C++ logger printed a WARN and an ERROR line of its own before it), exit 2, no output folder."""
    from facelight_torch.cli import main

    assert main(["run", "--camera", "9", "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capfd.readouterr().err
    assert err.splitlines() == ["facelight run: error: camera 9 cannot be opened (no such device, or it is busy)"]
    assert not (tmp_path / "o").exists()


def test_camera_dropped_frame_is_skipped_and_counted(tmp_path, monkeypatch, capsys) -> None:
    """A camera read that gives no frame in the middle of a stream is one dropped frame: skipped, warned about,
    counted, and the frames after it are processed (the stream used to end there). A fake cv2.VideoCapture plays
    6 demo frames with a failed read after the third; the camera's own end (failed reads in a row) ends the run
    with a note. Reference: the 6 frames handed out."""
    import cv2

    from facelight_torch.apps import video

    frames = _decode(DEMO_DIR / "demo.mp4", 6)
    script = frames[:3] + [None] + frames[3:]

    class FakeCapture:
        def __init__(self, index):
            self.i = 0

        def isOpened(self):
            return True

        def read(self):
            f = script[self.i] if self.i < len(script) else None
            self.i += 1
            return (f is not None), (None if f is None else f.copy())

        def get(self, prop):
            return 30.0

        def release(self):
            pass

    monkeypatch.setattr(cv2, "VideoCapture", FakeCapture)
    monkeypatch.setattr(video, "CAMERA_MAX_FAILS", 3)
    s = video.run_video(None, tmp_path / "out", camera=0, video=False, progress=False)
    err = capsys.readouterr().err
    assert s["frames"] == 6 and s["frames_skipped"] == 1 and s["skipped"][0]["frame"].startswith("camera 0 frame")
    assert "skipped camera 0" in err and s["input_notes"] and "stopped delivering" in s["input_notes"][0]
    assert len((tmp_path / "out" / "lighting.jsonl").read_text().splitlines()) == 6
