"""``facelight evaluate poses --out DIR``: camera-frame light-direction error under head pose, on renders made by
an independent, deliberately plain path.

The renderer here is not the project's: plain pyrender with its **default material** (no material given), one
``DirectionalLight`` fixed in the **camera** frame plus pyrender's uniform ambient, no texture, no gamma, no
noise; the faces are the SFM mean and SFM identities drawn from a seed no training set uses (the bundled default
model has never seen a synthetic face). The head turns over a yaw x pitch grid (head frame,
:mod:`facelight_torch.face.head_frame`), the lights stay put in the camera frame, at directions off the Yale B
grid. Each image goes through the run-time path: :class:`~facelight_torch.face.tracking.HeadTracker` (tracking
mode, three updates of the same frame, as a still head in a video), ``model.estimate_image`` (light in the head frame),
``E_camera = rotate_sh(E_head, R_tracked)``.

Reported (``DIR/poses.json``, ``DIR/poses.md``, printed): mean / median camera-frame direction error by |yaw|
bin and by |pitch| bin; beside it the error of the head-frame estimate taken as camera-frame (what the loop
reported before the light was rotated) and against the head-frame truth; and the head-pose error (angle between
the tracked and the true head rotation). ``DIR/examples.png`` shows a few renders.

``--shadows``: the light casts shadows (pyrender's directional shadow map, which leaves some speckle on lit
surfaces); by default pyrender's directional light casts none, so the faces have attached shading only.

Example:
    facelight evaluate poses --out runs/poses            # 7 yaws x 3 pitches x 5 lights x 1 face = 105 images
    facelight evaluate poses --out runs/poses --identities 3 [--shadows]
"""
from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import numpy as np

from facelight_torch.camera import directional_light_pose, rotation_angle_deg
from facelight_torch.errors import InputError
from facelight_torch.light.core import angle_deg

__all__ = ["POSE_YAWS", "POSE_PITCHES", "POSE_LIGHTS", "PlainScene", "evaluate_poses", "print_poses"]

POSE_YAWS = (-45.0, -30.0, -15.0, 0.0, 15.0, 30.0, 45.0)
POSE_PITCHES = (-15.0, 0.0, 15.0)
# (azimuth, elevation) deg in the Yale convention (sh.azel_to_direction), fixed in the camera frame; off the
# Yale B grid (multiples of 5 / 10 deg)
POSE_LIGHTS = ((0.0, 0.0), (23.0, 17.0), (-38.0, 8.0), (52.0, -7.0), (-14.0, 41.0))
IDENTITY_SEED = 90210  # not a seed of any configs/synthetic*.yaml set (0, 1, 100, 200)
PYRENDER_GAMMA = 2.2  # pyrender's mesh shader writes pow(colour, 1 / 2.2)


class PlainScene:
    """One face in a plain pyrender scene: pyrender's default material (no material given), one directional
    light plus uniform ambient, a pinhole camera of the renderer's size and focal ``focal``.

    Example:
        >>> import pyrender
        >>> renderer = pyrender.OffscreenRenderer(640, 480)
        >>> sc = PlainScene(renderer, fm.mean, fm.triangles, focal=640.0)
        >>> bgr = sc.render(np.eye(3), np.array([0, 0, -600.]), light_dir=np.array([0, 0, 1.]))
        >>> bgr.shape
        (480, 640, 3)
        >>> from facelight_torch.render.compositor import release_offscreen
        >>> release_offscreen(renderer)          # not renderer.delete(): that ends EGL for every renderer
    """

    def __init__(self, renderer, vertices: np.ndarray, triangles: np.ndarray, focal: float,
                 ambient: float = 0.15, intensity: float = 5.0, shadows: bool = False) -> None:
        import pyrender
        import trimesh

        W, H = renderer.viewport_width, renderer.viewport_height
        self.renderer = renderer
        # pyrender's directional light casts no shadow unless asked (its shadow map): ``shadows`` asks
        self.flags = pyrender.RenderFlags.SHADOWS_DIRECTIONAL if shadows else pyrender.RenderFlags.NONE
        self.scene = pyrender.Scene(bg_color=[0.1, 0.1, 0.1, 1.0], ambient_light=[ambient] * 3)
        self.mesh = self.scene.add(pyrender.Mesh.from_trimesh(trimesh.Trimesh(vertices, triangles, process=False),
                                                              smooth=True))
        self.scene.add(pyrender.IntrinsicsCamera(focal, focal, W / 2.0, H / 2.0, znear=5.0, zfar=1e4))
        self.light = self.scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=intensity))

    def render(self, rotation_sfm: np.ndarray, translation: np.ndarray, light_dir: np.ndarray) -> np.ndarray:
        """BGR uint8 (H, W, 3); ``rotation_sfm`` places the SFM-frame mesh, the light comes from ``light_dir``
        (camera frame)."""
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = rotation_sfm, translation
        self.scene.set_pose(self.mesh, pose)
        self.scene.set_pose(self.light, directional_light_pose(light_dir))
        colour, _ = self.renderer.render(self.scene, flags=self.flags)
        return np.ascontiguousarray(colour[:, :, ::-1])


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na < 1e-12 or nb < 1e-12:
        return float("nan")
    return float(angle_deg(a / na, b / nb))


