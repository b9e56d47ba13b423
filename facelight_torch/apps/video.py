"""``facelight run``: the video loop. Track the face, estimate the light, filter it, light a virtual object with it.

Per frame: decode -> track (:class:`~facelight_torch.face.tracking.HeadTracker`) -> estimate
(``model.estimate_image(frame, landmarks)``) -> temporal filter (:class:`~facelight_torch.light.temporal.LightFilter`)
-> composite the object lit by the filtered light (:class:`~facelight_torch.render.compositor.Compositor`) and the
light inset (lat-long map + lit sphere) -> encode.

Inputs: a video file (anything PyAV/FFmpeg decodes), a folder of images (``.png .jpg .jpeg .bmp .pgm .ppm .tif
.tiff``, sorted by name) or a camera (``--camera N``, OpenCV). Missing, empty, non-video inputs, unreadable
folders, folders where no image can be read and cameras that cannot be opened raise :class:`InputError` naming
them (exit 2). In a stream one bad frame is not fatal: an image that cannot be read and **a frame whose size
differs from the first frame's are skipped** (not resized: a resized frame would distort the face and its pose),
each with a warning on stderr naming it, and counted in ``summary.json`` (``frames_skipped``, ``skipped``); so is a
video packet the decoder refuses (the frames after it are decoded as FFmpeg can) and a camera read that gives no
frame (``CAMERA_MAX_FAILS`` in a row end the stream, with a note). A video that ends early (a truncated file, or a
container error after some frames) keeps the frames decoded before the cut and says so (a warning, and
``input_notes`` in ``summary.json``).

Outputs in ``--out DIR`` (written under temporary names and renamed only when the run completes, so a failed or
interrupted run leaves earlier outputs untouched):

* ``augmented.mp4``: the frames with the object and the inset; H.264 (PyAV ``libx264``, yuv420p, plays in
  browsers); if that encoder is missing PyAV ``mpeg4``, then OpenCV ``mp4v`` (``summary.json`` says which).
  Not written with ``--no-video``.
* ``lighting.jsonl``: one JSON object per frame: ``frame`` (from 0), ``t`` (s), ``face`` (bool), ``usable``
  (this frame's estimate was usable), ``held`` (the light shown is the filter's held state, not updated by this
  frame), ``sh`` 3 x 9 (the **filtered** light, degree-2 part, rows R, G, B, camera frame x right / y up / z
  toward the camera, linear image units), ``direction`` (3,) unit (dominant direction of the filtered
  luminance, camera frame), ``intensity`` (its directional strength, :func:`facelight_torch.light.sh.sh_intensity`),
  ``sh_head`` 3 x 9 and ``direction_head`` (the same filtered light in the head frame of
  :mod:`facelight_torch.face.head_frame`: ``rotate_sh(sh, R^T)``), ``confidence`` (this frame's raw estimate,
  0..1), ``raw_direction`` (this frame's unfiltered estimate, camera frame, null when unusable),
  ``ambient_share`` and ``has_direction`` (this frame's raw estimate: the share of its light that is ambient,
  :func:`facelight_torch.light.core.ambient_share`, and whether that leaves a dominant direction worth reporting,
  ``ambient_share < DIRECTIONLESS_SHARE``; null / false when unusable), ``model`` (the light model this frame's
  estimate used: ``single``, or with an ``auto`` model its broad light once the broad rule has chosen it for
  ``broad_hold_s``, crossfaded over ``broad_fade_s`` (``single+lobes`` while fading),
  :class:`~facelight_torch.light.temporal.BroadGate`), ``pose``
  ``{"rotation": 3x3 head -> camera, "translation": [mm]}``.
  Frames: the estimator returns the light in the head frame (T is defined there); the loop turns it into the
  camera frame with the tracked pose (``E_camera = rotate_sh(E_head, R)``), filters it there (a lamp that stays
  put stays put while the head turns) and gives the compositor the filtered light back in the head frame.
  **Policy for frames without a face** (none found, black or noise frames): ``face: false``, ``usable: false``,
  and ``sh``, ``direction``, ``intensity``, ``confidence``, ``pose`` are ``null`` (the filter keeps its state for
  up to ``reset_after_s``, so a face found again resumes smoothly, but nothing is reported for the face-less
  frame). A face whose estimate is unusable (too dark...) reports the held filtered light with ``held: true``
  (or nulls if there was none yet).
* ``summary.json``: ``frames``, ``frames_with_face``, ``frames_with_light``, ``frames_skipped`` (with ``skipped``:
  name and reason of each, the first 100), ``input_notes``, ``fps`` (end to end: frames / loop
  wall time, after start-up), ``stage_ms`` (mean wall ms per frame of each stage on the thread that runs it:
  decode, track, estimate, filter, render, encode = handing the frame to the encoder thread + the final flush,
  other = JSON lines), ``stage_cpu_ms`` (the same stages' thread CPU time per frame, ``time.thread_time_ns``: what
  decides the fps on an idle machine; wall time above CPU time is waiting: for the GIL, for llvmpipe's threads, or
  for a core on a loaded machine), ``cpu_ms_per_frame`` (CPU time of every thread of the loop per frame: 2 cores
  give at most ``2000 / cpu_ms_per_frame`` fps), ``thread_cpu_ms`` (that CPU time by thread name per frame: main,
  facelight-dec (the pipelined loop's decode thread: reading frames, bgr24 conversion), facelight-track (track;
  with ``--no-pipeline`` the loop runs it on the main thread), mediapipe, facelight-enc (the encoder thread: the
  light inset, colour conversion and libx264), llvmpipe, ``av:h264:df`` (FFmpeg's decoder threads); Linux
  ``/proc``), ``thread_runqueue_ms`` (per thread name and
  frame, the time it was runnable but waited for a core, Linux ``schedstat``: a thread's wall time minus its CPU
  and this is the time it slept, e.g. on the GIL or another thread's result), ``encode_thread_ms`` (the encoder thread's own
  mean time per frame, overlapping the next frames), ``stage_ms_median``, ``startup_s``, ``peak_rss_mb`` (this
  process's peak resident memory),
  ``pipeline`` (``enabled``, ``front`` ("thread" or null), ``queue_size``, the per-frame busy ms of the
  front (the tracker thread: waiting for the decoded frame + track) and of the back (estimate .. JSON),
  ``wait_ms_per_frame`` the back spent waiting for the
  front, ``overlap_ms_per_frame`` = front + back - wall, ``overlap_fraction`` = that over the shorter side: 0
  sequential, 1 fully hidden), ``shadow`` (bool),
  ``shadow_ms`` / ``shadow_ms_median`` (the object's shadow on the face, part of ``render``;
  :mod:`facelight_torch.render.shadow`), ``render_parts_ms`` (median ms of the render stage's parts: shade,
  gl = draw + read back, shadow, composite), ``model``,
  ``model_path``, ``encoder``, ``input``, ``object``, ``width``, ``height``, ``focal_px``, ``gamma``,
  ``no_face_policy``.

Pipelining (the default; ``--no-pipeline`` runs the stages one after another and is the reference): decoding
runs on a thread of its own (``facelight-dec``, :data:`DECODE_AHEAD` frames ahead) and tracking on another
(``facelight-track``, at most ``queue_size`` (2) frames ahead), while the main thread estimates, filters,
renders and hands this one to the encoder thread (the GL context stays on the main thread; a tracker process
with its own GIL, the former ``--front process``, cost 0.1-1.5 ms more CPU per frame than the thread in
interleaved demo runs and a second ~116 MB process, and was removed: reports/history.md, issue 12). Per frame the GL work
(the object and the shadow layer) is queued and flushed first, the JSON line is made while llvmpipe's threads
rasterise, then both layers are read back and composited; the encoder's thread draws the light inset into the
frame just before it encodes it. Frames stay in order and the outputs are the
same bit for bit as the sequential loop (tested). With an ONNX model the loop imports neither torch
nor kornia (tested in a fresh interpreter).

No NaN or infinity is written (JSON with ``allow_nan=False``; a non-finite light is treated as no light).

Camera response: the estimator works on linear intensities. ``--gamma G`` says the input is
``display = linear ** (1 / G)`` (webcams ~2.2); frames are then re-encoded to the model's own gamma with a
256-entry lookup table before estimation (works for ``.npz`` and ``.onnx`` models alike), and the objects'
shading is encoded with ``1 / G``. The command's default is 2.2 (webcams and ordinary video files are
sRGB-like; the bundled models were fitted on linear Yale B photographs, and without the conversion the demo's
error doubles: 18.6 vs 7.9 deg); ``run_video(gamma=None)`` uses the model's own gamma.

Example:
    $ facelight run clip.mp4 --out runs/clip --object glasses
    >>> summary = run_video(demo_video, tmp / "clip", object_name="nose", max_frames=3, progress=False)
"""
from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from facelight_torch.errors import FacelightError, InputError, ModelFileError
from facelight_torch.light.core import model_gamma  # noqa: F401 - re-exported (evaluate_poses, export.runtime)
from facelight_torch.paths import DATA_DIR, MODELS_DIR

