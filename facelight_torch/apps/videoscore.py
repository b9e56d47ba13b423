"""Whole-light scores in video: short clips of plain pyrender faces turning under known lights, run through the loop.

The clips are NOT made by the project's training renderer: they are :mod:`facelight_torch.apps.lightscore`'s plain
pyrender set-up (the Surrey Face Model with pyrender's default material, one ``DirectionalLight`` pass per light,
decoded to linear and summed) with the head turning a few degrees per frame (yaw and pitch sinusoids, about the
SFM origin) while the lights stay put in the camera frame. Clip kinds:

- ``environment``: one of lightscore's environments (a smooth coloured sky, optionally a weak sun) all clip long;
- ``single``: one of lightscore's single lights (a coloured delta light plus a weak uniform sky);
- ``switch``: one of each, the light changing from one to the other at the middle frame (environment first on
  even clips, the single light first on odd ones).

Every clip is an H.264 ``clip.mp4`` (256 x 256, linear 8-bit like Yale B: the model's gamma is 1; exposure fixed
per light, set on the light's first frame so that the brightest face pixels are at 0.85) and ``truth.npz``:
``dirs`` (S, M, 3) and ``rgb`` (S, M, 3) the S light set-ups (camera frame, zero-padded to M lights), ``kinds``
(S,), ``setup`` (T,) the set-up of every frame, ``pose_deg`` (T, 3) the true head pose (yaw, pitch, roll; head
frame, :mod:`facelight_torch.face.head_frame`), ``switch_frame`` (-1 without a switch), ``fps``, ``focal_px``.

Scoring (:func:`score_lighting`): every frame's **filtered** light of ``lighting.jsonl`` (``sh``, its degree-2
part in the camera frame: what the compositor lights the object with) against the frame's true lights with
lightscore's measure (:class:`facelight_torch.light.scoring.LightScorer`: relative RMS irradiance on the
camera-facing half sphere after the best scale, and on the shipped objects' PRT; colour error), and the angle of
its ``direction`` to the true lights' dominant (band-1) direction. The camera-frame light comes from the loop's
own tracked head pose (lightscore's still images use the known pose, :func:`lightscore.camera_frame_estimate`).
Frames without a light count in ``missing``.

Run: ``facelight export --model models/default.npz --out runs/default-single.onnx`` (the single light's graph;
``models/default.onnx`` is ``auto``), then ``python -m facelight_torch.apps.videoscore --models
single=runs/default-single.onnx,auto=models/default.onnx [--seed S]
[--clips N] [--frames F] [--out DIR]`` (renders the set into ``DIR/clips-seedS`` once, about 1 s of CPU per frame (the
96-light sky), then runs ``facelight run --no-video`` per clip and model and prints a table).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facelight_torch.errors import InputError

__all__ = ["CLIP_KINDS", "ClipTruth", "render_clip_set", "load_truth", "score_lighting", "score_models",
           "scores_markdown", "main"]

CLIP_KINDS = ("environment", "single", "switch")
_FPS = 30.0
_PEAK = 0.85


@dataclass
class ClipTruth:
    """Ground truth of one clip.

    Attributes:
        dirs: (S, M, 3) unit directions toward the lights of the S light set-ups, camera frame (zero-padded);
        rgb: (S, M, 3) their linear intensities (padding: zero rows); kinds: (S,) "environment" or "single";
        setup: (T,) the set-up of every frame; pose_deg: (T, 3) the true head pose (yaw, pitch, roll, deg);
        switch_frame: the first frame of the second set-up (-1: none); fps; focal_px: the renders' focal length.
    """

    dirs: np.ndarray  # (S, M, 3)
    rgb: np.ndarray  # (S, M, 3)
    kinds: list[str]  # (S,) "environment" or "single"
    setup: np.ndarray  # (T,) int
    pose_deg: np.ndarray  # (T, 3)
    switch_frame: int = -1
    fps: float = _FPS
    focal_px: float = 0.0

    def lights(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """The true lights ``(dirs (M, 3), rgb (M, 3))`` of ``frame`` (padding dropped)."""
        s = int(self.setup[frame])
        keep = np.abs(self.rgb[s]).sum(1) > 0
        return self.dirs[s][keep], self.rgb[s][keep]

    def save(self, path: str | os.PathLike) -> None:
        from facelight_torch.atomic import atomic_path

        with atomic_path(Path(path)) as p:
            with open(p, "wb") as f:
                np.savez(f, dirs=self.dirs, rgb=self.rgb, kinds=np.array(self.kinds), setup=self.setup,
                         pose_deg=self.pose_deg, switch_frame=self.switch_frame, fps=self.fps,
                         focal_px=self.focal_px)


def load_truth(path: str | os.PathLike) -> ClipTruth:
    """Read a clip's ``truth.npz``; a missing or malformed file is an InputError naming it."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: clip ground truth not found")
    try:
        z = np.load(p)
        t = ClipTruth(np.asarray(z["dirs"], np.float64), np.asarray(z["rgb"], np.float64),
                      [str(k) for k in z["kinds"]], np.asarray(z["setup"], np.int64),
                      np.asarray(z["pose_deg"], np.float64), int(z["switch_frame"]), float(z["fps"]),
                      float(z["focal_px"]))
    except (KeyError, ValueError, OSError) as e:
        raise InputError(f"{p}: not a clip ground truth file ({e})") from None
    if t.dirs.ndim != 3 or t.dirs.shape != t.rgb.shape or t.dirs.shape[2] != 3 or len(t.kinds) != len(t.dirs):
        raise InputError(f"{p}: dirs / rgb must be (S, M, 3) with one kind per set-up, got {t.dirs.shape}, "
                         f"{t.rgb.shape}, {len(t.kinds)} kinds")
    if t.setup.ndim != 1 or len(t.setup) != len(t.pose_deg) or t.setup.min() < 0 or t.setup.max() >= len(t.dirs):
        raise InputError(f"{p}: setup must be (T,) indices into the {len(t.dirs)} set-ups, one per pose row")
    return t