def evaluate_poses(model, identities: int = 1, yaws=POSE_YAWS, pitches=POSE_PITCHES, lights=POSE_LIGHTS,
                   size: tuple[int, int] = (640, 480), distance: float = 600.0, progress: bool = True,
                   examples: list | None = None, visibility: bool = False, min_cos: float | None = None,
                   shadows: bool = False) -> dict:
    """Render the grid and estimate; returns ``{"rows": [...], "by_yaw": ..., "by_pitch": ..., ...}``.

    ``yaws``, ``pitches``: head angles in degrees; ``lights``: (M, 2) light (azimuth, elevation) in degrees
    (Yale convention, camera frame).

    ``identities`` = 1: the SFM mean only; n > 1: the mean plus n - 1 identities drawn from
    :data:`IDENTITY_SEED`. Each row: yaw, pitch, light, identity, tracked (bool), ``err_cam`` (camera-frame
    estimate vs camera-frame truth), ``err_old`` (head-frame estimate vs camera-frame truth), ``err_head``
    (head-frame estimate vs head-frame truth), ``pose_err`` (deg).
    """
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyrender

    import cv2

    from facelight_torch.apps.video import gamma_lut, model_gamma
    from facelight_torch.face.head_frame import sfm_pose
    from facelight_torch.face.tracking import HeadTracker, rotation_from_euler
    from facelight_torch.light.sh import azel_to_direction, rotate_sh_np
    from facelight_torch.light.temporal import direction_of
    from facelight_torch.light.view_set import estimate_at_pose
    from facelight_torch.synth.facemodel import FaceModel

    if identities < 1:
        raise InputError(f"--identities must be >= 1, got {identities}")
    fm = FaceModel.load()
    rng = np.random.default_rng(np.random.SeedSequence(IDENTITY_SEED))
    faces = [fm.mean] + [fm.sample(rng) for _ in range(identities - 1)]
    W, H = size
    renderer = pyrender.OffscreenRenderer(W, H)
    focal = float(max(W, H))
    lut = gamma_lut(PYRENDER_GAMMA, model_gamma(model))
    grid = [(i, y, p, l) for i in range(len(faces)) for y in yaws for p in pitches for l in lights]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(grid), unit="image", desc="evaluate poses", file=sys.stderr, dynamic_ncols=True)
    rows = []
    scene, scene_id = None, -1
    tracker = HeadTracker()
    vis = None
    if visibility and getattr(getattr(model, "positions", None), "frame", None) == "landmarks":
        from facelight_torch.face.visibility import PositionVisibility

        vis = PositionVisibility(model.positions, tracker.template,
                                 **({} if min_cos is None else {"min_cos": min_cos, "full_cos": min_cos + 0.2}))
    try:
        for i, yaw, pitch, (az, el) in grid:
            R_true = rotation_from_euler(yaw, pitch)
            d_cam = azel_to_direction(float(az), float(el)).numpy().astype(np.float64)
            t = np.array([0.0, 0.0, -distance])
            if scene is None or scene_id != i:
                scene, scene_id = PlainScene(renderer, faces[i], fm.triangles, focal, shadows=shadows), i
            img = scene.render(sfm_pose(R_true), t, d_cam)
            if lut is not None:  # pyrender writes linear ** (1 / 2.2); the model wants its own gamma
                img = cv2.LUT(img, lut)
            row = dict(identity=i, yaw=yaw, pitch=pitch, azimuth=az, elevation=el, tracked=False, usable=False)
            for _ in range(3):  # a still head in a video: FaceMesh's tracking ROI settles on it
                res = tracker.update(img)
            if res is not None:
                row["tracked"] = True
                row["pose_err"] = rotation_angle_deg(res.rotation @ R_true.T)
                keep = vis.mask(res.rotation, res.translation, res.landmarks) if vis is not None else None
                est = estimate_at_pose(model, img, res.landmarks, res.rotation, visible=keep)
                if est.usable:
                    sh_head = np.asarray(est.sh, np.float64)
                    d_head_est = direction_of(_rgb9(sh_head))
                    d_cam_est = direction_of(_rgb9(rotate_sh_np(sh_head, res.rotation)))
                    row.update(usable=True, err_cam=_angle(d_cam_est, d_cam), err_old=_angle(d_head_est, d_cam),
                               err_head=_angle(d_head_est, R_true.T @ d_cam),
                               elev_bias=_elevation(d_cam_est) - _elevation(d_cam),
                               visible=int(keep.sum()) if keep is not None else None)
            rows.append(row)
            ex_az = lights[min(1, len(lights) - 1)][0]  # the examples: the second light (the only one of a 1-light grid)
            if examples is not None and len(examples) < 8 and az == ex_az and pitch == 0.0 and i == 0:
                examples.append(img)
            if bar is not None:
                bar.update(1)
    finally:
        tracker.close()
        if bar is not None:
            bar.close()
        from facelight_torch.render.compositor import release_offscreen

        release_offscreen(renderer)
    return _summarise_rows(rows)


