"""Whole-light scores on an independent render set: plain pyrender faces under known lights.

The scenes are NOT made by the project's training renderer (:mod:`facelight_torch.synth.synthetic`, numpy
shading + flat rasterisation): the Surrey Face Model (mean face and a few random identities) is drawn by plain
pyrender with its default material (``MetallicRoughnessMaterial`` base colour 0.3, metallic 0.2, roughness 0.8:
its own Lambert + GGX shading in its own shader), lit only by pyrender ``DirectionalLight`` s. pyrender allows 4
lights per pass and writes sRGB-like uint8, so every light is rendered in its own pass at a fixed intensity and
decoded (``(u / 255) ** 2.2``, its shader's encoding) to linear; a scene is the sum of its lights' passes
(exact: the shader is linear in the lights), then exposed so that the brightest face pixel is at 0.85 and
written as a linear 8-bit camera image (like Yale B; the model's gamma is 1).

Scene kinds (every light is a delta light; the truth is the list of lights, in the camera frame):

- ``single``: one light in the front half-space (any azimuth up to about 130 deg, elevation -40..75 deg) plus a
  uniform sky (96 lights on a Fibonacci sphere), 5-35 % of the light's irradiance, coloured lights;
- ``multi``: two or three lights at least 40 deg apart, the others 30-100 % of the first, plus the sky;
- ``environment``: the 96 sky directions weighted by a smooth random environment (two or three broad
  coloured lobes and a sky/ground gradient, all >= 0), plus an optional weak sun.

Landmarks come from FaceMesh run once per identity on a frontally lit render of it (pooled, as for Yale B).
Each estimate is scored by :class:`facelight_torch.light.scoring.LightScorer` on a sphere and on the PRT of the
shipped objects (nose, glasses, cap), plus the angle between the dominant directions (estimated and true band-1
direction). The faces are placed with the SFM frame's axes on the camera's (``R_sfm = I``), so their head pose is
``R_head = head_pose(I)`` (CONVENTIONS.md, "Axes and frames": the head frame is the SFM frame pitched by
``FRONTAL_PITCH_DEG``); every estimate (head frame) is turned into the camera frame with it before it is scored
(:func:`camera_frame_estimate`), and the objects' PRT (SFM frame = camera frame here) is lit with that light.

Run: ``python -m facelight_torch.apps.lightscore [--model M] [--scenes N] [--seed S] [--confusion]``
(``--confusion``: where ``auto`` wins and loses against ``single``, :func:`auto_confusion`); ``facelight bench``
includes it.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from facelight_torch.camera import directional_light_pose
from facelight_torch.light.core import LUMA, angle_deg

from facelight_torch.light.scoring import LightScorer, summarise

__all__ = ["SceneSet", "RenderedScene", "render_scene_set", "score_solvers", "scores_markdown", "auto_confusion",
           "confusion_markdown", "camera_frame_estimate", "KINDS"]

KINDS = ("single", "multi", "environment")
_PASS_INTENSITY = 8.0  # one light's pyrender intensity per pass (no clipping at base colour 0.3)
_SKY = 96
_SIZE = 256
FOCAL_PX = 1.6 * _SIZE  # the renders' pinhole focal length (pixels), principal point at the image centre
FACE_TRANSLATION = np.array([0.0, -10.0, -460.0])  # the SFM origin in the camera frame (mm)


@dataclass
class RenderedScene:
    """One scene: a linear 8-bit grey-or-colour BGR image, its identity's landmarks and its true lights.

    Attributes:
        kind: the scene's light set-up; image: (H, W, 3) uint8 BGR, linear; landmarks: (468, 3) pixels;
        dirs: (M, 3) unit directions toward the lights, camera frame; rgb: (M, 3) their linear intensities.
    """

    kind: str
    image: np.ndarray  # (H, W, 3) uint8 BGR, linear
    landmarks: np.ndarray  # (468, 3)
    dirs: np.ndarray  # (M, 3) toward the lights, camera frame
    rgb: np.ndarray  # (M, 3) linear intensities


@dataclass
class SceneSet:
    scenes: list[RenderedScene] = field(default_factory=list)
    seconds: float = 0.0


class _FaceRig:
    """pyrender scene of one face (default material) with one directional light node moved per pass."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, renderer) -> None:
        import pyrender
        import trimesh

        from facelight_torch.face.tracking import pose_matrix

        self.r = renderer
        self.scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 1.0], ambient_light=[0.0, 0.0, 0.0])
        mesh = trimesh.Trimesh(vertices, triangles, process=False)
        self._pose_matrix = pose_matrix
        self.face = self.scene.add(pyrender.Mesh.from_trimesh(mesh, smooth=True),  # no material: pyrender's default
                                   pose=pose_matrix(np.eye(3), FACE_TRANSLATION))
        self.scene.add(pyrender.IntrinsicsCamera(FOCAL_PX, FOCAL_PX, _SIZE / 2, _SIZE / 2, znear=5.0, zfar=1e4))
        self.light = self.scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=_PASS_INTENSITY))
        self._cache: dict[tuple, np.ndarray] = {}

    def set_rotation(self, rotation_sfm: np.ndarray) -> None:
        """Turn the face (SFM frame -> camera, (3, 3)) about the SFM origin, kept at :data:`FACE_TRANSLATION`;
        forgets the cached passes."""
        self.scene.set_pose(self.face, self._pose_matrix(np.asarray(rotation_sfm, np.float64), FACE_TRANSLATION))
        self._cache.clear()

    def pass_linear(self, d: np.ndarray) -> np.ndarray:
        """Linear RGB (H, W, 3) float32 of a unit white light from ``d`` (decoded pyrender output / intensity)."""
        key = tuple(np.round(d, 9))
        if key not in self._cache:
            self.scene.set_pose(self.light, directional_light_pose(np.asarray(d, np.float64)))
            colour, _ = self.r.render(self.scene)
            self._cache[key] = ((colour.astype(np.float32) / 255.0) ** 2.2 / _PASS_INTENSITY).astype(np.float32)
        return self._cache[key]

    def render(self, dirs: np.ndarray, rgb: np.ndarray) -> np.ndarray:
        out = np.zeros((_SIZE, _SIZE, 3), np.float32)
        for d, c in zip(dirs, rgb):
            out += self.pass_linear(d) * c.astype(np.float32)[None, None]
        return out


