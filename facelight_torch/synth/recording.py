"""The bundled demo recording: a synthetic face rendered by :mod:`facelight_torch.synth.renderer` under a moving light.

One fixed SFM identity (colour skin model of :mod:`facelight_torch.synth.skin`, specular, subsurface blur, cast shadows,
ambient occlusion) is rendered at 640 x 480, 30 fps, focal 640 px (the tracker's default ``f = max(W, H)``), the
head about 540 mm away so the face fills ~40 % of the height. The head turns the whole time (:func:`head_path`:
yaw +-40 deg, period 5 s; pitch +-20 deg, period 3.5 s; roll +-5 deg), so the light must be turned into the
camera frame with the tracked pose. The light (one directional light + a uniform ambient of 15 %), fixed in the
camera frame:

* frames 0 .. ``STATIC_FRAMES - 1`` (4 s, in which the head sweeps its whole yaw and pitch range):
  **static** at azimuth -45, elevation 15 deg (Yale convention: positive azimuth = the subject's right = image
  left), for flicker and for the camera-frame light under a turning head;
* then 6 s moving smoothly: azimuth -45 -> +60 -> -60 (eased), elevation 15 +- 20 deg.

Camera: fixed gamma 2.2, fixed white balance, light sensor noise, automatic exposure (as a webcam), no JPEG. The
frames are encoded with H.264 (libx264, yuv420p, CRF ``crf``, one thread: deterministic bytes for a given PyAV /
x264 build).

Files written to ``--out DIR`` (default: the bundled ``facelight_torch/data/demo``):

* ``demo.mp4``;
* ``recording.json``: the camera (``width``, ``height``, ``fps``, ``focal_px``, ``gamma`` of the response
  ``display = linear ** (1 / gamma)``), ``frames``, ``static_frames``, the generator's settings;
* ``ground_truth.jsonl``: one JSON object per frame: ``frame``, ``t`` (s), ``static`` (bool, in the static
  segment), ``light_direction`` (3,) toward the light in the camera frame (x right, y up, z toward the
  camera), ``azimuth_deg``, ``elevation_deg``, ``sh`` 3 x 9 (RGB rows, degree 2, camera frame, linear camera
  units: the renderer's ground truth), ``rotation`` 3 x 3 head -> camera, ``translation`` (3,) mm, ``pose_deg``
  (yaw, pitch, roll as rendered).

Regenerate: ``python -m facelight_torch.synth.recording --out DIR`` (needs the SFM in ``../shared``; ~1 minute).

Example:
    >>> gt = load_ground_truth()                  # list of dicts, one per frame
    >>> len(gt), demo_video_path().name           # .../facelight_torch/data/demo/demo.mp4
    (300, 'demo.mp4')
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from facelight_torch.atomic import atomic_path, ensure_writable_dir
from facelight_torch.errors import FacelightError, InputError
from facelight_torch.light.core import UNIFORM_SH0
from facelight_torch.paths import DEMO_DIR as _DEMO_DIR

__all__ = ["DEMO_DIR", "FPS", "FRAMES", "STATIC_FRAMES", "WIDTH", "HEIGHT", "FOCAL", "light_path", "head_path",
           "demo_video_path", "load_ground_truth", "load_recording_info", "GAMMA", "make_recording", "main"]

DEMO_DIR = _DEMO_DIR
FPS = 30
FRAMES = 300
STATIC_FRAMES = 120
WIDTH, HEIGHT, FOCAL = 640, 480, 640.0
DISTANCE_MM = 540.0
SEED = 11
YAW_AMPLITUDE, PITCH_AMPLITUDE = 40.0, 20.0  # deg, the head's turn (issue 10: +-40 and +-20)
IDENTITY = 5


def light_path(frame: int) -> tuple[float, float]:
    """(azimuth, elevation) in degrees of the light at ``frame`` (Yale convention, see the module doc)."""
    if frame < STATIC_FRAMES:
        return -45.0, 15.0
    u = (frame - STATIC_FRAMES) / max(FRAMES - STATIC_FRAMES - 1, 1)  # 0..1
    if u < 0.4:  # -45 -> +60, eased
        s = 0.5 - 0.5 * math.cos(math.pi * u / 0.4)
        az = -45.0 + 105.0 * s
    else:  # +60 -> -60, eased
        s = 0.5 - 0.5 * math.cos(math.pi * (u - 0.4) / 0.6)
        az = 60.0 - 120.0 * s
    el = 15.0 + 20.0 * math.sin(2.0 * math.pi * u)
    return az, el


def head_path(frame: int) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees of the head at ``frame``: frontal at frame 0, then yaw +-40 (period 5 s),
    pitch +-20 (3.5 s), roll +-5 (7 s), smooth (at most 1.7 deg per frame)."""
    t = frame / FPS
    return (YAW_AMPLITUDE * math.sin(2 * math.pi * t / 5.0), PITCH_AMPLITUDE * math.sin(2 * math.pi * t / 3.5),
            5.0 * math.sin(2 * math.pi * t / 7.0))