def _elevation(d: np.ndarray) -> float:
    return math.degrees(math.asin(float(np.clip(d[1] / max(np.linalg.norm(d), 1e-12), -1.0, 1.0))))


def _rgb9(sh: np.ndarray) -> np.ndarray:
    s = np.asarray(sh, np.float64)
    s = s if s.shape[0] == 3 else np.repeat(s[:1], 3, axis=0)
    out = np.zeros((3, 9))
    k = min(9, s.shape[1])
    out[:, :k] = s[:, :k]
    return out


def _stats(v: list[float]) -> dict:
    a = np.asarray([x for x in v if x is not None and math.isfinite(x)], np.float64)
    if len(a) == 0:
        return {"n": 0, "mean": None, "median": None}
    return {"n": int(len(a)), "mean": float(a.mean()), "median": float(np.median(a))}


def _summarise_rows(rows: list[dict]) -> dict:
    def by(key: str) -> dict:
        out = {}
        for b in sorted({abs(r[key]) for r in rows}):
            sel = [r for r in rows if abs(r[key]) == b]
            ok = [r for r in sel if r["usable"]]
            out[f"{b:g}"] = {"images": len(sel), "tracked": sum(r["tracked"] for r in sel), "usable": len(ok),
                             "err_cam": _stats([r["err_cam"] for r in ok]),
                             "err_old": _stats([r["err_old"] for r in ok]),
                             "err_head": _stats([r["err_head"] for r in ok]),
                             "elev_bias": _stats([r["elev_bias"] for r in ok]),
                             "pose_err": _stats([r.get("pose_err") for r in sel if r["tracked"]])}
        return out

    for r in rows:  # JSON has no NaN
        for k, v in r.items():
            if isinstance(v, float) and not math.isfinite(v):
                r[k] = None
    ok = [r for r in rows if r["usable"]]
    res = {"rows": rows, "by_yaw": by("yaw"), "by_pitch": by("pitch"),
           "all": {"images": len(rows), "usable": len(ok), "err_cam": _stats([r["err_cam"] for r in ok]),
                   "err_old": _stats([r["err_old"] for r in ok])}}
    y0, y45 = res["by_yaw"].get("0"), res["by_yaw"].get("45")
    if y0 and y45 and y0["err_cam"]["mean"] and y45["err_cam"]["mean"] is not None:
        res["targets"] = {"yaw45_mean_deg": y45["err_cam"]["mean"],
                          "yaw45_over_yaw0": y45["err_cam"]["mean"] / y0["err_cam"]["mean"],
                          "met": bool(y45["err_cam"]["mean"] <= 12.0
                                      and y45["err_cam"]["mean"] <= 1.3 * y0["err_cam"]["mean"])}
    return res