def _pad(arrs: list[np.ndarray]) -> np.ndarray:
    m = max(len(a) for a in arrs)
    return np.stack([np.concatenate([a, np.zeros((m - len(a), 3))]) for a in arrs])


def _motion(rng, frames: int) -> np.ndarray:
    """(T, 3) yaw, pitch, roll (deg): two sinusoids, at most about 5 deg per frame."""
    t = np.arange(frames)
    ay, ap = rng.uniform(12, 25), rng.uniform(4, 10)
    py, pp = rng.uniform(30, 50), rng.uniform(40, 70)
    yaw = ay * np.sin(2 * math.pi * t / py + rng.uniform(0, 2 * math.pi))
    pitch = ap * np.sin(2 * math.pi * t / pp + rng.uniform(0, 2 * math.pi))
    return np.stack([yaw, pitch, np.zeros(frames)], 1)


def _rig_class():
    from facelight_torch.apps.lightscore import _PASS_INTENSITY, _FaceRig

    class _GroupRig(_FaceRig):
        """lightscore's face rig with pyrender's four directional lights per pass: lights sorted by strength, four
        at a time, each coloured with its own RGB and the pass scaled so that its summed light is one pass
        intensity (no clipping, as one light per pass), decoded and summed. The shader is linear in the lights, so
        a pass of four equals the sum of their single passes up to 8-bit rounding; four times fewer passes."""

        def __init__(self, *args) -> None:
            import pyrender

            super().__init__(*args)
            self.lights = [self.light] + [
                self.scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=0.0)) for _ in range(3)]

        def render(self, dirs: np.ndarray, rgb: np.ndarray) -> np.ndarray:
            from facelight_torch.camera import directional_light_pose

            dirs, rgb = np.asarray(dirs, np.float64), np.asarray(rgb, np.float64)
            order = np.argsort(-rgb.max(1))
            out = np.zeros((self.r.viewport_height, self.r.viewport_width, 3), np.float32)
            for g in range(0, len(order), 4):
                idx = order[g:g + 4]
                k = _PASS_INTENSITY / max(float(rgb[idx].sum(0).max()), 1e-12)
                for n, node in enumerate(self.lights):
                    if n < len(idx):
                        c = rgb[idx[n]]
                        peak = max(float(c.max()), 1e-12)
                        node.light.color, node.light.intensity = c / peak, k * peak
                        self.scene.set_pose(node, directional_light_pose(dirs[idx[n]]))
                    else:
                        node.light.intensity = 0.0
                colour, _ = self.r.render(self.scene)
                out += ((colour.astype(np.float32) / 255.0) ** 2.2 / np.float32(k)).astype(np.float32)
            return out

    return _GroupRig