def demo_video_path(folder: str | os.PathLike | None = None) -> Path:
    """The demo video (``demo.mp4`` in ``folder`` or the bundled one); raises FacelightError if absent."""
    p = Path(folder or DEMO_DIR) / "demo.mp4"
    if not p.is_file():
        raise FacelightError(f"{p}: demo recording not found (regenerate it with "
                             "`python -m facelight_torch.synth.recording --out DIR`, needs the SFM)")
    return p


def load_ground_truth(folder: str | os.PathLike | None = None) -> list[dict]:
    """The per-frame ground truth of a recording (``ground_truth.jsonl``), a list of dicts in frame order."""
    from facelight_torch.errors import read_jsonl

    return read_jsonl(Path(folder or DEMO_DIR) / "ground_truth.jsonl", "demo ground truth", FacelightError)


def _config(frames: int):
    from facelight_torch.synth.config import CameraConfig, FaceConfig, RenderConfig, SyntheticConfig

    return SyntheticConfig(
        seed=SEED, num_images=frames, images_per_identity=frames, detect_landmarks=False,
        camera=CameraConfig(height=HEIGHT, width=WIDTH, focal_px=FOCAL, distance_mm=DISTANCE_MM, colour=True,
                            shift_jitter_px=0.0, scale_jitter=0.0, jpeg_prob=0.0),
        face=FaceConfig(expression_prob=0.0),
        render=RenderConfig(subdivide=1),
    )


GAMMA = 2.2


def load_recording_info(folder: str | os.PathLike | None = None) -> dict:
    """``recording.json`` of a recording folder (camera, frames, static segment); defaults if it is absent."""
    p = Path(folder or DEMO_DIR) / "recording.json"
    info = {"width": WIDTH, "height": HEIGHT, "fps": FPS, "focal_px": FOCAL, "gamma": GAMMA, "frames": FRAMES,
            "static_frames": STATIC_FRAMES}
    if p.is_file():
        try:
            info.update(json.loads(p.read_text()))
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(f"{p}: cannot read the recording description ({e})") from None
    return info