def _sky_dirs() -> np.ndarray:
    from facelight_torch.light.scoring import sphere_normals

    return sphere_normals(_SKY, facing_camera=False)


def _rand_colour(rng, amount=0.25) -> np.ndarray:
    c = np.clip(1.0 + rng.uniform(-amount, amount, 3), 0.3, None)
    return c / (c @ LUMA)


def _front_dir(rng) -> np.ndarray:
    az = math.radians(rng.uniform(-130, 130))
    el = math.radians(rng.uniform(-40, 75))
    return np.array([-math.sin(az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])


def _scene_lights(kind: str, rng) -> tuple[np.ndarray, np.ndarray]:
    sky = _sky_dirs()
    sky_w = 4.0 / _SKY  # a uniform sky of total weight 4 has irradiance ~1 (a unit light head-on: 1)
    if kind in ("single", "multi"):
        dirs = [_front_dir(rng)]
        if kind == "multi":
            for _ in range(int(rng.integers(1, 3))):
                while True:
                    d = _front_dir(rng)
                    if all(d @ e < math.cos(math.radians(40)) for e in dirs):
                        break
                dirs.append(d)
        rgb = [_rand_colour(rng)] + [rng.uniform(0.3, 1.0) * _rand_colour(rng) for _ in dirs[1:]]
        amb = rng.uniform(0.05, 0.35)
        return (np.concatenate([np.array(dirs), sky]),
                np.concatenate([np.array(rgb), np.full((_SKY, 3), amb * sky_w) * _rand_colour(rng, 0.15)]))
    # environment: smooth, non-negative, coloured
    w = np.zeros((_SKY, 3))
    for _ in range(int(rng.integers(2, 4))):
        mu = rng.normal(size=3)
        mu /= np.linalg.norm(mu)
        kappa = rng.uniform(1.0, 4.0)
        w += rng.uniform(0.3, 1.0) * np.exp(kappa * (sky @ mu - 1.0))[:, None] * _rand_colour(rng, 0.4)
    up = rng.uniform(0.0, 0.6)
    w += (0.15 + up * 0.5 * (1 + sky[:, 1]))[:, None] * _rand_colour(rng, 0.2)
    w *= sky_w * 2.0
    dirs, rgb = sky, w
    if rng.random() < 0.5:
        dirs = np.concatenate([sky, _front_dir(rng)[None]])
        rgb = np.concatenate([w, rng.uniform(0.1, 0.4) * _rand_colour(rng)[None]])
    return dirs, rgb


def render_scene_set(n_per_kind: int = 40, identities: int = 4, seed: int = 0, progress: bool = True) -> SceneSet:
    """Render ``n_per_kind`` scenes of every kind over ``identities`` faces (the SFM mean + random ones).

    Needs EGL (``PYOPENGL_PLATFORM=egl``) and the Surrey Face Model. A face FaceMesh cannot find on its frontally
    lit render is skipped (said on stderr).
    """
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import sys

    from tqdm import tqdm

    from facelight_torch.face.landmarks import FaceLandmarker
    from facelight_torch.face.tracking import _offscreen
    from facelight_torch.synth.facemodel import FaceModel

    t0 = time.time()
    rng = np.random.default_rng(seed)
    fm = FaceModel.load()
    r = _offscreen(_SIZE, _SIZE)
    rigs = []
    lmk = FaceLandmarker(static_image_mode=True)
    try:
        for k in range(identities):
            v = fm.mean if k == 0 else fm.sample(rng, sigma=1.0)
            rig = _FaceRig(v, fm.triangles, r)
            ref = rig.render(np.array([[0.0, 0.2, 1.0]]) / math.hypot(0.2, 1.0), np.full((1, 3), 1.0))
            ref += 0.3 * rig.render(_sky_dirs(), np.full((_SKY, 3), 4.0 / _SKY))
            img = _camera(ref)
            lm = lmk.detect(img)
            if lm is None:
                print(f"lightscore: identity {k}: FaceMesh found no face on its frontal render; skipped",
                      file=sys.stderr)
                continue
            rigs.append((rig, lm))
    finally:
        lmk.close()
    if not rigs:
        from facelight_torch.errors import FacelightError

        raise FacelightError("lightscore: FaceMesh found none of the rendered faces")
    out = SceneSet()
    total = n_per_kind * len(KINDS)
    bar = tqdm(total=total, desc="lightscore renders", disable=not progress)
    for kind in KINDS:
        for i in range(n_per_kind):
            rig, lm = rigs[i % len(rigs)]
            dirs, rgb = _scene_lights(kind, rng)
            out.scenes.append(RenderedScene(kind, _camera(rig.render(dirs, rgb)), lm, dirs, rgb))
            bar.update(1)
    bar.close()
    out.seconds = time.time() - t0
    return out


def _camera(linear_rgb: np.ndarray, peak: float = 0.85) -> np.ndarray:
    """Auto exposure (99.5th percentile of the lit pixels at ``peak``), linear 8-bit, BGR."""
    lum = linear_rgb @ LUMA.astype(np.float32)
    lit = lum[lum > 0]
    ref = float(np.percentile(lit, 99.5)) if len(lit) else 1.0
    img = np.clip(linear_rgb * (peak / max(ref, 1e-9)), 0.0, 1.0)
    return np.ascontiguousarray((img * 255.0 + 0.5).astype(np.uint8)[:, :, ::-1])


def _objects() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    from facelight_torch.render.assets import ASSET_NAMES
    from facelight_torch.render.compositor import load_asset

    objs = {}
    for name in ASSET_NAMES:
        a = load_asset(name, prefer_baked=True)
        objs[name] = (np.asarray(a.transfer(degree=2), np.float64), np.asarray(a.normals, np.float64))
    return objs


def camera_frame_estimate(est) -> tuple[np.ndarray, np.ndarray]:
    """``(sh (C, K), direction (3,))`` of an estimate (head frame) turned into the camera frame of the renders
    (head pose ``head_pose(I)``: the SFM mesh is placed unrotated): ``sh @ D(R_head)``, ``R_head @ direction``."""
    from facelight_torch.face.head_frame import head_pose
    from facelight_torch.light.sh_numpy import degree_of, sh_rotation_np

    R = head_pose(np.eye(3))
    sh = np.asarray(est.sh, np.float64)
    return sh @ sh_rotation_np(R, degree_of(sh.shape[-1])), R @ np.asarray(est.direction, np.float64)


def _angle(d: np.ndarray, dirs: np.ndarray, rgb: np.ndarray) -> float:
    from facelight_torch.light.sh import sh_basis_np

    E = (rgb @ LUMA) @ sh_basis_np(dirs, 1)
    v = E[[3, 1, 2]]
    v = v / np.linalg.norm(v)
    return float(angle_deg(d, v)) if d.any() else 90.0


def score_solvers(model, scenes: SceneSet, solvers: dict[str, dict], time_it: bool = True) -> dict:
    """For every solver (name -> estimator settings overrides) and scene kind: mean relative RMS irradiance
    error on the sphere and on each object, colour error, dominant-direction error, flagged count, how often
    each model was chosen, and the median microseconds per estimate (numpy, colour, under whatever load)."""
    scorer = LightScorer(objects=_objects())
    res: dict = {}
    for sname, kw in solvers.items():
        m = model.with_settings(**kw)
        est = m.estimator
        per_kind: dict = {}
        samples = [(sc, m._sample_fast(sc.image, sc.landmarks)[:, ::-1].astype(np.float64)) for sc in scenes.scenes]
        times = []
        for kind in KINDS:
            rows, angles, chosen, flagged = [], [], Counter(), 0
            for sc, v in samples:
                if sc.kind != kind:
                    continue
                t = time.perf_counter()
                r = est.estimate(v)
                times.append(time.perf_counter() - t)
                if not r.usable:
                    flagged += 1
                    continue
                sh, d = camera_frame_estimate(r)
                rows.append(scorer.score(sh, sc.dirs, sc.rgb))
                angles.append(_angle(d, sc.dirs, sc.rgb))
                chosen[r.model] += 1
            s = summarise(rows)
            s.pop("scale", None)
            s["direction_deg"] = float(np.mean(angles)) if angles else float("nan")
            s["flagged"] = flagged
            s["chose"] = dict(chosen)
            per_kind[kind] = s
        per_kind["us_per_estimate"] = float(np.median(times) * 1e6) if times else float("nan")
        res[sname] = per_kind
    return res


def scores_markdown(res: dict, scenes: SceneSet, model_name: str = "") -> str:
    """The table of :func:`score_solvers` (one row per solver, per scene kind: direction deg / sphere irradiance
    rel. RMS / object irradiance rel. RMS (mean over objects) / colour deg)."""
    n = Counter(s.kind for s in scenes.scenes)
    lines = ["# Whole-light scores (independent pyrender set)", "",
             f"Plain pyrender, default material, {sum(n.values())} scenes "
             f"({', '.join(f'{k} {n[k]}' for k in KINDS)}), see `facelight_torch/apps/lightscore.py`"
             + (f"; model `{model_name}`" if model_name else "") + ". Cells: dominant-direction error deg / "
             "relative RMS irradiance error on the camera-facing half sphere / the same on the PRT of the shipped "
             "objects (mean of nose, glasses, cap) / colour error deg. Irradiance after the best single scale "
             "(albedo and exposure are unknown to a face-based estimate).", "",
             "| solver | " + " | ".join(KINDS) + " | us per estimate | auto chose (environment) |",
             "|---|" + "---:|" * len(KINDS) + "---:|---|"]
    for sname, r in res.items():
        cells = []
        for k in KINDS:
            s = r[k]
            obj = np.nanmean([v for key, v in s.items() if key.endswith("_rel_rms") and key != "sphere_rel_rms"])
            cells.append(f"{s['direction_deg']:.1f} / {s['sphere_rel_rms']:.3f} / {obj:.3f} / {s['colour_deg']:.1f}")
        tot = max(sum(r["environment"]["chose"].values()), 1)
        ch = ", ".join(f"{k} {100 * v / tot:.0f}%" for k, v in sorted(r["environment"]["chose"].items())) \
            if sname.startswith("auto") else ""
        lines.append(f"| {sname} | " + " | ".join(cells) + f" | {r['us_per_estimate']:.0f} | {ch} |")
    return "\n".join(lines) + "\n"


def auto_confusion(model, scenes: SceneSet) -> dict:
    """Where ``auto`` wins and loses against ``single``, per scene kind: for every usable scene the sphere
    irradiance error of the single light (``e1``), of the broad light alone (``eb``, the model's
    ``choice_broad_model`` as a solver) and of ``auto``, and whether ``auto`` switched. A switch *helps* when the
    broad light's error is below the single light's; an unswitched scene is *missed* when it would have helped.

    Returns ``{kind: {n, single, auto, broad, oracle (the better of the two per scene), switched_helps,
    switched_hurts, hurts_cost, missed, missed_cost, kept}}`` (errors: means over the kind's scenes; costs: the
    mean error they add, over all the kind's scenes)."""
    scorer = LightScorer()
    m1 = model.with_settings(solver="single")
    mb = model.with_settings(solver=model.settings.choice_broad_model)
    ma = model.with_settings(solver="auto")
    out: dict = {}
    for kind in KINDS:
        rows = []
        for sc in scenes.scenes:
            if sc.kind != kind:
                continue
            v = m1._sample_fast(sc.image, sc.landmarks)[:, ::-1].astype(np.float64)
            r1, rb, ra = m1.estimator.estimate(v), mb.estimator.estimate(v), ma.estimator.estimate(v)
            if not (r1.usable and rb.usable and ra.usable):
                continue
            rows.append([scorer.score(camera_frame_estimate(r)[0], sc.dirs, sc.rgb)["sphere_rel_rms"]
                         for r in (r1, rb, ra)]
                        + [ra.model != "single"])
        if not rows:
            continue
        a = np.array(rows, np.float64)
        e1, eb, ea, sw = a[:, 0], a[:, 1], a[:, 2], a[:, 3] > 0
        helps = eb < e1
        n = len(a)
        out[kind] = {"n": n, "single": float(e1.mean()), "auto": float(ea.mean()), "broad": float(eb.mean()),
                     "oracle": float(np.minimum(e1, eb).mean()),
                     "switched_helps": int((sw & helps).sum()), "switched_hurts": int((sw & ~helps).sum()),
                     "hurts_cost": float(np.sum((eb - e1)[sw & ~helps]) / n), "missed": int((~sw & helps).sum()),
                     "missed_cost": float(np.sum((e1 - eb)[~sw & helps]) / n), "kept": int((~sw & ~helps).sum())}
    return out


def confusion_markdown(conf: dict, seed: int | None = None) -> str:
    """One table row per scene kind of :func:`auto_confusion` (changes relative to ``single``, %)."""
    pc = lambda x, b: f"{100 * (x / b - 1):+.1f} %"  # noqa: E731
    lines = ["| seed | kind | n | single | auto | broad light alone | oracle | switched: helps / hurts (cost) | "
             "not switched: missed (cost) / right |", "|---|---|---:|---:|---:|---:|---:|---|---|"]
    for kind, c in conf.items():
        b = c["single"]
        lines.append(f"| {'' if seed is None else seed} | {kind} | {c['n']} | {b:.3f} | {pc(c['auto'], b)} | "
                     f"{pc(c['broad'], b)} | {pc(c['oracle'], b)} | {c['switched_helps']} / {c['switched_hurts']} "
                     f"({100 * c['hurts_cost'] / b:+.1f} pts) | {c['missed']} ({100 * c['missed_cost'] / b:+.1f} pts) "
                     f"/ {c['kept']} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from facelight_torch.light.model import FaceLightModel, default_model_path

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", default=None, help="model file (default: the bundled default)")
    p.add_argument("--scenes", type=int, default=40, help="scenes per kind")
    p.add_argument("--identities", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--solvers", default="single,double,sh2,ridge,nonneg,auto")
    p.add_argument("--confusion", action="store_true",
                   help="also print where auto wins and loses against single per scene kind (auto_confusion)")
    a = p.parse_args(argv)
    from facelight_torch.errors import FacelightError

    path = a.model or default_model_path()
    try:  # a bad model file is reported before anything is rendered, in one line
        model = FaceLightModel.load(path)
        scenes = render_scene_set(a.scenes, a.identities, a.seed)
        if a.confusion:
            print(confusion_markdown(auto_confusion(model, scenes), a.seed))
        solvers = {s: {"solver": s} for s in a.solvers.split(",")}
        res = score_solvers(model, scenes, solvers)
    except FacelightError as e:
        print(f"lightscore: error: {e}", file=sys.stderr)
        return 2
    print(scores_markdown(res, scenes, str(path)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