__all__ = ["IMAGE_SUFFIXES", "FrameSource", "open_source", "VideoWriter", "resolve_model", "gamma_lut",
           "run_video", "progress_bar", "configure_parser", "main"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm", ".tif", ".tiff")
# frames the pipelined loop's decode thread runs ahead of the tracker: 3 cost 2-3 MB of peak RSS on the studio clip
# (the target is 300) for no fps (lead, interleaved on the idle machine: nose 112-125 fps with 3, 122-134 with 1)
DECODE_AHEAD = 1
# frames waiting for the pipelined loop's encoder thread (each holds its decoded picture): 2, not the writer's 4
ENCODE_QUEUE = 2
# the decoder's own threads: 1 (FFmpeg's AUTO took 3 frame threads here: the same frames and CPU, 1.7 MB more)
DECODER_THREADS = 1
# reads in a row without a frame that end a camera stream (fewer are dropped frames: skipped and counted)
CAMERA_MAX_FAILS = 30
STAGES = ("decode", "track", "estimate", "filter", "render", "encode", "other")
NO_FACE_POLICY = "face false -> light fields null; unusable estimate with a face -> held filtered light (held: true)"


# ---------------------------------------------------------------------------------------------------------------
# sources


@dataclass
class FrameSource:
    """Frames of a video file, an image folder or a camera.

    Attributes:
        name: what was opened (path or "camera N"), for messages.
        kind: "video", "folder" or "camera".
        fps: nominal frame rate.
        count: number of frames if known (None for cameras / unknown).
        frames: iterator of (t seconds, BGR uint8 (H, W, 3)).
        skipped: (name, reason) of every input frame left out (unreadable image, another size), filled while
            ``frames`` is consumed; each is also warned about on stderr.
        notes: what else the source had to say (e.g. a video that ended before its stated frame count).
    """

    name: str
    kind: str
    fps: float
    count: int | None
    frames: Iterator[tuple[float, np.ndarray]]
    _close: Any = field(default=None, repr=False)
    skipped: list = field(default_factory=list)
    notes: list = field(default_factory=list)

    def skip(self, name: str, reason: str) -> None:
        """Record (and warn about) one input frame left out."""
        self.skipped.append((name, reason))
        print(f"facelight run: warning: skipped {name}: {reason}", file=sys.stderr)

    def note(self, text: str) -> None:
        self.notes.append(text)
        print(f"facelight run: warning: {text}", file=sys.stderr)

    def close(self) -> None:
        if self._close is not None:
            with contextlib.suppress(Exception):
                self._close()
            self._close = None


def _open_video(path: Path) -> FrameSource:
    import av

    if not path.exists():
        raise InputError(f"{path}: no such file")
    if not path.is_file():
        raise InputError(f"{path}: not a file")
    try:
        size = path.stat().st_size
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from None
    if size == 0:
        raise InputError(f"{path}: empty file")
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError, UnicodeDecodeError, ValueError) as e:
        raise InputError(f"{path}: not a readable video file ({type(e).__name__}: {str(e)[:120]})") from None
    if not container.streams.video:
        container.close()
        raise InputError(f"{path}: no video stream (not a video file)")
    stream = container.streams.video[0]
    stream.codec_context.thread_count = DECODER_THREADS  # the pipelined loop decodes on a thread of its own
    fps = float(stream.average_rate) if stream.average_rate else 30.0
    count = int(stream.frames) if stream.frames else None
    tb = float(stream.time_base) if stream.time_base else None

    def gen() -> Iterator[tuple[float, np.ndarray]]:
        # packet by packet (what container.decode does), so that one packet the decoder refuses is skipped and
        # counted (src.skip) instead of ending the stream; an error of the container itself (demuxing) ends it
        i = 0
        bad = 0
        k = -1  # index of the packet in the stream
        t_first = None
        packets = container.demux(stream)
        while True:
            try:
                packet = next(packets)
            except StopIteration:
                break
            except av.error.FFmpegError as e:
                if i == 0:
                    raise InputError(f"{path}: cannot decode the video ({str(e)[:120]})") from None
                src.note(f"{path}: decoding stopped after {i} frames ({str(e)[:120]}); the frames before are kept")
                return
            k += 1
            try:
                decoded = packet.decode()
            except av.error.FFmpegError as e:
                bad += 1
                at = f" (t={float(packet.pts * tb):.3f} s)" if packet.pts is not None and tb else ""
                src.skip(f"{path} packet {k}{at}", f"cannot decode it ({str(e)[:120]})")
                continue
            for frame in decoded:
                t = i / fps
                if frame.pts is not None and tb:
                    pts = frame.pts * tb
                    t_first = pts if t_first is None else t_first
                    t = pts - t_first
                yield float(t), frame.to_ndarray(format="bgr24")
                i += 1
        if i == 0:
            if bad:
                raise InputError(f"{path}: cannot decode the video (none of its {bad} packets decodes)")
            raise InputError(f"{path}: the video has no frames")
        if count and i + bad < count:
            src.note(f"{path}: the video ended after {i} of its {count} frames (truncated file?); "
                     f"the {i} decoded frames are kept")

    src = FrameSource(str(path), "video", fps, count, gen(), container.close)
    return src


def _open_folder(path: Path, fps: float) -> FrameSource:
    import cv2

    try:
        names = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    except OSError as e:
        raise InputError(f"{path}: cannot read the folder ({e.strerror or e})") from None
    if not names:
        raise InputError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")

    def gen() -> Iterator[tuple[float, np.ndarray]]:
        shape = None
        n = 0
        for i, p in enumerate(names):
            try:
                img = cv2.imread(str(p), cv2.IMREAD_COLOR)
            except cv2.error:
                img = None
            if img is None:
                src.skip(str(p), "cannot read the image (corrupt or not an image)")
                continue
            if shape is None:
                shape = img.shape
            elif img.shape != shape:
                src.skip(str(p), f"image is {img.shape[1]}x{img.shape[0]}, the first one {shape[1]}x{shape[0]} "
                                 "(frames of another size are skipped)")
                continue
            n += 1
            yield i / fps, img
        if n == 0:
            raise InputError(f"{path}: none of the {len(names)} images can be read")

    src = FrameSource(str(path), "folder", fps, len(names), gen())
    return src


def _open_camera(index: int) -> FrameSource:
    import cv2

    level = cv2.getLogLevel()
    cv2.setLogLevel(0)  # silent while opening: a missing camera is our one-line error, not OpenCV's WARN / ERROR lines
    try:
        cap = cv2.VideoCapture(int(index))
    finally:
        cv2.setLogLevel(level)
    if not cap.isOpened():
        cap.release()
        raise InputError(f"camera {index} cannot be opened (no such device, or it is busy)")
    ok, first = cap.read()
    if not ok or first is None:
        cap.release()
        raise InputError(f"camera {index} opened but delivers no frames")
    fps = float(cap.get(cv2.CAP_PROP_FPS)) or 30.0

    def gen() -> Iterator[tuple[float, np.ndarray]]:
        t0 = time.perf_counter()
        yield 0.0, first
        failed: list[float] = []  # times of the reads that gave no frame since the last frame
        while True:
            ok, img = cap.read()
            t = time.perf_counter() - t0
            if not ok or img is None:  # one dropped frame is skipped; CAMERA_MAX_FAILS in a row end the stream
                failed.append(t)
                if len(failed) >= CAMERA_MAX_FAILS:
                    src.note(f"camera {index} stopped delivering frames ({len(failed)} reads in a row failed)")
                    return
                continue
            for tf in failed:
                src.skip(f"camera {index} frame at t={tf:.3f} s", "the camera delivered no frame")
            failed.clear()
            yield t, img

    src = FrameSource(f"camera {index}", "camera", fps if math.isfinite(fps) and fps > 0 else 30.0, None, gen(),
                      cap.release)
    return src


def open_source(input_path: str | os.PathLike | None, camera: int | None = None, fps: float = 30.0) -> FrameSource:
    """Open a video file, an image folder, or (``camera`` not None) a camera.

    Example:
        >>> src = open_source(demo_video); t, frame = next(src.frames)
    """
    if camera is not None:
        if input_path is not None:
            raise InputError(f"give either INPUT ({input_path}) or --camera {camera}, not both")
        if int(camera) < 0:
            raise InputError(f"camera index must be >= 0, got {camera}")
        return _open_camera(int(camera))
    if input_path is None:
        raise InputError("no input: give a video file, an image folder or --camera N")
    p = Path(input_path)
    if p.is_dir():
        try:
            fps_ok = math.isfinite(float(fps)) and float(fps) > 0
        except (TypeError, ValueError):
            fps_ok = False
        if not fps_ok:
            raise InputError(f"--fps must be a positive number, got {fps}")
        return _open_folder(p, fps)
    return _open_video(p)


# ---------------------------------------------------------------------------------------------------------------
# writer