def make_recording(out_dir: str | os.PathLike = DEMO_DIR, frames: int = FRAMES, crf: int = 20,
                   model_dir: str | os.PathLike | None = None, progress: bool = True) -> dict:
    """Render and encode the demo recording into ``out_dir`` (see the module doc); returns a summary dict.

    Both files are written under temporary names and renamed at the end (an earlier recording survives a
    failure).
    """
    import av

    from facelight_torch.light.sh import azel_to_direction
    from facelight_torch.synth.renderer import FaceRenderer

    if frames < 1:
        raise InputError(f"frames must be >= 1, got {frames}")
    out = ensure_writable_dir(out_dir)
    cfg = _config(frames)
    r = FaceRenderer(cfg, model_dir=model_dir, correspondence=None)
    t0 = time.perf_counter()
    try:
        base_scene = r.sample_scene(IDENTITY * frames)  # identity IDENTITY, its background and camera choices
        rows = []
        with atomic_path(out / "demo.mp4") as tmp_mp4, atomic_path(out / "ground_truth.jsonl") as tmp_gt:
            container = av.open(str(tmp_mp4), mode="w")
            stream = container.add_stream("libx264", rate=FPS)
            stream.width, stream.height, stream.pix_fmt = WIDTH, HEIGHT, "yuv420p"
            stream.options = {"crf": str(crf), "preset": "medium", "threads": "1"}
            stream.thread_count = 1
            for i in range(frames):
                az, el = light_path(i)
                d = azel_to_direction(az, el).numpy()
                yaw, pitch, roll = head_path(i)
                sc = base_scene
                sc.index = i
                sc.pose = np.array([yaw, pitch, roll])
                sc.expression = np.zeros_like(base_scene.expression)
                sc.scale = 1.0
                sc.eye_px = np.array([WIDTH / 2.0, HEIGHT / 2.0 - 35.0])
                sc.light_dirs = d.reshape(1, 3)
                sc.light_rgb = np.full((1, 3), 1.0)
                env = np.zeros((3, 25))
                env[:, 0] = 0.15 / np.pi * UNIFORM_SH0  # uniform radiance with irradiance 0.15
                sc.env_sh = env
                sc.exposure_target, sc.exposure_jitter = 0.75, 0.0
                sc.white_balance = np.ones(3)
                sc.gamma = GAMMA
                sc.shot_noise, sc.read_noise = 0.0005, 0.0015
                sc.jpeg_quality = 0
                sc.background = np.array([0.05, 0.06, 0.08])
                sc.noise_seed = 1000 + i
                res = r.render(sc)
                img = res["image"]
                ident = r.identity(sc.identity)
                base = r.fm.shape(ident.coeffs, sc.expression.astype(np.float32)).astype(np.float64)
                verts, R = r.place(base, sc)
                t = verts[0] - R @ base[0]
                frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img[:, :, ::-1]), format="rgb24")
                for pkt in stream.encode(frame):
                    container.mux(pkt)
                rows.append({"frame": i, "t": round(i / FPS, 6), "static": i < STATIC_FRAMES,
                             "light_direction": [float(x) for x in d], "azimuth_deg": az, "elevation_deg": el,
                             "sh": np.asarray(res["sh"][:, :9], np.float64).round(6).tolist(),
                             "rotation": np.asarray(R, np.float64).round(8).tolist(),
                             "translation": [float(x) for x in np.round(t, 4)],
                             "pose_deg": [yaw, pitch, roll]})
                if progress and (i % 30 == 0 or i == frames - 1):
                    print(f"\rrecording: frame {i + 1}/{frames}", end="", file=sys.stderr, flush=True)
            for pkt in stream.encode():
                container.mux(pkt)
            container.close()
            tmp_gt.write_text("".join(json.dumps(x, allow_nan=False) + "\n" for x in rows))
    finally:
        r.raster.close()  # frees its context only, never the process-wide EGL display
    if progress:
        print(file=sys.stderr)
    from facelight_torch.atomic import write_json

    write_json(out / "recording.json", {
        "width": WIDTH, "height": HEIGHT, "fps": FPS, "focal_px": FOCAL, "gamma": GAMMA, "frames": frames,
        "static_frames": min(STATIC_FRAMES, frames), "codec": "libx264 yuv420p", "crf": crf, "seed": SEED,
        "identity": IDENTITY, "distance_mm": DISTANCE_MM,
        "light": "directional (intensity 1) + uniform ambient (irradiance 0.15); see facelight_torch.synth.recording"})
    size = sum((out / n).stat().st_size for n in ("demo.mp4", "ground_truth.jsonl", "recording.json"))
    return {"frames": frames, "seconds": time.perf_counter() - t0, "bytes": size, "out": str(out)}


def main(argv: list[str] | None = None) -> int:
    """``python -m facelight_torch.synth.recording [--out DIR] [--frames N] [--crf Q]``."""
    p = argparse.ArgumentParser(prog="python -m facelight_torch.synth.recording", description=__doc__.splitlines()[0])
    p.add_argument("--out", default=str(DEMO_DIR), help="output folder (default: the bundled demo folder)")
    p.add_argument("--frames", type=int, default=FRAMES)
    p.add_argument("--crf", type=int, default=20, help="x264 constant rate factor (higher = smaller)")
    a = p.parse_args(argv)
    try:
        s = make_recording(a.out, a.frames, a.crf)
    except FacelightError as e:
        print(f"recording: error: {e}", file=sys.stderr)
        return 2
    print(f"wrote {s['frames']} frames to {s['out']} ({s['bytes'] / 1e6:.2f} MB) in {s['seconds']:.1f} s")
    return 0


if __name__ == "__main__":  # pragma: no cover
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    raise SystemExit(main())