def render_clip_set(out: str | os.PathLike, seed: int = 0, clips_per_kind: int = 2, frames: int = 40,
                    identities: int = 3, progress: bool = True) -> list[Path]:
    """Render ``clips_per_kind`` clips of every kind (:data:`CLIP_KINDS`; switch clips have ``frames * 3 // 2``
    frames, switching at the middle) into ``out/<kind>-<i>/{clip.mp4, truth.npz}``; returns the clip folders.
    A set already rendered with the same parameters (``out/clips.json``) is reused.

    Needs EGL (``PYOPENGL_PLATFORM=egl``) and the Surrey Face Model.
    """
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from tqdm import tqdm

    from facelight_torch.apps import lightscore as ls
    from facelight_torch.apps.video import VideoWriter
    from facelight_torch.atomic import atomic_path, write_json
    from facelight_torch.camera import rotation_from_euler
    from facelight_torch.face.head_frame import sfm_pose
    from facelight_torch.face.tracking import _offscreen
    from facelight_torch.light.core import LUMA
    from facelight_torch.synth.facemodel import FaceModel

    out = Path(out)
    params = {"seed": seed, "clips_per_kind": clips_per_kind, "frames": frames, "identities": identities,
              "size": ls._SIZE, "version": 1}
    names = [f"{k}-{i}" for k in CLIP_KINDS for i in range(clips_per_kind)]
    folders = [out / n for n in names]
    manifest = out / "clips.json"
    if manifest.is_file():
        try:
            old = json.loads(manifest.read_text())
        except ValueError:
            old = None
        if old == params and all((f / "clip.mp4").is_file() and (f / "truth.npz").is_file() for f in folders):
            return folders
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    fm = FaceModel.load()
    r = _offscreen(ls._SIZE, ls._SIZE)
    faces = [fm.mean if k == 0 else fm.sample(rng, sigma=1.0) for k in range(identities)]
    total = sum(frames * 3 // 2 if n.startswith("switch") else frames for n in names)
    bar = tqdm(total=total, desc="videoscore renders", unit="frame", disable=not progress)
    lum_w = LUMA.astype(np.float32)
    Rig = _rig_class()
    for ci, (name, folder) in enumerate(zip(names, folders)):
        kind, i = name.rsplit("-", 1)
        i = int(i)
        rig = Rig(faces[ci % identities], fm.triangles, r)
        if kind == "switch":
            kinds = ["environment", "single"] if i % 2 == 0 else ["single", "environment"]
            T = frames * 3 // 2
            switch = T // 2
            setup = (np.arange(T) >= switch).astype(np.int64)
        else:
            kinds, T, switch, setup = [kind], frames, -1, np.zeros(frames, np.int64)
        lights = [ls._scene_lights(k, rng) for k in kinds]
        pose = _motion(rng, T)
        exposure: dict[int, float] = {}
        folder.mkdir(parents=True, exist_ok=True)
        with atomic_path(folder / "clip.mp4") as p:
            with VideoWriter(p, ls._SIZE, ls._SIZE, _FPS, crf=17) as w:
                for t in range(T):
                    rig.set_rotation(sfm_pose(rotation_from_euler(*pose[t])))
                    s = int(setup[t])
                    lin = rig.render(*lights[s])
                    if s not in exposure:  # fixed per light from its first frame (a camera's locked exposure)
                        lum = lin @ lum_w
                        lit = lum[lum > 0]
                        exposure[s] = _PEAK / max(float(np.percentile(lit, 99.5)) if len(lit) else 1.0, 1e-9)
                    img = np.clip(lin * exposure[s], 0.0, 1.0)
                    w.write(np.ascontiguousarray((img * 255.0 + 0.5).astype(np.uint8)[:, :, ::-1]))
                    bar.update(1)
        ClipTruth(_pad([d for d, _ in lights]), _pad([c for _, c in lights]), kinds, setup, pose, switch, _FPS,
                  ls.FOCAL_PX).save(folder / "truth.npz")
    bar.close()
    write_json(manifest, params)
    return folders


def score_lighting(rows: list[dict], truth: ClipTruth, scorer=None) -> dict:
    """Per-frame scores of a run's ``lighting.jsonl`` rows against a clip's truth.

    Returns ``{"frames": [{"frame", "setup_kind", "since" (frames since its light began), "irradiance",
    "colour_deg", "direction_deg", "model", <object>_rel_rms...} or with None scores where the frame had no
    light], "missing": n}``.
    ``irradiance`` is the relative RMS irradiance error on the camera-facing half sphere (after the best scale),
    ``direction_deg`` the angle between ``direction`` and the true lights' band-1 direction.

    Example:
        >>> t = ClipTruth(np.array([[[0.0, 0.0, 1.0]]]), np.ones((1, 1, 3)), ["single"], np.zeros(1, int),
        ...               np.zeros((1, 3)))
        >>> score_lighting([{"frame": 0, "sh": None, "direction": None}], t)["missing"]
        1
    """
    from facelight_torch.apps.lightscore import _angle
    from facelight_torch.light.scoring import LightScorer

    scorer = scorer or LightScorer()
    out, missing = [], 0
    by_frame = {int(r["frame"]): r for r in rows}
    since = 0
    for f in range(len(truth.setup)):
        since = 0 if f == 0 or truth.setup[f] != truth.setup[f - 1] else since + 1
        kind = truth.kinds[int(truth.setup[f])]
        r = by_frame.get(f)
        if r is None or r.get("sh") is None or r.get("direction") is None:
            missing += 1
            out.append({"frame": f, "setup_kind": kind, "since": since, "irradiance": None, "direction_deg": None,
                        "model": None})
            continue
        dirs, rgb = truth.lights(f)
        s = scorer.score(np.asarray(r["sh"], np.float64), dirs, rgb)
        s.pop("scale", None)
        d = np.asarray(r["direction"], np.float64)
        out.append({"frame": f, "setup_kind": kind, "since": since, "irradiance": s.pop("sphere_rel_rms"),
                    "direction_deg": _angle(d, dirs, rgb), "model": r.get("model"), **s})
    return {"frames": out, "missing": missing}


def _mean(xs) -> float:
    xs = [x for x in xs if x is not None]
    return float(np.mean(xs)) if xs else float("nan")


SETTLED_FRAMES = 15  # "settled": frames at least 0.5 s after their light began (a switch has had time)


def _summary(frames: list[dict]) -> dict:
    sc = [f for f in frames if f["irradiance"] is not None]
    late = [f for f in sc if f["since"] >= SETTLED_FRAMES]
    return {"n": len(sc), "irradiance": _mean(f["irradiance"] for f in sc),
            "direction_deg": _mean(f["direction_deg"] for f in sc),
            "settled_irradiance": _mean(f["irradiance"] for f in late),
            "settled_direction_deg": _mean(f["direction_deg"] for f in late),
            "broad_frames": sum(1 for f in sc if f["model"] not in (None, "single"))}


def score_models(folders: list[Path], models: dict[str, str], out: str | os.PathLike, filter_settings=None,
                 progress: bool = True) -> dict:
    """Run every model (name -> model file) on every clip (``facelight run --no-video``, the clip's focal length,
    gamma 1) into ``out/<name>/<clip>`` and score it; returns ``{name: {"clips": {clip: summary},
    "by_light": {"environment" | "single": summary over those frames of all clips}, "missing": n}}``."""
    from tqdm import tqdm

    from facelight_torch.apps.video import run_video
    from facelight_torch.errors import read_jsonl
    from facelight_torch.light.scoring import LightScorer

    scorer = LightScorer()
    res: dict = {}
    bar = tqdm(total=len(folders) * len(models), desc="videoscore runs", disable=not progress)
    for name, path in models.items():
        clips, pooled, missing = {}, {"environment": [], "single": []}, 0
        for folder in folders:
            truth = load_truth(folder / "truth.npz")
            d = Path(out) / name / folder.name
            run_video(folder / "clip.mp4", d, model=path, video=False, gamma=1.0, focal=truth.focal_px,
                      fps=truth.fps, progress=False, filter_settings=filter_settings)
            s = score_lighting(read_jsonl(d / "lighting.jsonl", "lighting file"), truth, scorer)
            clips[folder.name] = _summary(s["frames"])
            missing += s["missing"]
            for f in s["frames"]:
                pooled[f["setup_kind"]].append(f)
            bar.update(1)
        res[name] = {"clips": clips, "by_light": {k: _summary(v) for k, v in pooled.items()}, "missing": missing}
    bar.close()
    return res


def scores_markdown(res: dict) -> str:
    """One row per clip (and the pooled frames by true light): per model irradiance rel. RMS / direction deg
    (broad frames)."""
    names = list(res)
    clips = list(next(iter(res.values()))["clips"]) if res else []
    lines = ["| clip | " + " | ".join(f"{n}: irradiance / direction deg (broad frames)" for n in names) + " |",
             "|---|" + "---|" * len(names)]

    def cell(s):
        return f"{s['irradiance']:.3f} / {s['direction_deg']:.1f} ({s['broad_frames']} of {s['n']})"

    for c in clips:
        lines.append(f"| {c} | " + " | ".join(cell(res[n]["clips"][c]) for n in names) + " |")
    for k in ("environment", "single"):
        lines.append(f"| all {k} frames | " + " | ".join(cell(res[n]["by_light"][k]) for n in names) + " |")
        lines.append(f"| {k} frames >= {SETTLED_FRAMES} after their light began | " + " | ".join(
            f"{res[n]['by_light'][k]['settled_irradiance']:.3f} / {res[n]['by_light'][k]['settled_direction_deg']:.1f}"
            for n in names) + " |")
    b = res[names[0]]["by_light"] if names else {}
    for n in names[1:]:
        r = res[n]["by_light"]
        pc = lambda key: 100 * (r["environment"][key] / b["environment"][key] - 1)  # noqa: E731
        lines.append(f"\n{n} against {names[0]}: environment frames' irradiance {pc('irradiance'):+.1f} % "
                     f"(settled {pc('settled_irradiance'):+.1f} %), single-light frames' irradiance "
                     f"{100 * (r['single']['irradiance'] / b['single']['irradiance'] - 1):+.1f} %, direction "
                     f"{r['single']['direction_deg'] - b['single']['direction_deg']:+.2f} deg")
    return "\n".join(lines) + "\n"


def _model_names(spec: str) -> dict[str, str]:
    out = {}
    for item in spec.split(","):
        name, _, path = item.partition("=")
        if not path:
            name, path = Path(item).stem, item
        if not Path(path).is_file():
            raise InputError(f"{path}: model file not found")
        out[name] = path
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m facelight_torch.apps.videoscore --models [NAME=]M1,[NAME=]M2 ...``."""
    p = argparse.ArgumentParser(prog="python -m facelight_torch.apps.videoscore", description=__doc__.splitlines()[0])
    p.add_argument("--models", required=True, help="comma-separated model files, each optionally NAME=FILE; the "
                   "first is the baseline")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--clips", type=int, default=2, help="clips per kind")
    p.add_argument("--frames", type=int, default=40, help="frames per clip (switch clips 1.5 x)")
    p.add_argument("--out", default="runs/videoscore", help="clips go to OUT/clips-seedS, runs to OUT/runs-seedS")
    p.add_argument("--json", help="also write the scores to this JSON file")
    a = p.parse_args(argv)
    os.environ.setdefault("GLOG_minloglevel", "2")
    from facelight_torch.errors import FacelightError

    try:  # a bad model name or file is reported before anything is rendered, in one line
        models = _model_names(a.models)
        folders = render_clip_set(Path(a.out) / f"clips-seed{a.seed}", a.seed, a.clips, a.frames)
        res = score_models(folders, models, Path(a.out) / f"runs-seed{a.seed}")
    except FacelightError as e:
        print(f"videoscore: error: {e}", file=sys.stderr)
        return 2
    print(f"videoscore seed {a.seed}: {len(folders)} clips, plain pyrender faces (not the training renderer)")
    print(scores_markdown(res))
    if a.json:
        from facelight_torch.atomic import write_json

        write_json(a.json, json.loads(json.dumps(res).replace("NaN", "null")))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