class VideoWriter:
    """MP4 writer: PyAV ``libx264`` yuv420p, else PyAV ``mpeg4``, else OpenCV ``mp4v``; ``encoder`` says which.

    Odd frame sizes are padded by one pixel (yuv420p needs even sizes). With ``threaded=True`` the frames are
    encoded on a background thread (the caller hands the array over and must not modify it afterwards; at most
    ``queue_size`` frames wait); ``busy_ms`` sums the encoder's own time, errors surface on ``write``/``close``.

    CPU per frame (640 x 480, issue 12): the BGR frame is turned into yuv420p by OpenCV (``COLOR_BGR2YUV_I420``,
    BT.601 limited range as FFmpeg's default, 2 x 2 chroma means) instead of PyAV's swscale ``bgr24`` path
    (0.6 ms of swscale per frame; the decoded round trip is also closer to the source: 43.6 against 41.6 dB PSNR
    on the demo), and libx264 runs ``threads`` (default 1) threads: with the default (auto: 2 slice threads
    here) its threads cost 0.2-0.3 ms more CPU per frame for nothing, the writer already has its own thread. With
    one codec thread the I420 planes are copied into one reused PyAV frame (0.01 against 0.09 ms per frame for a
    new frame from the array, hot; the same bytes: the encoder copies the picture within ``encode()``).

    Example:
        >>> with VideoWriter(tmp / "out.mp4", 640, 480, 30) as w:
        ...     w.write(frame_bgr)
    """

    def __init__(self, path: str | os.PathLike, width: int, height: int, fps: float, crf: int = 23,
                 preset: str = "ultrafast", codecs: tuple[str, ...] = ("libx264", "mpeg4", "opencv"),
                 threaded: bool = False, queue_size: int = 4, threads: int = 1) -> None:
        self.path = str(path)
        self.width, self.height = int(width), int(height)
        self.w2, self.h2 = self.width + self.width % 2, self.height + self.height % 2
        self.encoder = None
        self._container = self._stream = self._cv = None
        rate = max(1, int(round(fps))) if math.isfinite(fps) and fps > 0 else 30
        errors = []
        for codec in codecs:
            try:
                if codec == "opencv":
                    import cv2

                    w = cv2.VideoWriter(self.path, cv2.VideoWriter_fourcc(*"mp4v"), rate, (self.w2, self.h2))
                    if not w.isOpened():
                        raise RuntimeError("cv2.VideoWriter did not open")
                    self._cv, self.encoder = w, "opencv mp4v"
                else:
                    import av

                    c = av.open(self.path, mode="w", format="mp4")
                    try:
                        s = c.add_stream(codec, rate=rate)
                        s.width, s.height, s.pix_fmt = self.w2, self.h2, "yuv420p"
                        if codec == "libx264":
                            s.options = {"crf": str(crf), "preset": preset}
                        else:
                            s.bit_rate = 4_000_000
                        s.codec_context.thread_count = max(0, int(threads))  # 0: the codec's own choice
                        s.codec_context.open()  # fail here, not on the first frame
                    except Exception:
                        c.close()
                        raise
                    self._container, self._stream = c, s
                    self.encoder = f"pyav {codec} yuv420p"
                break
            except Exception as e:  # noqa: BLE001 - try the next encoder
                errors.append(f"{codec}: {str(e)[:80]}")
        if self.encoder is None:
            raise FacelightError(f"{self.path}: no video encoder available ({'; '.join(errors)})")
        self._pad = None if (self.w2, self.h2) == (self.width, self.height) else np.zeros((self.h2, self.w2, 3),
                                                                                          np.uint8)
        self._yuv = np.empty((self.h2 * 3 // 2, self.w2), np.uint8)  # the yuv420p picture, reused
        # one PyAV frame reused (its planes filled from _yuv; the encoder copies the picture within encode())
        # when the codec runs on one thread; else a new frame per picture
        self._frame = self._planes = None
        if self._stream is not None and int(threads) == 1:
            import av

            self._frame = av.VideoFrame(self.w2, self.h2, "yuv420p")
            h, w = self.h2, self.w2
            views = [np.frombuffer(p, np.uint8).reshape(-1, p.line_size) for p in self._frame.planes]
            self._planes = [(views[0][:h, :w], self._yuv[:h]),
                            (views[1][:h // 2, :w // 2], self._yuv[h:h + h // 4].reshape(h // 2, w // 2)),
                            (views[2][:h // 2, :w // 2], self._yuv[h + h // 4:].reshape(h // 2, w // 2))]
        self.busy_ms = 0.0
        self._error: BaseException | None = None
        self._queue = self._thread = None
        if threaded:
            import queue
            import threading

            self._queue = queue.Queue(maxsize=max(1, int(queue_size)))
            self._thread = threading.Thread(target=self._worker, name="facelight-encoder", daemon=True)
            self._thread.start()

    def _worker(self) -> None:
        _name_thread("facelight-enc")
        while True:
            item = self._queue.get()
            if item is None:
                return
            if self._error is None:
                try:
                    self._encode(*item)
                except BaseException as e:  # noqa: BLE001 - reported on the caller's thread
                    self._error = e

    def _raise(self) -> None:
        if self._error is not None:
            e, self._error = self._error, None
            raise FacelightError(f"{self.path}: encoding failed ({str(e)[:200]})") from None

    def write(self, frame_bgr: np.ndarray, draw=None) -> None:
        """Encode one (H, W, 3) uint8 BGR frame (queued when threaded); ``draw(frame)``, if given, first draws on
        it in place (on the encoder's thread when threaded)."""
        self._raise()
        if self._queue is not None:
            self._queue.put((frame_bgr, draw))
            return
        self._encode(frame_bgr, draw)

    def _encode(self, frame_bgr: np.ndarray, draw=None) -> None:
        t0 = time.perf_counter()
        if draw is not None:
            draw(frame_bgr)
        img = frame_bgr
        if self._pad is not None:
            self._pad[: self.height, : self.width] = img
            self._pad[self.height:, : self.width] = img[-1:]
            self._pad[:, self.width:] = self._pad[:, self.width - 1: self.width]
            img = self._pad
        if self._cv is not None:
            self._cv.write(img)
        else:
            import av
            import cv2

            yuv = cv2.cvtColor(img, cv2.COLOR_BGR2YUV_I420, dst=self._yuv)  # (3 H / 2, W): Y, then U, V planes
            if self._frame is not None:
                for dst, src in self._planes:
                    np.copyto(dst, src)
                fr = self._frame
                fr.pts = None  # encode() numbers it (it set the last picture's)
            else:
                fr = av.VideoFrame.from_ndarray(yuv, format="yuv420p")
            for pkt in self._stream.encode(fr):
                self._container.mux(pkt)
        self.busy_ms += 1e3 * (time.perf_counter() - t0)

    def close(self) -> None:
        """Wait for queued frames, flush and close the file."""
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
            self._thread = None
        self._raise()
        if self._cv is not None:
            self._cv.release()
            self._cv = None
        if self._container is not None:
            for pkt in self._stream.encode():
                self._container.mux(pkt)
            self._container.close()
            self._container = None

    def __enter__(self) -> "VideoWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------------------------
# model, camera response


def _default_candidates() -> list[Path]:
    from facelight_torch.light.core import default_model_path  # not light.model: no numpy estimator for ONNX

    npz = default_model_path()
    # the view set first (light/view_set.py: degree-6 RTFs for near-frontal views, the degree-4 default beyond)
    return [MODELS_DIR / VIEW_SET_DEFAULT, DATA_DIR / VIEW_SET_DEFAULT, MODELS_DIR / "default.onnx",
            DATA_DIR / "default.onnx", npz]


VIEW_SET_DEFAULT = "default_views.onnx.json"  # the video loop's default model (a view set of ONNX members)
PULL_MODES = ("previous", "two-pass", "off")  # facelight run --landmark-pull
DEFAULT_PULL = "previous"

def resolve_model(path: str | os.PathLike | None) -> tuple[Any, Path, list[str]]:
    """Load ``path``, or the default: the view set ``default_views.onnx.json`` if it exists and loads, else
    ``default.onnx``, else ``default.npz``.

    Returns (model, path, notes) where notes say why a default candidate was skipped.
    """
    from facelight_torch.light.core import load_model

    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ModelFileError(f"{p}: model file not found")
        return load_model(p), p, []
    notes = []
    for p in _default_candidates():
        if not p.is_file():
            continue
        try:
            return load_model(p), p, notes
        except Exception as e:  # noqa: BLE001 - fall back to the next default
            notes.append(f"{p.name} skipped: {str(e)[:120]}")
    raise ModelFileError("no default model found (" + ", ".join(str(p) for p in _default_candidates()) + ")")


def gamma_lut(camera_gamma: float, model_gamma_: float) -> np.ndarray | None:
    """(256,) uint8 table re-encoding ``linear ** (1 / camera_gamma)`` pixels as ``linear ** (1 / model_gamma)``,
    or None when they agree."""
    if not (math.isfinite(camera_gamma) and camera_gamma > 0):
        raise InputError(f"--gamma must be a positive number, got {camera_gamma!r}")
    if abs(camera_gamma - model_gamma_) < 1e-6:
        return None
    x = np.arange(256) / 255.0
    return np.clip(np.rint(255.0 * x ** (camera_gamma / model_gamma_)), 0, 255).astype(np.uint8)


# ---------------------------------------------------------------------------------------------------------------
# the loop


def _r(x: float) -> float:
    return float(f"{float(x):.6g}")


def _finite(a: np.ndarray) -> bool:
    return bool(np.isfinite(a).all())


def _sh9(sh: np.ndarray) -> np.ndarray:
    s9 = np.zeros((3, 9))
    k = min(9, sh.shape[1])
    s9[:, :k] = sh[:, :k] if sh.shape[0] == 3 else np.repeat(sh[:1, :k], 3, axis=0)
    return s9


def _light_fields(sh: np.ndarray, direction_only: bool = False) -> dict:
    """``sh`` (degree-2 part, RGB), ``direction`` and ``intensity`` of a light as rounded JSON lists / numbers
    (``direction_only``: just the direction). The numbers of :func:`~facelight_torch.light.core.dominant_direction`
    and :func:`~facelight_torch.light.core.dominant_intensity` of its :func:`~facelight_torch.light.core.luminance`,
    bit for bit, from Python floats (one numpy product per light: the loop writes three per frame)."""
    from facelight_torch.light.core import C1, LUMA

    s9 = sh if sh.shape == (3, 9) else _sh9(sh)
    _, y, z, x = (LUMA @ s9).tolist()[:4]  # luminance: bands 0 and 1 (basis order y, z, x)
    n = math.sqrt((x * x + y * y) + z * z)
    d = [_r(x / n), _r(y / n), _r(z / n)] if math.isfinite(n) and n > 1e-12 else [0.0, 0.0, 0.0]
    if direction_only:
        return {"direction": d}
    inten = math.sqrt((y * y + z * z) + x * x) / C1
    return {"sh": [[_r(v) for v in row] for row in s9.tolist()], "direction": d, "intensity": _r(inten)}


class LightPath:
    """The loop's per-frame light path, one per stream: remove the landmark pull of the previous frame's light,
    estimate once, :class:`~facelight_torch.light.temporal.BroadGate`, head -> camera frame, the temporal filter,
    camera -> head frame for the compositor. ``facelight run`` calls it per frame and ``python -m export.runtime
    --bench`` times it (hot and with cold caches, as in the loop).

    Only the degree-2 part of the light leaves the loop (``lighting.jsonl``'s ``sh`` 3 x 9, the compositor's
    light): the filter works coefficient by coefficient (its scale and speed read bands 0 and 1), so the estimate's
    degree-2 part is turned (:class:`~facelight_torch.light.sh_numpy.Degree2Rotation`, one (9, 9) matrix per frame,
    its transpose for the way back) and filtered, not its bands 3 and 4 (the same numbers, less work).

    Args:
        model: a loaded model (``estimate_image``, ``degree``). pull: its landmark pull or None.
        pull_mode: "previous" (remove the previous frame's light's pull), "two-pass" or "off" (``model`` does the
            rest). filter_settings: :class:`~facelight_torch.light.temporal.FilterSettings` or None.
        lut: (256,) uint8 camera -> model gamma table (:func:`gamma_lut`) or None: :meth:`estimate` then passes
            the model a frame re-encoded only where the estimator can read it (:func:`_sampled_region`: the box of
            the landmarks whose triangles hold the positions, grown by the largest footprint radius and 2 px; the
            tracked face box grown by half its size for a two-pass pull, whose second landmarks are not known
            here), the same estimate as the whole frame re-encoded (tested).

    Example:
        >>> lp = LightPath(model.one_pass())
        >>> est = lp.estimate(frame, landmarks, np.eye(3), 0.0)          # head pose R = I
        >>> usable, sh_cam, sh_f, sh_head = lp.filter(est, np.eye(3), 0.0)
        >>> usable, sh_f.shape, sh_head.shape
        (True, (3, 9), (3, 9))
    """

    def __init__(self, model, pull=None, pull_mode: str = DEFAULT_PULL, filter_settings=None,
                 lut: np.ndarray | None = None) -> None:
        from facelight_torch.light.sh_numpy import Degree2Rotation, sh_rotation_np
        from facelight_torch.light.temporal import BroadGate, LightFilter

        self._sh_rotation = sh_rotation_np  # (imported once here, not per frame)

        self.model, self.pull, self.pull_mode = model, pull, pull_mode
        self._view = bool(getattr(model, "view_dependent", False))  # estimate_image takes the head pose
        # the per-frame removal ("previous"): LandmarkPull.remove with buffers of this light path's own
        self._remove = pull.removal() if pull is not None and hasattr(pull, "removal") else None
        # the camera -> model gamma table (:func:`gamma_lut`) or None; with it :meth:`estimate` re-encodes only the
        # pixels the estimator can read (:func:`_sampled_region`), into a frame buffer of its own
        self.lut, self._lut_frame = lut, None
        self._reach, self._hull = _sampling_reach(model), None
        pos = getattr(model, "positions", None)
        if (self._reach is not None and getattr(pos, "frame", None) == "landmarks"
                and np.all(np.asarray(pos.barycentric) >= 0)):
            self._hull = np.unique(pos.triangles)  # the landmarks whose convex hull holds every sample point
        # a model that hands its points over before it runs (OnnxLightModel.estimate_image's prepare_image, one
        # pass): the re-encoded region is then bounded by the points themselves (_points_region), not the hull
        self._by_points = (lut is not None and self._reach is not None and getattr(model, "prepares_image", False)
                           and not getattr(model, "use_pull", False))
        self._xy = None  # (2, J) float64: the points' x and y rows, for _points_region
        if lut is not None:
            import cv2

            self._cv2 = cv2
        self.filt = LightFilter(filter_settings)
        self.gate = BroadGate.from_settings(self.filt.settings)  # auto: the broad light only once it has persisted
        self.prev_dir = None  # the last filtered light's camera-frame direction (while it has one), for "previous"
        self.degree = min(int(model.degree), 2)  # the part turned and filtered (degree 2, or the model's if lower)
        self._rot = Degree2Rotation() if self.degree == 2 else None
        self.D = None  # this frame's (k, k) head -> camera matrix, k = (degree + 1)^2 (None without a face)

    def estimate(self, image: np.ndarray, landmarks: np.ndarray, rotation: np.ndarray, t: float,
                 visible: np.ndarray | None = None):
        """This frame's estimate (head frame), after the gate: landmarks (468, 2), head pose ``rotation`` (3, 3)."""
        lm = landmarks
        if self.pull is not None and self.prev_dir is not None and self.pull_mode == "previous":
            remove = self._remove if self._remove is not None else self.pull.remove
            lm = remove(lm, rotation.T @ self.prev_dir)  # camera -> head frame: R^T d
        if self._view:  # a view set (light/view_set.py): its members' say follows the head pose
            img = image if self.lut is None else self._reencode(image, landmarks, lm)
            est = self.model.estimate_image(img, lm, visible=visible, rotation=rotation)
        elif self.lut is None:
            est = self.model.estimate_image(image, lm, visible=visible)
        elif self._by_points:  # re-encoded around this frame's points, once the model has them
            est = self.model.estimate_image(image, lm, visible=visible,
                                            prepare_image=lambda points: self._reencode_points(image, points))
        else:
            est = self.model.estimate_image(self._reencode(image, landmarks, lm), lm, visible=visible)
        return self.gate.select(est, t)

    def _reencode_points(self, image: np.ndarray, points: np.ndarray) -> np.ndarray:
        """``image`` through :attr:`lut` in :func:`_points_region` of this frame's points (J, 2) (the rest of the
        returned buffer is stale)."""
        if self._lut_frame is None or self._lut_frame.shape != image.shape:
            self._lut_frame = np.empty_like(image)
        if self._xy is None or self._xy.shape[1] != len(points):
            self._xy = np.empty((2, len(points)))
        rr, cc = _points_region(points, self._reach, image.shape[0], image.shape[1], self._xy)
        if rr.stop > rr.start and cc.stop > cc.start:
            self._cv2.LUT(image[rr, cc], self.lut, dst=self._lut_frame[rr, cc])
        return self._lut_frame

    def _reencode(self, image: np.ndarray, tracked: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
        """``image`` through :attr:`lut` where the estimator reads it (the rest of the returned buffer is stale)."""
        import cv2

        if self._lut_frame is None or self._lut_frame.shape != image.shape:
            self._lut_frame = np.empty_like(image)
        H, W = image.shape[:2]
        if self._hull is None or getattr(self.model, "use_pull", False):
            # a second pass (two-pass pull) samples at landmarks not known here (and positions outside the
            # landmarks' triangles have no hull): the tracked face's box grown by half its size on every side
            rr, cc = _face_region(tracked, H, W)
        else:
            rr, cc = _sampled_region(np.asarray(landmarks)[self._hull, :2], self._reach, H, W)
        cv2.LUT(image[rr, cc], self.lut, dst=self._lut_frame[rr, cc])
        return self._lut_frame

    def filter(self, est, rotation: np.ndarray | None, t: float):
        """(usable, sh_cam (C, 9) this frame's light in the camera frame or None, sh_f (C, 9) the filtered light
        (camera frame) or None, sh_head (3, 9) the filtered light in the head frame for the compositor or None);
        ``rotation`` None: no face this frame. (C, k) with k = 4 for a degree-1 model.)"""
        usable = bool(est is not None and est.usable and _finite(est.sh) and math.isfinite(est.confidence))
        # head -> camera frame: sh @ D = rotate_sh(sh, R); the way back (camera -> head) is D's transpose
        D = None
        if rotation is not None:
            D = self._rot(rotation) if self._rot is not None else self._sh_rotation(rotation, self.degree)
        self.D = D
        sh_cam = est.sh[:, :(self.degree + 1) ** 2] @ D if usable else None
        sh_f = self.filt.update(sh_cam, float(est.confidence) if usable else 0.0, t)
        if sh_f is not None and not _finite(sh_f):
            self.filt.reset()
            sh_f = None
        sh_head = None
        if rotation is not None and sh_f is not None:
            sh9 = sh_f if sh_f.shape[0] == 3 else np.repeat(sh_f[:1], 3, axis=0)
            sh_head = sh9 @ D.T  # camera -> head frame (rotate_sh(sh9, R^T)), for the compositor
        return usable, sh_cam, sh_f, sh_head

    def remember(self, direction, est) -> None:
        """After a usable frame: its filtered light's camera-frame ``direction`` (3,) is the next frame's pull,
        while the raw estimate has a direction."""
        self.prev_dir = np.asarray(direction, np.float64) if est.has_direction else None


def run_video(input_path: str | os.PathLike | None, out_dir: str | os.PathLike, model: str | os.PathLike | None = None,
              object_name: str = "nose", camera: int | None = None, max_frames: int | None = None,
              video: bool = True, gamma: float | None = None, focal: float | None = None, fps: float = 30.0,
              progress: bool = True, filter_settings=None, pipeline: bool = True, queue_size: int = 2,
              visibility: bool = False, shadow: bool = True, landmark_pull: str = DEFAULT_PULL) -> dict:
    """Run the loop (see the module doc); returns the summary dict (also written to ``DIR/summary.json``).

    ``landmark_pull`` (a model with a landmark pull, ``face/landmark_pull.py``): "previous" (default) removes from
    each frame's landmarks the pull of the previous frame's filtered light (turned into this frame's head frame),
    one estimate per frame; "two-pass": the model's own second pass (estimate, remove that light's pull, estimate
    again: twice the estimator's cost); "off": the landmarks as tracked.

    Example:
        >>> s = run_video(demo_video, tmp / "clip2", object_name="glasses", max_frames=3, progress=False)
        >>> s["fps"] > 0 and "track" in s["stage_ms"]
        True
    """
    from facelight_torch.atomic import OutputError, ensure_writable_dir

    t_start = time.perf_counter()
    if not isinstance(pipeline, bool):
        raise InputError(f"pipeline must be True or False, got {pipeline!r}")
    if max_frames is not None and max_frames < 1:
        raise InputError(f"--max-frames must be >= 1, got {max_frames}")
    if landmark_pull not in PULL_MODES:
        raise InputError(f"landmark_pull must be one of {', '.join(PULL_MODES)}, got {landmark_pull!r}")
    src = open_source(input_path, camera, fps)
    try:  # the output folder is made once the input gives a frame and the model loads: a bad input or model
        try:  # leaves no empty folder behind
            first = next(src.frames)
        except StopIteration:
            raise InputError(f"{src.name}: no frames") from None
        resolved = resolve_model(model)
        out = ensure_writable_dir(out_dir)
        return _loop(src, first, out, resolved, object_name, max_frames, video, gamma, focal, progress,
                     filter_settings, t_start, pipeline, queue_size, visibility, shadow, landmark_pull)
    except OutputError as e:
        raise InputError(str(e)) from None
    finally:
        src.close()


def _loop(src: FrameSource, first, out: Path, resolved, object_name, max_frames, video, gamma, focal, progress,
          filter_settings, t_start, pipeline: bool = True, queue_size: int = 2, visibility: bool = False,
          shadow: bool = True, landmark_pull: str = "previous") -> dict:
    import cv2

    from facelight_torch.atomic import atomic_path
    from facelight_torch.face.tracking import HeadTracker, tracker_template

    t0_frame, frame0 = first
    H, W = frame0.shape[:2]
    model, mpath, notes = resolved  # (model, path, notes) of resolve_model
    g_model = model_gamma(model)
    g_cam = g_model if gamma is None else float(gamma)
    lut = gamma_lut(g_cam, g_model)
    comp = asset = None
    if video:
        from facelight_torch.render.compositor import Compositor, load_asset

        asset = load_asset(object_name)
        comp = Compositor(W, H, focal=focal, gamma=None if abs(g_cam - 1.0) < 1e-6 else g_cam, shadow=shadow)
        comp.prepare(asset)
    tracker = HeadTracker(focal=focal, template=tracker_template())
    vis = None
    if visibility and getattr(getattr(model, "positions", None), "frame", None) == "landmarks":
        from facelight_torch.face.visibility import PositionVisibility

        vis = PositionVisibility(model.positions, np.asarray(tracker_template(), np.float64))
    # the light's pull on the tracked landmarks (face/landmark_pull.py): "previous" removes the pull of the last
    # frame's filtered light (camera frame, turned into this frame's head frame) before the one estimate
    pull = getattr(model, "pull", None) if getattr(model, "use_pull", False) else None
    pull_mode = landmark_pull if pull is not None else "none"  # summary.json: "none" for a model without one
    if pull is not None and landmark_pull != "two-pass":
        model = model.one_pass()
    if landmark_pull == "off":
        pull = None
    light = LightPath(model, pull, landmark_pull, filter_settings, lut=lut)
    total = src.count if max_frames is None else (min(src.count, max_frames) if src.count else max_frames)
    bar = None
    if progress:
        bar = progress_bar()(total=total, unit="frame", desc="facelight run", file=sys.stderr, dynamic_ncols=True)
    ms = {k: [] for k in STAGES}
    cpu = dict.fromkeys(STAGES, 0.0)  # thread CPU ms per stage, summed, on the thread that runs it
    render_parts: dict[str, list[float]] = {}
    n = n_face = n_light = 0
    # pipelined: frame n's drawing is queued (compositor slot n % 2) before frame n - 1 is read back, so llvmpipe
    # rasterises n - 1 while this thread estimates n; the frames reach the encoder in order, the same pixels
    defer = bool(pipeline)
    pending = None  # (frame, inset) of the frame whose drawing is queued
    try:
        with contextlib.ExitStack() as stack:
            p_json = stack.enter_context(atomic_path(out / "lighting.jsonl"))
            p_sum = stack.enter_context(atomic_path(out / "summary.json"))
            decoded = _decoded(_chain(first, src.frames))
            if pipeline:  # decoding runs ahead on a thread of its own, so the tracker never waits for it
                decoded = stack.enter_context(_Prefetch(decoded, DECODE_AHEAD, name="facelight-dec"))
            front = _tracked(iter(decoded), tracker, src, (H, W), max_frames)
            if pipeline:
                front = stack.enter_context(_Prefetch(front, queue_size))
            writer = None
            if video:
                p_mp4 = stack.enter_context(atomic_path(out / "augmented.mp4"))
                writer = VideoWriter(p_mp4, W, H, src.fps, threaded=True, queue_size=ENCODE_QUEUE)
                stack.callback(writer.close)
            jf = stack.enter_context(open(p_json, "w", encoding="utf-8"))
            t_loop = time.perf_counter()
            startup = t_loop - t_start
            cpu0, threads0, rq0 = _process_cpu_ms(), _thread_cpu_ms(), _thread_runqueue_ms()
            ms_front = 0.0
            for t, frame, res, ms_decode, ms_track, cpu_decode, cpu_track, ms_wait in front:
                c, kc = time.perf_counter(), time.thread_time_ns()
                ms["decode"].append(ms_decode)
                ms["track"].append(ms_track)
                ms_front += ms_wait + ms_track  # the front's (tracker thread's) busy time
                cpu["decode"] += cpu_decode
                cpu["track"] += cpu_track
                est = None
                if res is not None:  # (with a gamma table, LightPath re-encodes the pixels it samples)
                    keep = vis.mask(res.rotation, res.translation, res.landmarks) if vis is not None else None
                    est = light.estimate(frame, res.landmarks, res.rotation, float(t), keep)
                d, kd = time.perf_counter(), time.thread_time_ns()
                usable, sh_cam, sh_f, sh_head = light.filter(est, res.rotation if res is not None else None, float(t))
                e, ke = time.perf_counter(), time.thread_time_ns()
                drawn = video and sh_head is not None
                if drawn:  # queue the GL work; the JSON line is made while llvmpipe draws
                    comp.submit(res.rotation, res.translation, sh_head, asset)
                    # the light inset is drawn by the encoder's thread, just before it encodes the frame
                    inset = partial(_draw_light_inset, sh_f.copy() if sh_f.shape[0] == 3 else np.repeat(sh_f[:1], 3, 0))
                e2, ke2 = time.perf_counter(), time.thread_time_ns()
                rec: dict[str, Any] = {"frame": n, "t": _r(t), "face": res is not None, "usable": usable,
                                       "held": bool(res is not None and not usable and sh_f is not None)}
                if res is not None and sh_f is not None:
                    rec.update(_light_fields(sh_f))
                    head = _light_fields(sh_head)
                    rec["sh_head"], rec["direction_head"] = head["sh"], head["direction"]
                    rec["confidence"] = _r(est.confidence) if usable else 0.0
                    rec["raw_direction"] = (_light_fields(sh_cam, direction_only=True)["direction"] if usable
                                            else None)
                    rec["ambient_share"] = _r(est.ambient_share) if usable else None
                    rec["has_direction"] = bool(est.has_direction) if usable else False
                    rec["model"] = est.model if usable else None  # auto: the light used (after BroadGate)
                    n_light += 1
                    if usable:  # the next frame's landmark pull: this filtered light, while the raw one has a direction
                        light.remember(rec["direction"], est)
                else:
                    rec.update(sh=None, direction=None, intensity=None, confidence=None, raw_direction=None,
                               sh_head=None, direction_head=None, ambient_share=None, has_direction=False,
                               model=None)
                if res is not None and _finite(res.rotation) and _finite(res.translation):
                    rec["pose"] = {"rotation": [[_r(v) for v in row] for row in np.asarray(res.rotation).tolist()],
                                   "translation": [_r(v) for v in np.asarray(res.translation).tolist()]}
                    n_face += 1
                else:
                    rec["face"] = False
                    rec["pose"] = None
                jf.write(json.dumps(rec, allow_nan=False) + "\n")
                f0, kf0 = time.perf_counter(), time.thread_time_ns()
                done = []  # (frame, what the encoder's thread draws on it first) for the encoder, in order
                if pending is not None:  # the previous frame, rasterised while this one was estimated
                    done.append((pending[0], _finish(comp, pending[1], render_parts)))
                    pending = None
                if drawn and defer:
                    pending = (frame, inset)
                else:
                    done.append((frame, _finish(comp, inset, render_parts)) if drawn else (frame, None))
                f, kf = time.perf_counter(), time.thread_time_ns()
                if writer is not None:
                    for fr, draw in done:
                        writer.write(fr, draw)
                g, kg = time.perf_counter(), time.thread_time_ns()
                # stages: render = submit + finish, other = the JSON line (made in between)
                for k, v, u in zip(STAGES[2:], (d - c, e - d, (e2 - e) + (f - f0), g - f, f0 - e2),
                                   (kd - kc, ke - kd, (ke2 - ke) + (kf - kf0), kg - kf, kf0 - ke2)):
                    ms[k].append(1e3 * v)
                    cpu[k] += 1e-6 * u
                n += 1
                if bar is not None:
                    bar.update(1)
            if pending is not None:  # the last frame
                f0, kf0 = time.perf_counter(), time.thread_time_ns()
                draw = _finish(comp, pending[1], render_parts)
                f, kf = time.perf_counter(), time.thread_time_ns()
                if writer is not None:
                    writer.write(pending[0], draw)
                pending = None
                ms["render"][-1] += 1e3 * (f - f0)
                cpu["render"] += 1e-6 * (kf - kf0)
                ms["encode"][-1] += 1e3 * (time.perf_counter() - f)
                cpu["encode"] += 1e-6 * (time.thread_time_ns() - kf)
            wall = time.perf_counter() - t_loop
            ms_back = sum(sum(ms[k]) for k in STAGES[2:])
            threads1, rq1 = _thread_cpu_ms(), _thread_runqueue_ms()
            if writer is not None:
                tw, cw = time.perf_counter(), time.thread_time_ns()
                writer.close()  # flushing the encoder's delayed frames is part of encoding
                ms["encode"].append(1e3 * (time.perf_counter() - tw))
                cpu["encode"] += 1e-6 * (time.thread_time_ns() - cw)
            if comp is not None and comp.composite_ms:  # the compositing the encoder's thread did
                render_parts["composite"] = list(comp.composite_ms)
            cpu_loop = _process_cpu_ms() - cpu0
            # the front's own threads (decode, track) have ended by now: their CPU is the stages' they ran
            own = {getattr(getattr(x, "_thread", None), "native_id", None) for x in (front, decoded)}
            thread_cpu = _thread_cpu_per_frame(threads0, {k: v for k, v in threads1.items() if k not in own}, n)
            runqueue = _thread_runqueue_ms_per_frame(rq0, {k: v for k, v in rq1.items() if k not in own}, n)
            if pipeline:
                thread_cpu["facelight-track"] = _r(thread_cpu.get("facelight-track", 0.0) + cpu["track"] / max(n, 1))
                thread_cpu["facelight-dec"] = _r(thread_cpu.get("facelight-dec", 0.0) + cpu["decode"] / max(n, 1))
                if rq1:
                    runqueue["facelight-track"] = _r(front.runqueue_ms / max(n, 1))
                    runqueue["facelight-dec"] = _r(decoded.runqueue_ms / max(n, 1))
            summary = {
                "frames": n, "frames_with_face": n_face, "frames_with_light": n_light,
                "frames_skipped": len(src.skipped),
                "skipped": [{"frame": name, "reason": why} for name, why in src.skipped[:100]],
                "input_notes": list(src.notes),
                "fps": _r(n / wall) if wall > 0 else 0.0,
                "stage_ms": {k: _r(sum(v) / max(n, 1)) for k, v in ms.items()},
                "stage_ms_median": {k: _r(float(np.median(v)) if v else 0.0) for k, v in ms.items()},
                "stage_cpu_ms": {k: _r(v / max(n, 1)) for k, v in cpu.items()},
                "cpu_ms_per_frame": _r(cpu_loop / max(n, 1)),
                "thread_cpu_ms": thread_cpu,
                "thread_runqueue_ms": runqueue,
                "wall_s": _r(wall), "startup_s": _r(startup), "peak_rss_mb": _r(_peak_rss_mb()),
                "pipeline": _pipeline_summary(pipeline, queue_size, ms_front, ms_back, 1e3 * wall,
                                              front.wait_ms if pipeline else 0.0, n),
                "input": src.name, "input_kind": src.kind, "width": W, "height": H,
                "focal_px": _r(focal or max(W, H)),  # the tracker's Camera.for_frame(W, H, focal)
                "model": type(model).__name__, "model_path": str(mpath), "model_notes": notes,
                "gamma": _r(g_cam), "model_gamma": _r(g_model), "visibility": vis is not None,
                "landmark_pull": pull_mode,
                "object": object_name if video else None, "video": bool(video),
                "encoder": writer.encoder if writer is not None else None,
                "encode_thread_ms": _r(writer.busy_ms / max(n, 1)) if writer is not None else 0.0,
                "no_face_policy": NO_FACE_POLICY,
                "shadow": bool(video and shadow),
                "shadow_ms": _r(sum(render_parts.get("shadow", [])) / max(n, 1)),
                "shadow_ms_median": _r(float(np.median(render_parts["shadow"])) if render_parts.get("shadow")
                                       else 0.0),
                "render_parts_ms": {k: _r(float(np.median(v))) for k, v in render_parts.items()},
                # (composite: the shadow's darkening and the object's compositing, on the encoder's thread)
                "outputs": ["augmented.mp4", "lighting.jsonl", "summary.json"] if video
                else ["lighting.jsonl", "summary.json"],
            }
            jf.close()
            p_sum.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    finally:
        if bar is not None:
            bar.close()
        if tracker is not None:
            tracker.close()
        if comp is not None:
            comp.close()
    return summary


def progress_bar():
    """tqdm's bar class (``tqdm.tqdm``) with a ``threading.RLock`` as its write lock (tqdm's documented
    ``set_lock``) when no bar has made one yet: tqdm's default pairs it with a ``multiprocessing`` lock (1.3 MB of
    resident memory in the video loop, issue 12), and the loop's one bar is written from one process.

    Example:
        >>> bar = progress_bar()(total=2, disable=True); bar.update(2); bar.close()
    """
    import threading

    from tqdm import tqdm

    if "_lock" not in tqdm.__dict__:
        tqdm.set_lock(threading.RLock())
    return tqdm


def _finish(comp, inset, render_parts: dict):
    """Read back the oldest frame queued on ``comp`` (shadow and object layers; waits for its drawing), note the
    render parts' ms; returns what the encoder's thread draws on the frame before it encodes it: the shadow and
    the object composited (:meth:`~facelight_torch.render.compositor.Compositor.read_back`), then ``inset``."""
    apply = comp.read_back()
    for k, v in comp.last_ms.items():
        if k != "composite":  # measured where it runs (Compositor.composite_ms)
            render_parts.setdefault(k, []).append(v)

    def draw(frame: np.ndarray) -> None:
        apply(frame)
        inset(frame)

    return draw


def _draw_light_inset(sh: np.ndarray, frame: np.ndarray) -> None:
    """Draw the light inset (:func:`~facelight_torch.render.compositor.light_inset` of the filtered camera-frame
    light ``sh`` (3, 9), 48 px high) into the top-right corner of ``frame`` (H, W, 3) uint8, in place: on the
    encoder's thread, after the object is composited (the inset lies over it, as when drawn last here)."""
    from facelight_torch.render.compositor import light_inset, place_inset

    place_inset(frame, light_inset(sh, height=48))


def _chain(first, rest):
    yield first
    yield from rest


def _face_region(landmarks: np.ndarray, H: int, W: int) -> tuple[slice, slice]:
    """Rows and columns of the landmarks' bounding box grown by half its size on every side (clipped to the
    image): it holds every sample position (inside the landmarks' hull) with its footprint taps (a few % of the
    face) and their bilinear neighbours."""
    lm = np.asarray(landmarks)[:, :2]
    x0, y0 = np.nanmin(lm, 0)
    x1, y1 = np.nanmax(lm, 0)
    mx, my = 0.5 * (x1 - x0) + 2, 0.5 * (y1 - y0) + 2
    c0, c1 = max(int(x0 - mx), 0), min(int(math.ceil(x1 + mx)) + 1, W)
    r0, r1 = max(int(y0 - my), 0), min(int(math.ceil(y1 + my)) + 1, H)
    if not (c1 > c0 and r1 > r0):
        return slice(0, H), slice(0, W)
    return slice(r0, r1), slice(c0, c1)


def _sampling_reach(model) -> float | None:
    """The model's sampling radius per pixel of :func:`~facelight_torch.face.sampling.point_spread` (``footprint
    * eye_per_spread``: :func:`~facelight_torch.face.sampling.footprint_radius`), or None when the model does
    not say (its reads then bounded by :func:`_face_region`)."""
    meta = getattr(model, "meta", None)
    fp = getattr(model, "footprint", None)
    eps = getattr(model, "eye_per_spread", None)
    if (fp is None or eps is None) and isinstance(meta, dict):
        fp, eps = meta.get("footprint"), meta.get("eye_per_spread")
    if fp is None or eps is None or not hasattr(getattr(model, "positions", None), "points"):
        return None
    reach = float(fp) * float(eps)
    return reach if math.isfinite(reach) and reach >= 0 else None


def _sampled_region(hull: np.ndarray, reach: float, H: int, W: int) -> tuple[slice, slice]:
    """Rows and columns of every pixel the estimator can read when its sample points lie in the convex hull of
    the landmarks ``hull`` (N, 2) (positions in landmark triangles, barycentric weights >= 0), clipped to the
    image; empty when no landmark is finite (no point is, nothing is read).

    Bound: the points and their centroid lie in the landmarks' box, so their spread (RMS distance to the centroid,
    :func:`~facelight_torch.face.sampling.point_spread`) is at most the box's diagonal, the footprint radius
    (``reach`` x spread, :func:`~facelight_torch.face.sampling.footprint_radius`) at most ``reach`` x diagonal;
    the box grown by that and 2 px (the bilinear neighbours, float32 rounding of the points) holds every tap.
    """
    p = np.asarray(hull, np.float64)
    fin = np.isfinite(p).all(axis=1)
    if not fin.all():
        p = p[fin]
    if len(p) == 0:
        return slice(0, 0), slice(0, 0)
    lo, hi = p.min(axis=0), p.max(axis=0)
    m = reach * math.hypot(*(hi - lo)) + 2.0
    c0, c1 = min(max(int(math.floor(lo[0] - m)), 0), W), min(max(int(math.ceil(hi[0] + m)) + 1, 0), W)
    r0, r1 = min(max(int(math.floor(lo[1] - m)), 0), H), min(max(int(math.ceil(hi[1] + m)) + 1, 0), H)
    return slice(r0, r1), slice(c0, c1)


def _points_region(points: np.ndarray, reach: float, H: int, W: int, xy: np.ndarray | None = None
                   ) -> tuple[slice, slice]:
    """Rows and columns of every pixel the estimator can read at its sample ``points`` (J, 2) px (NaN = missing:
    not read, or read only where its value is masked out), clipped to the image; empty when no point is finite.

    Bound: the footprint radius is ``reach`` x the points' spread (their RMS distance to the centroid,
    :func:`~facelight_torch.face.sampling.point_spread`), and a spread is at most half the diagonal of the
    points' box (Popoviciu: a variance is at most a quarter of the squared range, per axis); the box grown by
    that radius and 2 px (the bilinear neighbours and the centre convention, float32 rounding) holds every tap.
    Tighter than :func:`_sampled_region` (the landmarks' box and its whole diagonal): about 60 % of its pixels.
    ``xy``: a (2, J) float64 buffer for the points' x and y rows (the reductions run on contiguous rows: half the
    time of the (J, 2) columns), or None.
    """
    xy = np.empty((2, len(points))) if xy is None else xy
    np.copyto(xy, np.asarray(points).T)  # float32 -> float64 is exact: the same box
    lo = np.fmin.reduce(xy, axis=1)  # NaN (missing points) ignored
    hi = np.fmax.reduce(xy, axis=1)
    x0, y0 = lo.tolist()
    x1, y1 = hi.tolist()
    if not (math.isfinite(x0) and math.isfinite(y0) and math.isfinite(x1) and math.isfinite(y1)):
        return slice(0, 0), slice(0, 0)
    m = reach * 0.5 * math.hypot(x1 - x0, y1 - y0) + 2.0
    c0, c1 = min(max(int(math.floor(x0 - m)), 0), W), min(max(int(math.ceil(x1 + m)) + 1, 0), W)
    r0, r1 = min(max(int(math.floor(y0 - m)), 0), H), min(max(int(math.ceil(y1 + m)) + 1, 0), H)
    return slice(r0, r1), slice(c0, c1)


def _decoded(frames):
    """(t, frame, decode ms, decode CPU ms) per frame of a source's ``frames``, timed on the thread that
    decodes (the pipelined loop's decode thread, or the loop's front)."""
    while True:
        a, ca = time.perf_counter(), time.thread_time_ns()
        try:
            t, frame = next(frames)
        except StopIteration:
            return
        yield t, frame, 1e3 * (time.perf_counter() - a), 1e-6 * (time.thread_time_ns() - ca)


def _tracked(frames, tracker, src: FrameSource, size: tuple[int, int], max_frames: int | None):
    """The loop's front: (t, frame, landmarks result or None, decode ms, track ms, decode CPU ms, track CPU ms,
    ms waited for the decoded frame) per frame, in order; ``frames`` yields what :func:`_decoded` does.

    A frame of another size than the first is skipped and counted (``src.skip``), not fatal.
    """
    n = 0
    while max_frames is None or n < max_frames:
        a = time.perf_counter()
        try:
            t, frame, ms_decode, cpu_decode = next(frames)
        except StopIteration:
            return
        if frame.shape[:2] != size:
            src.skip(f"{src.name} frame at t={t:.3f} s", f"{frame.shape[1]}x{frame.shape[0]}, the first "
                     f"{size[1]}x{size[0]} (frames of another size are skipped)")
            continue
        b, cb = time.perf_counter(), time.thread_time_ns()
        res = tracker.update(frame)
        c, cc = time.perf_counter(), time.thread_time_ns()
        n += 1
        yield t, frame, res, ms_decode, 1e3 * (c - b), cpu_decode, 1e-6 * (cc - cb), 1e3 * (b - a)


class _Prefetch:
    """Run an iterator on a background thread, ``queue_size`` items ahead, items in order (the pipelined loop:
    decode + track of the next frames overlap estimate, shade, render and encode of this one).

    An exception on the thread is raised on the consumer's side at the same position in the stream; leaving
    the context stops the thread. ``wait_ms`` sums the consumer's time blocked on the queue.
    """

    _END = object()

    def __init__(self, it, queue_size: int = 2, name: str = "facelight-track") -> None:
        import queue
        import threading

        self._it = it
        self._name = name
        self._q = queue.Queue(maxsize=max(1, int(queue_size)))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.wait_ms = 0.0
        self.runqueue_ms = 0.0  # the thread's own time runnable but waiting for a core (Linux schedstat)

    def _put(self, item) -> bool:
        import queue

        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _run(self) -> None:
        _name_thread(self._name)
        s0 = _own_schedstat_ms()
        try:
            for item in self._it:
                if not self._put(item):
                    return
            s1 = _own_schedstat_ms()
            if s0 is not None and s1 is not None:
                self.runqueue_ms = s1[1] - s0[1]
            self._put(self._END)
        except BaseException as e:  # noqa: BLE001 - re-raised on the consumer's thread
            self._put(("error", e))

    def __enter__(self) -> "_Prefetch":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()

    def __iter__(self):
        while True:
            a = time.perf_counter()
            item = self._q.get()
            self.wait_ms += 1e3 * (time.perf_counter() - a)
            if item is self._END:
                return
            if isinstance(item, tuple) and len(item) == 2 and item[0] == "error":
                raise item[1]
            yield item


def _pipeline_summary(enabled, queue_size: int, ms_front: float, ms_back: float, ms_wall: float,
                      ms_wait: float, n: int) -> dict:
    """``summary.json["pipeline"]``: busy time of the front (decode + track) and the back (estimate .. JSON),
    the time they ran at once (``overlap_ms = front + back - wall``, >= 0) and the share of the shorter side that
    was hidden (``overlap_fraction``: 0 = sequential, 1 = the shorter side fully overlapped)."""
    ov = max(ms_front + ms_back - ms_wall, 0.0) if enabled else 0.0
    short = min(ms_front, ms_back)
    return {"enabled": bool(enabled), "front": "thread" if enabled else None,
            "queue_size": int(queue_size) if enabled else 0,
            "front_ms_per_frame": _r(ms_front / max(n, 1)), "back_ms_per_frame": _r(ms_back / max(n, 1)),
            "wait_ms_per_frame": _r(ms_wait / max(n, 1)), "overlap_ms_per_frame": _r(ov / max(n, 1)),
            "overlap_fraction": _r(min(ov / short, 1.0)) if short > 0 else 0.0}


def _name_thread(name: str) -> None:
    """Give the calling thread an OS name (Linux ``prctl(PR_SET_NAME)``, 15 bytes), so that ``top -H``, py-spy
    and ``thread_cpu_ms`` tell the loop's threads apart; a no-op elsewhere."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(15, name.encode()[:15], 0, 0, 0)
    except (OSError, AttributeError):
        pass


def _process_cpu_ms() -> float:
    """CPU time (user + system) of the whole process so far, ms: every thread (the loop's, MediaPipe's,
    llvmpipe's rasteriser threads, the codec threads)."""
    t = os.times()
    return 1e3 * (t.user + t.system)


def _thread_cpu_ms() -> dict[int, tuple[str, float]]:
    """{thread id: (name, CPU ms so far)} of this process's live threads (Linux ``/proc/self/task``: ns from
    ``schedstat``, else clock ticks from ``stat``); {} where there is no ``/proc``. The main thread is "main"."""
    out: dict[int, tuple[str, float]] = {}
    base = Path("/proc/self/task")
    if not base.is_dir():
        return out
    tick = 1e3 / os.sysconf("SC_CLK_TCK")
    for d in base.iterdir():
        try:
            tid = int(d.name)
            name = "main" if tid == os.getpid() else (d / "comm").read_text().strip()
            try:
                ms = 1e-6 * int((d / "schedstat").read_text().split()[0])
            except (OSError, ValueError, IndexError):
                f = (d / "stat").read_text().rsplit(")", 1)[1].split()
                ms = tick * (int(f[11]) + int(f[12]))
        except (OSError, ValueError, IndexError):
            continue  # the thread ended meanwhile
        out[tid] = (name, ms)
    return out


def _thread_runqueue_ms() -> dict[int, tuple[str, float]]:
    """{thread id: (name, ms so far spent runnable but waiting for a core)} of this process's live threads (the
    second field of Linux ``/proc/self/task/*/schedstat``); {} where there is none. Time a thread neither ran nor
    waited in the run queue it slept: on a lock (the GIL), a queue, another thread's result."""
    out: dict[int, tuple[str, float]] = {}
    base = Path("/proc/self/task")
    if not base.is_dir():
        return out
    for d in base.iterdir():
        try:
            tid = int(d.name)
            name = "main" if tid == os.getpid() else (d / "comm").read_text().strip()
            out[tid] = (name, 1e-6 * int((d / "schedstat").read_text().split()[1]))
        except (OSError, ValueError, IndexError):
            continue  # the thread ended meanwhile, or no schedstat
    return out


def _own_schedstat_ms() -> tuple[float, float] | None:
    """(CPU ms, run-queue wait ms) of the calling thread so far (Linux ``/proc/thread-self/schedstat``), or None."""
    try:
        f = Path("/proc/thread-self/schedstat").read_text().split()
        return 1e-6 * int(f[0]), 1e-6 * int(f[1])
    except (OSError, ValueError, IndexError):
        return None


def _thread_cpu_per_frame(before: dict, after: dict, n: int) -> dict[str, float]:
    """CPU ms per frame of each thread name (threads of one name summed, digits after a trailing "-" or "/"
    dropped: llvmpipe-0 and llvmpipe-1 are "llvmpipe") between two :func:`_thread_cpu_ms` snapshots,
    largest first; threads that ran for less than 0.01 ms per frame are left out."""
    import re

    acc: dict[str, float] = {}
    for tid, (name, ms) in after.items():
        key = re.sub(r"[-/:]?\d+$", "", name) or name
        acc[key] = acc.get(key, 0.0) + ms - before.get(tid, (name, 0.0))[1]
    per = {k: v / max(n, 1) for k, v in acc.items()}
    return {k: _r(v) for k, v in sorted(per.items(), key=lambda kv: -kv[1]) if v >= 0.01}


def _thread_runqueue_ms_per_frame(before: dict, after: dict, n: int) -> dict[str, float]:
    """:func:`_thread_cpu_per_frame` of two :func:`_thread_runqueue_ms` snapshots (ms per frame by thread name)."""
    return _thread_cpu_per_frame(before, after, n)


def _peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MB (Linux ``ru_maxrss`` is in KiB)."""
    try:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    except (ImportError, OSError):
        return 0.0


# ---------------------------------------------------------------------------------------------------------------
# command line


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``facelight run``."""
    parser.add_argument("input", nargs="?", help="video file or folder of images (or use --camera N)")
    parser.add_argument("--out", required=True, help="output folder (augmented.mp4, lighting.jsonl, summary.json)")
    parser.add_argument("--model", help="model file (.npz, .onnx or a view set's .json; default: the view set "
                        "models/default_views.onnx.json, else models/default.onnx, else .npz)")
    parser.add_argument("--object", default="nose", choices=("nose", "glasses", "cap"),
                        help="virtual object (default nose)")
    parser.add_argument("--camera", type=int, help="read from camera N instead of INPUT")
    parser.add_argument("--max-frames", type=int, help="stop after N frames")
    parser.add_argument("--no-video", action="store_true", help="write only lighting.jsonl and summary.json")
    parser.add_argument("--visibility", action="store_true",
                        help="drop the sample positions the pose turns away from the camera (face.visibility; off "
                        "by default: on the evaluate-poses renders it raised the |yaw| 45 error 14.5 -> 20-21 deg)")
    parser.add_argument("--gamma", type=float, default=2.2,
                        help="camera response gamma of the input (default 2.2: webcams and video files are "
                             "sRGB-like; 1 for a linear camera)")
    parser.add_argument("--focal", type=float, help="focal length in pixels (default: max(W, H))")
    parser.add_argument("--fps", type=float, default=30.0, help="frame rate of an image folder")
    parser.add_argument("--no-pipeline", action="store_true",
                        help="run decode + track and estimate .. encode one after another (default: decode + "
                             "track of the next frame overlap the rest of this one, on a second thread)")
    parser.add_argument("--no-shadow", action="store_true", help="do not darken the face where the object blocks "
                        "the light")
    parser.add_argument("--landmark-pull", choices=PULL_MODES, default=DEFAULT_PULL,
                        help="a model with a landmark pull (face/landmark_pull.py): remove the pull of the previous "
                             "frame's light from the tracked landmarks (previous, default; one estimate per frame), "
                             "the model's own second pass (two-pass: two estimates per frame) or neither (off)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _print_summary(s: dict, out: str | os.PathLike) -> None:
    st = s["stage_ms"]
    n_skip = s.get("frames_skipped", 0)
    skipped = f", {n_skip} input frame{'s' * (n_skip != 1)} skipped (summary.json: skipped)" if n_skip else ""
    print(f"{s['frames']} frames ({s['frames_with_face']} with a face{skipped}) from {s['input']}: {s['fps']:.1f} "
          f"fps end to end; ms/frame " + ", ".join(f"{k} {v:.2f}" for k, v in st.items()))
    print(f"model {s['model_path']}; encoder {s['encoder'] or 'none (--no-video)'}; outputs in {out}")


def main(args: argparse.Namespace) -> int:
    """``facelight run``."""
    os.environ.setdefault("GLOG_minloglevel", "2")
    s = run_video(args.input, args.out, model=args.model, object_name=args.object, camera=args.camera,
                  max_frames=args.max_frames, video=not args.no_video, gamma=args.gamma, focal=args.focal,
                  fps=args.fps, progress=not args.quiet, pipeline=not args.no_pipeline,
                  visibility=args.visibility, shadow=not args.no_shadow, landmark_pull=args.landmark_pull)
    _print_summary(s, args.out)
    return 0