def _fmt(s: dict) -> str:
    return "-" if s["mean"] is None else f"{s['mean']:.1f} / {s['median']:.1f}"


def print_poses(res: dict, file=sys.stdout) -> str:
    """Markdown tables of :func:`evaluate_poses`' result (also printed to ``file``)."""
    lines = []
    for key, name in (("by_yaw", "|yaw|"), ("by_pitch", "|pitch|")):
        lines += [f"| {name} deg | images | usable | camera-frame error mean / median deg | head-frame estimate "
                  "taken as camera (old) | head-frame error | camera-frame elevation bias | head-pose error deg |",
                  "|---:|---:|---:|---|---|---|---|---|"]
        for b, v in res[key].items():
            eb = v["elev_bias"]["mean"]
            lines.append(f"| {b} | {v['images']} | {v['usable']} | {_fmt(v['err_cam'])} | {_fmt(v['err_old'])} | "
                         f"{_fmt(v['err_head'])} | {'-' if eb is None else f'{eb:+.1f}'} | {_fmt(v['pose_err'])} |")
        lines.append("")
    a = res["all"]
    lines.append(f"all: {a['usable']} of {a['images']} usable; camera-frame error {_fmt(a['err_cam'])} deg "
                 f"(old: {_fmt(a['err_old'])})")
    if "targets" in res:
        t = res["targets"]
        lines.append(f"target |yaw| 45 <= 12 deg and <= 1.3 x |yaw| 0: {t['yaw45_mean_deg']:.1f} deg, "
                     f"{t['yaw45_over_yaw0']:.2f} x -> {'met' if t['met'] else 'MISSED'}")
    text = "\n".join(lines)
    print(text, file=file)
    return text


def run(args) -> int:
    """``facelight evaluate poses`` (called from :mod:`facelight_torch.apps.evaluate`)."""
    from facelight_torch.light.core import load_model
    from facelight_torch.atomic import atomic_path, ensure_writable_dir, write_json

    if not args.out:
        raise InputError("evaluate poses needs --out DIR")
    out = ensure_writable_dir(args.out)
    model = load_model(args.model)
    ex: list = []
    res = evaluate_poses(model, identities=args.identities, progress=not args.quiet, examples=ex,
                         visibility=args.visibility, shadows=args.shadows)
    res["visibility"], res["shadows"] = args.visibility, args.shadows
    res["model_path"] = str(args.model) if args.model else "bundled default"
    text = print_poses(res)
    write_json(out / "poses.json", res)
    with atomic_path(out / "poses.md") as tmp:
        Path(tmp).write_text("# facelight evaluate poses\n\n" + text + "\n", encoding="utf-8")
    if ex:
        import cv2

        small = [cv2.resize(e, (e.shape[1] // 2, e.shape[0] // 2)) for e in ex]
        with atomic_path(out / "examples.png") as tmp:
            ok, buf = cv2.imencode(".png", np.concatenate(small, axis=1))
            Path(tmp).write_bytes(buf.tobytes())
    print(f"wrote {out / 'poses.json'}, {out / 'poses.md'}")
    return 0
