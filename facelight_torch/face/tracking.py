"""Head tracking: MediaPipe FaceMesh landmarks + 6-DoF head pose by PnP against a 468-point template in the SFM
head frame (mm), so that the assets and the head proxy of :mod:`facelight_torch.render.assets` line up with the face.

Frames and conventions
----------------------
* Head frame: the calibrated head frame of :mod:`facelight_torch.face.head_frame` (the Surrey Face Model frame,
  mm, x = the face's left, y = up, z = out of the face, pitched so that a real frontal face reads ``R = I``).
  The template file is in the SFM frame; the tracker fits its head-frame copy, so ``rotation`` is head ->
  camera; the SFM-frame pose of the same placement (for the assets) is ``head_frame.sfm_pose(rotation)``.
* Camera frame (as everywhere in facelight): x = image right, y = **up**, z = **toward the viewer**, so points in
  front of the camera have z < 0 (the OpenGL / pyrender camera). OpenCV's camera (y down, z forward) is
  ``F @ ours`` with ``F = diag(1, -1, -1)``; the PnP result ``(R_cv, t_cv)`` is converted as
  ``R = F R_cv``, ``t = F t_cv`` (``F`` is its own inverse and a proper rotation, so ``R`` stays one).
* ``TrackResult.rotation`` R and ``translation`` t map head to camera: ``X_cam = R @ X_head + t``.
* Pinhole camera and head-pose angles: :mod:`facelight_torch.camera` (the one camera model; pixel origin at the
  image's top-left corner; ``R = Rz(roll) Ry(yaw) Rx(pitch)``).

Template: ``facelight_torch/data/facemesh_template.npz`` holds ``points`` (468, 3) float32 (mm, SFM frame), the
points the tracker fits: **MediaPipe's canonical face model** (``data/mediapipe_canonical_face_model.obj``, the
468 vertices in FaceMesh order, a face built from real faces; Apache-2.0, ``data/LICENSE-mediapipe.txt``)
placed on the SFM mean by a similarity fit (Umeyama, scale + rotation + translation, over :data:`PNP_LANDMARKS`)
to ``mean_face`` (468, 3): the FaceMesh landmarks ray-cast onto the SFM mean face (render the mean face with
pyrender (EGL) from a few views, detect FaceMesh on each render, cast the ray through every landmark onto the mesh
and take the per-landmark median of the hits over the views where the surface faces the camera). Both are made by
:func:`build_template` (``python -m facelight_torch.face.tracking --build-template``). Why the canonical shape:
the SFM-mean template read real frontal faces (``yaleB-poses`` P00) at pitch -15.4 deg but SFM renders at their
true pose, so no one head frame fitted both; the canonical shape reads P00 at -6.3 deg, and after the head-frame
calibration (:mod:`facelight_torch.face.head_frame`) the plain-pyrender SFM renders of ``facelight evaluate
poses`` at a few degrees (see the README, "Light in the right frame").

Measurement (a benchmark command, not a test): ``python -m facelight_torch.face.tracking --measure`` runs the
tracker beside bare FaceMesh on the real studio clip and on versions of it it makes (:data:`VIDEO_VARIANTS`:
letterboxed, padded, downscaled, portrait, small faces at 640x360 and 1920x1080) and prints face found, ms/frame
and pose jitter per variant (:func:`measure_video`), then the pose on ``yaleB-poses`` (:func:`measure_poses`).

Example:
    >>> tracker = HeadTracker()
    >>> res = tracker.update(frame_bgr)             # TrackResult or None
    >>> res.rotation.shape, res.translation.shape    # (3, 3) head -> camera, (3,) mm
    ((3, 3), (3,))
    >>> tracker.close()
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from facelight_torch.camera import (Camera, directional_light_pose, euler_angles, rotation_angle_deg,
                                    rotation_from_euler)
from facelight_torch.errors import InputError, ModelFileError
from facelight_torch.face.finder import RESIDUAL_MAX, FaceFinder
from facelight_torch.face.head_frame import head_from_sfm, head_pose, sfm_pose
from facelight_torch.face.landmarks import FACE_OVAL, NUM_LANDMARKS, FaceLandmarker, check_image
from facelight_torch.paths import DATA_DIR

__all__ = [
    "Camera",
    "TrackResult",
    "HeadTracker",
    "TEMPLATE_PATH",
    "load_template",
    "load_canonical_face",
    "fit_canonical_template",
    "build_template",
    "solve_pose",
    "render_mean_face",
    "pose_matrix",
    "euler_angles",
    "CV_FLIP",
    "FACE_OVAL",
    "PNP_LANDMARKS",
    "rotation_from_euler",
    "tracker_template",
    "measure_video",
    "measure_poses",
    "video_variant",
    "VIDEO_VARIANTS",
]

TEMPLATE_PATH = DATA_DIR / "facemesh_template.npz"
CANONICAL_PATH = DATA_DIR / "mediapipe_canonical_face_model.obj"  # MediaPipe's canonical face model (Apache-2.0)
CV_FLIP = np.diag([1.0, -1.0, -1.0])  # ours <-> OpenCV camera axes
# FaceMesh's face-oval landmarks sit on the silhouette, which moves over the face with the view, so they are left
# out of the PnP by default (on renders of the mean face they have 7 px mean residual against 1.1 px for the rest).
PNP_LANDMARKS = np.setdiff1d(np.arange(NUM_LANDMARKS), FACE_OVAL)


@dataclass
class TrackResult:
    """One tracked frame.

    Attributes:
        landmarks: (468, 2) float32 pixel x, y.
        rotation: (3, 3) float64 head -> camera (camera frame y up, z toward the viewer).
        translation: (3,) float64 mm, head origin in the camera frame.
        reprojection_error_px: RMS distance between the landmarks and the projected template.
        camera: the camera model used.
    """

    landmarks: np.ndarray
    rotation: np.ndarray
    translation: np.ndarray
    reprojection_error_px: float
    camera: Camera


def pose_matrix(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """(4, 4) homogeneous head -> camera matrix of a rotation (3, 3) and a translation (3,) (mm);
    :class:`~facelight_torch.errors.InputError` for other shapes.

    Example:
        >>> pose_matrix(np.eye(3), np.array([0.0, 0.0, -500.0]))[:, 3]
        array([   0.,    0., -500.,    1.])
    """
    if np.shape(rotation) != (3, 3) or np.size(translation) != 3:
        raise InputError(f"pose needs rotation (3, 3) and translation (3,), got {np.shape(rotation)} and "
                         f"{np.shape(translation)}")
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = translation
    return m


# ----------------------------------------------------------------------------------------------------------------
# template


@lru_cache(maxsize=8)
def _load_template_cached(path: str, key: str = "points") -> np.ndarray:
    p = Path(path)
    if not p.is_file():
        raise ModelFileError(f"{p}: FaceMesh template not found; regenerate it with "
                             "`python -m facelight_torch.face.tracking --build-template` (needs the SFM)")
    try:
        with np.load(p, allow_pickle=False) as z:
            pts = np.asarray(z[key], np.float32)
    except (OSError, ValueError, KeyError) as e:
        raise ModelFileError(f"{p}: cannot read the FaceMesh template ({e}); regenerate it with "
                             "`python -m facelight_torch.face.tracking --build-template`") from None
    if pts.shape != (NUM_LANDMARKS, 3) or not np.all(np.isfinite(pts)):
        raise ModelFileError(f"{p}: template must be ({NUM_LANDMARKS}, 3) finite points, got {pts.shape}")
    pts.setflags(write=False)
    return pts


def load_template(path: str | os.PathLike | None = None, key: str = "points") -> np.ndarray:
    """The 468-point FaceMesh template (468, 3) float32 in the SFM frame (mm), read-only: ``key="points"`` the
    tracker's (the canonical face placed on the SFM mean), ``key="mean_face"`` the landmarks ray-cast onto the
    SFM mean face (the coarse occluder of the compositor).

    Example:
        >>> t = load_template()
        >>> t.shape, t.dtype, t.flags.writeable
        ((468, 3), dtype('float32'), False)
    """
    if key not in ("points", "mean_face"):
        raise InputError(f"template key must be 'points' or 'mean_face', got {key!r}")
    return _load_template_cached(str(Path(path) if path is not None else TEMPLATE_PATH), key)


def load_canonical_face(path: str | os.PathLike | None = None) -> np.ndarray:
    """MediaPipe's canonical face model (468, 3) float64 in mm (the OBJ is in cm; x = the face's left, y = up,
    z = out of the face, FaceMesh landmark order).

    Example:
        >>> p = load_canonical_face()
        >>> p.shape, bool(abs(p[1, 0]) < 1e-9 and p[33, 0] < 0 < p[263, 0])   # nose tip on the midline
        ((468, 3), True)
    """
    p = Path(path) if path is not None else CANONICAL_PATH
    try:
        rows = [line.split()[1:4] for line in p.read_text().splitlines() if line.startswith("v ")]
        pts = 10.0 * np.asarray(rows, np.float64)
    except (OSError, ValueError) as e:
        raise ModelFileError(f"{p}: cannot read the canonical face model ({e})") from None
    if pts.shape != (NUM_LANDMARKS, 3) or not np.all(np.isfinite(pts)):
        raise ModelFileError(f"{p}: canonical face model must have {NUM_LANDMARKS} vertices, got {pts.shape}")
    return pts


def fit_canonical_template(mean_face: np.ndarray, canonical: np.ndarray | None = None,
                           landmarks: np.ndarray | None = None) -> tuple[np.ndarray, dict]:
    """The canonical face (468, 3) placed on the SFM mean: the similarity (scale, rotation, translation) that
    best maps ``canonical[landmarks]`` onto ``mean_face[landmarks]`` (least squares, Umeyama), applied to all 468
    points. Returns (points (468, 3) float64 mm, SFM frame; info dict: ``scale``, ``euler_deg`` of the rotation,
    ``rms_mm`` residual over ``landmarks``). Default landmarks: :data:`PNP_LANDMARKS`.

    Example:
        >>> c = load_canonical_face()
        >>> pts, info = fit_canonical_template(0.5 * c + [0.0, 0.0, -60.0])     # a smaller, shifted copy
        >>> round(info["scale"], 6), info["rms_mm"] < 1e-9, bool(np.allclose(pts, 0.5 * c + [0, 0, -60]))
        (0.5, True, True)
    """
    src = load_canonical_face() if canonical is None else np.asarray(canonical, np.float64)
    dst = np.asarray(mean_face, np.float64)
    if src.shape != (NUM_LANDMARKS, 3) or dst.shape != (NUM_LANDMARKS, 3):
        raise InputError(f"canonical and mean_face must be ({NUM_LANDMARKS}, 3), got {src.shape}, {dst.shape}")
    idx = PNP_LANDMARKS if landmarks is None else np.asarray(landmarks, np.int64)
    s, R, t = _similarity(src[idx], dst[idx])
    out = s * src @ R.T + t
    rms = float(np.sqrt(((out - dst)[idx] ** 2).sum(axis=1).mean()))
    return out, {"scale": s, "euler_deg": euler_angles(R).tolist(), "rms_mm": rms}


def tracker_template() -> np.ndarray:
    """(468, 3) float64: the template points :class:`HeadTracker` fits by default (mm, the calibrated head
    frame: :func:`load_template` turned by :func:`facelight_torch.face.head_frame.head_from_sfm`).

    Example:
        >>> from facelight_torch.face.head_frame import HEAD_FROM_SFM
        >>> bool(np.allclose(tracker_template(), load_template() @ HEAD_FROM_SFM.T))
        True
    """
    return np.asarray(load_template(), np.float64) @ head_from_sfm().T


def render_mean_face(camera: Camera, rotation: np.ndarray, translation: np.ndarray,
                     light_dir: np.ndarray = (0.3, 0.3, 1.0), vertices: np.ndarray | None = None,
                     renderer=None) -> np.ndarray:
    """Render the SFM mean face (skin-coloured, one directional light + ambient) at a head-frame pose (head ->
    camera; the mesh is placed at ``head_frame.sfm_pose(rotation)``); BGR uint8 (H, W, 3).

    ``light_dir`` points toward the light in the camera frame. ``renderer`` may be a reused
    ``pyrender.OffscreenRenderer`` of the camera's size. Needs EGL (set ``PYOPENGL_PLATFORM=egl``).

    Example:
        >>> img = render_mean_face(Camera.for_frame(480, 480), rotation_from_euler(20, 0), np.array([0, 0, -400.]))
    """
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import pyrender
    import trimesh

    from facelight_torch.synth.facemodel import FaceModel

    fm = FaceModel.load()
    v = fm.mean if vertices is None else vertices
    mesh = trimesh.Trimesh(v, fm.triangles, process=False)
    mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[0.8, 0.62, 0.52, 1.0], metallicFactor=0.0,
                                             roughnessFactor=0.9)
    scene = pyrender.Scene(bg_color=[0.25, 0.25, 0.25, 1.0], ambient_light=[0.3, 0.3, 0.3])
    scene.add(pyrender.Mesh.from_trimesh(mesh, material=mat, smooth=True),
              pose=pose_matrix(sfm_pose(rotation), translation))
    scene.add(camera.pyrender_camera(znear=5.0, zfar=1e4))
    scene.add(pyrender.DirectionalLight(color=np.ones(3), intensity=3.0), pose=directional_light_pose(light_dir))
    r = _offscreen(camera.width, camera.height) if renderer is None else renderer
    colour, _ = r.render(scene)
    return np.ascontiguousarray(colour[:, :, ::-1])


@lru_cache(maxsize=4)
def _offscreen(width: int, height: int):
    """A process-wide renderer per size, never deleted (pyrender's ``delete`` terminates the shared EGL display
    and would break every other live renderer, see :func:`compositor.release_offscreen`)."""
    import pyrender

    return pyrender.OffscreenRenderer(width, height)


def build_template(out: str | os.PathLike | None = None, size: int = 720, distance: float = 420.0,
                   views: tuple[tuple[float, float], ...] = ((0, 0), (-20, 0), (20, 0), (0, -12), (0, 12)),
                   min_facing: float = 0.25, verbose: bool = True, mean_face: np.ndarray | None = None
                   ) -> np.ndarray:
    """Make the FaceMesh template: (468, 3) float32 in the SFM frame (mm), the canonical face placed on the SFM
    mean (:func:`fit_canonical_template`); writes it atomically to ``out`` (default :data:`TEMPLATE_PATH`) as
    ``points``, beside ``mean_face`` (the ray-cast landmarks) and metadata.

    ``mean_face``: for each (yaw, pitch) view the mean face is rendered, FaceMesh (static mode) is run, and the
    camera ray through every landmark is intersected with the mesh; a hit counts when the surface faces the
    camera (``n . view >= min_facing``). The point is the per-landmark median of the hits (in SFM coordinates).
    Landmarks hit in no view (none so far) fall back to FaceMesh's own depth aligned to the hits by a similarity
    transform. Give ``mean_face`` (468, 3) to skip the ray casting (no SFM needed).
    """
    if mean_face is not None:
        return _write_template(np.asarray(mean_face, np.float64), out, views, np.zeros(NUM_LANDMARKS, np.int16),
                               verbose)
    import trimesh

    from facelight_torch.synth.facemodel import FaceModel

    fm = FaceModel.load()
    mesh = trimesh.Trimesh(fm.mean, fm.triangles, process=False)
    cam = Camera.for_frame(size, size, focal=float(size) * 1.2)
    hits = [[] for _ in range(NUM_LANDMARKS)]
    mp_points = None
    renderer = _offscreen(size, size)
    lm = FaceLandmarker(static_image_mode=True)
    try:
        for yaw, pitch in views:
            R = rotation_from_euler(yaw, pitch)
            t = np.array([0.0, 0.0, -distance]) - R @ np.array([0.0, 10.0, -40.0])  # look at the face's centre
            img = render_mean_face(cam, head_pose(R), t, light_dir=(0.0, 0.2, 1.0), renderer=renderer)  # R: SFM
            pts = lm.detect(img)
            if pts is None:
                if verbose:
                    print(f"template: no face found in view yaw={yaw} pitch={pitch}")
                continue
            # rays in head coordinates: origin = camera centre, direction R^T d
            d_cam = cam.ray(pts[:, :2])
            origin = -R.T @ t
            d_head = d_cam @ R  # (R^T d)^T
            loc, ray_idx, tri_idx = mesh.ray.intersects_location(np.repeat(origin[None], len(d_head), 0), d_head,
                                                                 multiple_hits=False)
            n_face = mesh.face_normals[tri_idx]
            facing = -(n_face * d_head[ray_idx]).sum(axis=1)
            for p, i, fc in zip(loc, ray_idx, facing):
                if fc >= min_facing:
                    hits[i].append(p)
            if yaw == 0 and pitch == 0:
                mp_points = (pts.copy(), R, t)
            if verbose:
                print(f"template: view yaw={yaw:+.0f} pitch={pitch:+.0f}: {int((facing >= min_facing).sum())} "
                      f"of {NUM_LANDMARKS} landmarks on the mesh")
    finally:
        lm.close()
    have = np.array([len(h) > 0 for h in hits])
    if have.sum() < 100:
        raise ModelFileError(f"template: only {int(have.sum())} landmarks found on the mean face")
    tpl = np.zeros((NUM_LANDMARKS, 3))
    for i, h in enumerate(hits):
        if h:
            tpl[i] = np.median(np.asarray(h), axis=0)
    if not have.all():
        if mp_points is None:
            raise ModelFileError("template: the frontal view found no face; cannot fill missing landmarks")
        pts, R, t = mp_points
        # FaceMesh's own 3D (x right, y down, z away in pixels) -> rough head coordinates by a similarity fit
        src = np.stack([pts[:, 0], -pts[:, 1], -pts[:, 2]], axis=1).astype(np.float64)
        s, Rs, ts = _similarity(src[have], tpl[have])
        tpl[~have] = (s * src[~have] @ Rs.T) + ts
    if verbose:
        print(f"template: {int(have.sum())} landmarks ray-cast, {int((~have).sum())} filled")
    return _write_template(tpl, out, views, np.array([len(h) for h in hits], np.int16), verbose)


def _write_template(mean_face: np.ndarray, out, views, hits: np.ndarray, verbose: bool) -> np.ndarray:
    from facelight_torch.atomic import atomic_path

    pts, info = fit_canonical_template(mean_face)
    pts = pts.astype(np.float32)
    target = Path(out) if out is not None else TEMPLATE_PATH
    with atomic_path(target) as tmp:
        np.savez_compressed(tmp, points=pts, mean_face=np.asarray(mean_face, np.float32),
                            views=np.asarray(views, np.float32), hits=hits,
                            canonical_scale=np.float64(info["scale"]),
                            canonical_euler_deg=np.asarray(info["euler_deg"], np.float64))
        os.chmod(tmp, 0o644)  # mkstemp makes 0600 files; the template is package data
    _load_template_cached.cache_clear()
    if verbose:
        e = info["euler_deg"]
        print(f"template: wrote {target}: canonical face on the SFM mean, scale {info['scale']:.3f}, rotation yaw "
              f"{e[0]:+.1f} pitch {e[1]:+.1f} roll {e[2]:+.1f} deg, residual {info['rms_mm']:.1f} mm RMS")
    return pts


def _similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: scale s, rotation R, translation t minimising |s R src + t - dst|^2 (points (N, 3))."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (a ** 2).sum(axis=1).mean())
    return s, R, md - s * R @ ms


# ----------------------------------------------------------------------------------------------------------------
# pose


def solve_pose(landmarks: np.ndarray, template: np.ndarray, camera: Camera,
               guess: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray, float]:
    """Head pose from 2D landmarks (N, 2) and template points (N, 3) (mm, head frame).

    Uses ``cv2.SOLVEPNP_SQPNP`` (global, no guess needed) or, with ``guess`` = previous (rotation, translation)
    in facelight's camera frame, ``SOLVEPNP_ITERATIVE`` refined from it (falls back to SQPNP if the result is
    worse). Returns (rotation (3, 3), translation (3,), RMS reprojection error in pixels). Not checked (the
    tracker's per-frame call, on landmarks it has checked).

    Example:
        >>> cam, tpl = Camera.for_frame(640, 480), tracker_template()[PNP_LANDMARKS]
        >>> R0, t0 = rotation_from_euler(20.0, -5.0), np.array([10.0, 0.0, -550.0])
        >>> R, t, err = solve_pose(cam.project(tpl @ R0.T + t0), tpl, cam)      # exact landmarks of a known pose
        >>> bool(np.allclose(R, R0, atol=1e-6)), bool(np.allclose(t, t0, atol=1e-3)), err < 1e-6
        (True, True, True)
    """
    import cv2

    obj = np.ascontiguousarray(template, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(landmarks[:, :2], np.float64).reshape(-1, 1, 2)
    K = camera.K
    dist = np.zeros(4)

    def rms(rv, tv) -> float:  # what cv2.projectPoints gives (no distortion), without its Jacobian
        Rcv, _ = cv2.Rodrigues(rv)
        x = obj[:, 0] @ Rcv.T + tv.reshape(3)  # OpenCV camera frame (N, 3), z forward
        d = x[:, :2] / x[:, 2:] * (K[0, 0], K[1, 1]) + (K[0, 2], K[1, 2]) - img[:, 0]
        return float(np.sqrt((d * d).sum(axis=1).mean()))

    best = None
    if guess is not None:
        Rg, tg = guess
        rv0, _ = cv2.Rodrigues(CV_FLIP @ Rg)
        tv0 = (CV_FLIP @ tg).reshape(3, 1)
        ok, rv, tv = cv2.solvePnP(obj, img, K, dist, rvec=rv0.copy(), tvec=tv0.copy(), useExtrinsicGuess=True,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
        if ok and tv[2, 0] > 0:
            best = (rv, tv, rms(rv, tv))
    if best is None or best[2] > 3.0 * max(1.0, 0.01 * max(camera.width, camera.height)):
        ok, rv, tv = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_SQPNP)
        if ok:
            e = rms(rv, tv)
            if best is None or e < best[2]:
                best = (rv, tv, e)
    if best is None:
        raise InputError("solvePnP failed on the landmarks")
    rv, tv, e = best
    Rcv, _ = cv2.Rodrigues(rv)
    return CV_FLIP @ Rcv, CV_FLIP @ tv.reshape(3), e


def _slerp_rotation(R0: np.ndarray, R1: np.ndarray, alpha: float) -> np.ndarray:
    """Rotation ``alpha`` of the way from R0 to R1 (geodesic)."""
    import cv2

    dR = R1 @ R0.T
    rv, _ = cv2.Rodrigues(dR)
    step, _ = cv2.Rodrigues(rv * alpha)
    return step @ R0


class HeadTracker:
    """Track the head through a video: landmarks (:class:`~facelight_torch.face.finder.FaceFinder`: FaceMesh in
    tracking mode on the frame's view, with the detector / crop / tone-map fallbacks, following one face) and pose
    (PnP with the previous pose). ``last_source`` says where the last frame's landmarks came from.

    Args:
        focal: focal length in pixels (default ``max(W, H)`` of the first frame).
        smoothing: 0 = none; in (0, 1) the weight of the previous pose in an exponential filter (rotation by
            geodesic interpolation). Moves larger than ``snap_deg`` / ``snap_mm`` are taken at once (no lag).
        min_detection_confidence, min_tracking_confidence: FaceMesh thresholds (low values keep side-lit faces).
        template: (468, 3) template points in the head frame (default: :func:`load_template` turned into the
            head frame, :func:`facelight_torch.face.head_frame.head_points`).
        landmarker: an existing :class:`FaceLandmarker` for the frame view (its mode is then the caller's choice).
        detector, tone_map: the :class:`~facelight_torch.face.finder.FaceFinder` fallbacks (full-range detector
            and crops for small faces; tone-mapped retries on dark pictures).
        max_residual: landmark sets whose RMS PnP reprojection error exceeds this share of the face size are
            not a face (rejected; the finder tries its next proposal).
        pnp_landmarks: indices of the landmarks used for the pose (default :data:`PNP_LANDMARKS`: all but the
            face oval).

    Example:
        >>> with HeadTracker(smoothing=0.5) as tr:
        ...     for frame in [frame_bgr, frame_bgr]:
        ...         res = tr.update(frame)
    """

    def __init__(self, focal: float | None = None, smoothing: float = 0.0, min_detection_confidence: float = 0.2,
                 min_tracking_confidence: float = 0.01, template: np.ndarray | None = None,
                 landmarker: FaceLandmarker | None = None, snap_deg: float = 8.0, snap_mm: float = 30.0,
                 pnp_landmarks: np.ndarray | None = None, detector: bool = True, tone_map: bool = True,
                 max_residual: float = RESIDUAL_MAX) -> None:
        if not 0.0 <= smoothing < 1.0:
            raise InputError(f"smoothing must be in [0, 1), got {smoothing}")
        self.focal = focal
        self.smoothing = float(smoothing)
        self.snap_deg, self.snap_mm = float(snap_deg), float(snap_mm)
        self.template = np.asarray(template if template is not None else tracker_template(), np.float64)
        if self.template.shape != (NUM_LANDMARKS, 3):
            raise InputError(f"template must be ({NUM_LANDMARKS}, 3), got {self.template.shape}")
        idx = PNP_LANDMARKS if pnp_landmarks is None else np.asarray(pnp_landmarks, np.int64)
        if idx.ndim != 1 or len(idx) < 6 or idx.min() < 0 or idx.max() >= NUM_LANDMARKS:
            raise InputError(f"pnp_landmarks must be >= 6 indices in 0..{NUM_LANDMARKS - 1}")
        self.pnp_landmarks = idx
        self._obj = np.ascontiguousarray(self.template[idx])
        self.finder = FaceFinder(static_image_mode=False, detector=detector, tone_map=tone_map,
                                 min_detection_confidence=min_detection_confidence,
                                 min_tracking_confidence=min_tracking_confidence, landmarker=landmarker)
        self.landmarker = self.finder.frame_mesh
        self.max_residual = float(max_residual)
        self.camera: Camera | None = None
        self._prev: tuple[np.ndarray, np.ndarray] | None = None
        self._smooth: tuple[np.ndarray, np.ndarray] | None = None
        self.last_source: str | None = None

    def reset(self) -> None:
        """Forget the previous pose (e.g. after a cut)."""
        self._prev = None
        self._smooth = None

    def close(self) -> None:
        self.finder.close()

    def __enter__(self) -> "HeadTracker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check(self, pts: np.ndarray):
        """Pose of a proposed landmark set, or None when its PnP residual says it is not a face."""
        lm = pts[self.pnp_landmarks, :2]
        R, t, err = solve_pose(lm, self._obj, self.camera, guess=self._prev)
        x, y = lm[:, 0], lm[:, 1]
        size = max(float(x.max() - x.min()), float(y.max() - y.min()), 1.0)
        return (R, t, err) if err / size <= self.max_residual else None

    def update(self, frame_bgr: np.ndarray) -> TrackResult | None:
        """Track one frame, uint8 (H, W, 3) BGR or (H, W) grey; ``None`` when no face is found (the filter is
        then reset). The :class:`TrackResult` has landmarks (468, 2) px, rotation (3, 3), translation (3,) mm."""
        img = frame_bgr
        check_image(img)
        h, w = img.shape[:2]
        if self.camera is None or (self.camera.width, self.camera.height) != (w, h):
            self.camera = Camera.for_frame(w, h, self.focal)
            self.reset()
        found = self.finder.find(img, self._check)
        if found is None:
            self.reset()
            self.last_source = None
            return None
        self.last_source = found.source
        lm2 = found.landmarks[:, :2].astype(np.float32)
        R, t, err = found.info
        self._prev = (R, t)
        if self.smoothing > 0 and self._smooth is not None:
            R0, t0 = self._smooth
            ang = rotation_angle_deg(R @ R0.T)
            if ang < self.snap_deg and np.linalg.norm(t - t0) < self.snap_mm:
                a = 1.0 - self.smoothing
                R = _slerp_rotation(R0, R, a)
                t = t0 + a * (t - t0)
        self._smooth = (R, t)
        return TrackResult(lm2, R, t, err, self.camera)


# ----------------------------------------------------------------------------------------------------------------
# command line: build the template, measure


def _measure_yale(folder: Path, subjects: int = 3, focal: float = 1000.0, verbose: bool = True) -> dict:
    """Track every image of a few Yale B subjects (still head, changing light) as a video; jitter = std of the
    pose angles per subject. The crops (168 x 192) come from 640 x 480 frames of a long lens, so the default
    ``f = max(W, H)`` would be far too short: ``focal`` = 1000 px (RMS reprojection flattens out above ~800)."""
    import cv2

    out = {}
    subs = sorted(p for p in folder.glob("yaleB*") if p.is_dir())[:subjects]
    for s in subs:
        files = sorted(s.glob("*.pgm"))
        angles, trans, errs, missed = [], [], [], 0
        with HeadTracker(focal=focal) as tr:
            for f in files:
                img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
                if img is None:
                    continue
                res = tr.update(img)
                if res is None:
                    missed += 1
                    continue
                angles.append(euler_angles(res.rotation))
                trans.append(res.translation)
                errs.append(res.reprojection_error_px)
        a = np.asarray(angles)
        out[s.name] = dict(frames=len(files), tracked=len(a), missed=missed,
                           mean_angles=a.mean(0) if len(a) else None, std_angles=a.std(0) if len(a) else None,
                           std_t=np.asarray(trans).std(0) if len(a) else None, rms=float(np.mean(errs)) if errs else None)
        if verbose and len(a):
            print(f"{s.name}: tracked {len(a)}/{len(files)}; mean yaw/pitch/roll {np.round(a.mean(0), 1)} deg; "
                  f"std {np.round(a.std(0), 2)} deg; std t {np.round(np.asarray(trans).std(0), 1)} mm; "
                  f"mean RMS reprojection {np.mean(errs):.2f} px")
    return out


def _measure_rendered(poses=((0, 0), (20, 0), (-20, 0), (0, 15), (0, -15), (30, 10), (-35, -5)),
                      size: int = 480, repeats: int = 10, verbose: bool = True) -> np.ndarray:
    """Track renders of the SFM mean face at known poses; returns (P, 3) angle errors (deg) and prints jitter
    over ``repeats`` identical frames."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import time

    cam = Camera.for_frame(size, size)
    r = _offscreen(size, size)
    errs = []
    for yaw, pitch in poses:
        R = rotation_from_euler(yaw, pitch)
        t = np.array([0.0, -10.0, -520.0])
        img = render_mean_face(cam, R, t, renderer=r)
        with HeadTracker() as tr:
            got, ts = [], []
            for _ in range(repeats):
                t0 = time.perf_counter()
                res = tr.update(img)
                ts.append(time.perf_counter() - t0)
                if res is not None:
                    got.append((euler_angles(res.rotation), res.translation, res.reprojection_error_px))
        if not got:
            if verbose:
                print(f"render yaw={yaw:+} pitch={pitch:+}: no face")
            errs.append([np.nan] * 3)
            continue
        ang = np.array([g[0] for g in got])
        truth = np.array([yaw, pitch, 0.0])
        settle = min(4, len(ang) - 1)  # FaceMesh's tracking ROI settles within ~4 frames of a detection
        e0, es = ang[0] - truth, ang[settle:].mean(0) - truth
        errs.append(es)
        if verbose:
            print(f"render yaw={yaw:+3} pitch={pitch:+3}: error first frame {np.round(e0, 1)}, settled "
                  f"{np.round(es, 1)} deg (yaw, pitch, roll); t {np.round(got[-1][1], 0)} (true {t}); "
                  f"rms {got[-1][2]:.2f} px; jitter std over frames {settle}..{len(ang) - 1}: "
                  f"{np.round(ang[settle:].std(0), 3)} deg; {1000 * np.median(ts[1:]):.1f} ms/frame")
    return np.asarray(errs)


# studio clip variants for the video measurement: name -> (frame size W x H, size of the clip inside, where)
VIDEO_VARIANTS = {
    "512x512 clip": ((512, 512), 512, "centre"),
    "640x480 pillarbox": ((640, 480), 480, "centre"),
    "640x360 letterbox": ((640, 360), 360, "centre"),
    "640x360 small face": ((640, 360), 136, "offcentre"),
    "640x360 60px face": ((640, 360), 112, "offcentre"),
    "480x640 portrait": ((480, 640), 480, "centre"),
    "1280x720 letterbox": ((1280, 720), 720, "centre"),
    "1920x1080 letterbox": ((1920, 1080), 1080, "centre"),
    "1920x1080 small face": ((1920, 1080), 200, "offcentre"),
}


def video_variant(frame: np.ndarray, name: str) -> np.ndarray:
    """A studio-clip frame (square, BGR) as it would appear in the variant ``name`` of :data:`VIDEO_VARIANTS`:
    scaled (INTER_AREA) and pasted into a dark grey (40) frame, centred or (small face) off-centre."""
    import cv2

    (W, H), side, where = VIDEO_VARIANTS[name]
    out = np.full((H, W, 3), 40, np.uint8)
    interp = cv2.INTER_AREA if side < frame.shape[0] else cv2.INTER_LINEAR
    img = cv2.resize(frame, (side, side), interpolation=interp)
    if where == "centre":
        y, x = (H - side) // 2, (W - side) // 2
    else:
        y, x = int(0.3 * (H - side)), int(0.7 * (W - side))
    out[y:y + side, x:x + side] = img
    return out


def _jitter(angles: list) -> float:
    """Pose jitter (deg): median over frames and angles of |second difference| / sqrt(6) (white noise of std s
    has a second difference of std s sqrt(6); smooth head motion contributes little at 25 fps)."""
    a = np.asarray([x for x in angles if x is not None])
    if len(a) < 3:
        return float("nan")
    d2 = a[2:] - 2 * a[1:-1] + a[:-2]
    return float(np.median(np.abs(d2)) / math.sqrt(6.0) * 1.4826)


def measure_video(clip: Path, variants: list[str] | None = None, verbose: bool = True) -> list[dict]:
    """Face found, ms/frame and pose jitter of :class:`HeadTracker` next to bare FaceMesh (video mode, the same
    thresholds, the whole frame as it is; its time includes BGR -> RGB and reading the landmarks into an array)
    on the studio clip and its variants.

    Columns: ``bare`` / ``ours`` frames with a face, ``ours_where_bare`` the share of bare FaceMesh's frames
    where the tracker finds the face too, ms/frame (median), jitter (deg, :func:`_jitter`), ``lm_px`` the mean
    distance of the tracker's landmarks to bare FaceMesh's on the frames both find (px of the variant frame),
    ``extra_ms`` the median per-frame difference (the tracker's time includes its PnP pose; bare's does not),
    ``face_px`` the median face width (landmark box).
    """
    import time

    import av
    import cv2
    import mediapipe as mp

    with av.open(str(clip)) as c:
        frames = [f.to_ndarray(format="bgr24") for f in c.decode(c.streams.video[0])]
    rows = []
    for name in variants or list(VIDEO_VARIANTS):
        vf = [video_variant(f, name) for f in frames]
        H, W = vf[0].shape[:2]
        cam = Camera.for_frame(W, H)
        tpl = tracker_template()[PNP_LANDMARKS]
        mesh = mp.solutions.face_mesh.FaceMesh(static_image_mode=False, max_num_faces=1, refine_landmarks=False,
                                               min_detection_confidence=0.2, min_tracking_confidence=0.01)
        bare, t_bare, a_bare = [], [], []
        ours, t_ours, a_ours, sources = [], [], [], {}
        # interleaved frame by frame, so that the load of a shared machine hits both alike
        with HeadTracker() as tr:
            for f in vf:
                t0 = time.perf_counter()
                r = mesh.process(cv2.cvtColor(f, cv2.COLOR_BGR2RGB))
                p = (np.array([(q.x * W, q.y * H) for q in r.multi_face_landmarks[0].landmark], np.float64)
                     if r.multi_face_landmarks else None)
                t_bare.append(time.perf_counter() - t0)
                if p is not None:
                    bare.append(p)
                    a_bare.append(euler_angles(solve_pose(p[PNP_LANDMARKS], tpl, cam)[0]))
                else:
                    bare.append(None)
                    a_bare.append(None)
                t0 = time.perf_counter()
                res = tr.update(f)
                t_ours.append(time.perf_counter() - t0)
                ours.append(None if res is None else res.landmarks)
                a_ours.append(None if res is None else euler_angles(res.rotation))
                if res is not None:
                    sources[tr.last_source] = sources.get(tr.last_source, 0) + 1
        mesh.close()
        nb = sum(b is not None for b in bare)
        no = sum(o is not None for o in ours)
        both = [(b, o) for b, o in zip(bare, ours) if b is not None and o is not None]
        widths = [float(np.ptp(o[:, 0])) for o in ours if o is not None]
        row = dict(variant=name, size=f"{W}x{H}", frames=len(vf), bare=nb, ours=no,
                   ours_where_bare=len(both) / nb if nb else float("nan"),
                   bare_ms=1e3 * float(np.median(t_bare[1:])), ours_ms=1e3 * float(np.median(t_ours[1:])),
                   extra_ms=1e3 * float(np.median(np.subtract(t_ours[1:], t_bare[1:]))),
                   bare_jitter=_jitter(a_bare), ours_jitter=_jitter(a_ours),
                   lm_px=float(np.mean([np.linalg.norm(b - o, axis=1).mean() for b, o in both])) if both else
                   float("nan"), face_px=float(np.median(widths)) if widths else float("nan"), sources=sources)
        rows.append(row)
        if verbose:
            print(f"{name:22s} {row['size']:>9s}: face in {nb:3d} (bare) / {no:3d} (ours) of {len(vf)}; ours where "
                  f"bare: {100 * row['ours_where_bare']:5.1f} %; ms/frame {row['bare_ms']:5.1f} / "
                  f"{row['ours_ms']:5.1f} (ours - bare {row['extra_ms']:+.1f}); jitter {row['bare_jitter']:.2f} / {row['ours_jitter']:.2f} deg; "
                  f"landmarks {row['lm_px']:.2f} px apart; face {row['face_px']:.0f} px; {sources}", flush=True)
    return rows


def measure_poses(folder: Path, verbose: bool = True) -> dict:
    """Head pose on the real yaleB-poses frames (640x480, P00 frontal, P01..P04 camera ~12 deg off the axis):
    the absolute (yaw, pitch, roll) of every P00 frame and the rotation angle between each P0k frame and the mean
    P00 rotation (f = max(W, H), each frame a still, the current template)."""
    import cv2

    from facelight_torch.face.finder import FaceFinder, pnp_check

    files = sorted(folder.glob("*.pgm"))
    if not files:
        raise InputError(f"{folder}: no yaleB-poses frames (*.pgm)")
    tpl = tracker_template()[PNP_LANDMARKS]
    rot = {}
    with FaceFinder(static_image_mode=True) as ff:
        for f in files:
            img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
            if img is None:
                continue
            cam = Camera.for_frame(img.shape[1], img.shape[0])
            found = ff.find(img, pnp_check(tracker_template(), cam, PNP_LANDMARKS))
            if found is None:
                if verbose:
                    print(f"{f.name}: no face")
                continue
            R, _, err = solve_pose(found.landmarks[PNP_LANDMARKS, :2], tpl, cam)
            rot[f.stem] = (R, err)
    p00 = {k: v for k, v in rot.items() if "_P00" in k}
    if not p00:
        raise InputError(f"{folder}: no P00 frame with a face")
    # mean P00 rotation: the SVD projection of the mean matrix
    U, _, Vt = np.linalg.svd(np.mean([v[0] for v in p00.values()], axis=0))
    R0 = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    out = {"p00": {}, "relative": {}}
    for k, (R, err) in sorted(p00.items()):
        out["p00"][k] = euler_angles(R).tolist()
        if verbose:
            y, p, r = euler_angles(R)
            print(f"{k}: yaw {y:+6.1f} pitch {p:+6.1f} roll {r:+6.1f} deg (rms {err:.2f} px)")
    e0 = euler_angles(R0)
    if verbose:
        print(f"P00 mean: yaw {e0[0]:+.1f} pitch {e0[1]:+.1f} roll {e0[2]:+.1f} deg (target |yaw|, |pitch| <= 5)")
    for pos in ("P01", "P02", "P03", "P04"):
        angs = [rotation_angle_deg(R @ R0.T) for k, (R, _) in rot.items() if f"_{pos}" in k]
        if angs:
            out["relative"][pos] = float(np.mean(angs))
            if verbose:
                print(f"{pos} vs P00: {np.mean(angs):5.1f} deg ({len(angs)} frames: "
                      f"{', '.join(f'{a:.1f}' for a in angs)}; target 12 +- 4)")
    return out


def _main(argv: list[str] | None = None) -> int:
    import argparse

    from facelight_torch.config import shared_dir

    p = argparse.ArgumentParser(prog="python -m facelight_torch.face.tracking", description=__doc__.splitlines()[0])
    p.add_argument("--build-template", action="store_true", help=f"regenerate {TEMPLATE_PATH.name}")
    p.add_argument("--measure", action="store_true",
                   help="face found / ms / jitter against bare FaceMesh on the studio clip and its variants, and "
                        "the head pose on yaleB-poses")
    p.add_argument("--renders", action="store_true", help="with --measure: also pose error on renders and "
                   "jitter on Yale B stills (needs the SFM and EGL)")
    p.add_argument("--variants", help="comma-separated subset of: " + ", ".join(VIDEO_VARIANTS))
    p.add_argument("--subjects", type=int, default=3)
    a = p.parse_args(argv)
    if a.build_template:
        build_template()
    if a.measure:
        clip = shared_dir() / "data" / "video" / "studio_talking_head.mp4"
        poses = shared_dir() / "data" / "yaleB-poses"
        if clip.is_file():
            measure_video(clip, a.variants.split(",") if a.variants else None)
        else:
            print(f"skipped the video measurement: {clip} not found")
        if poses.is_dir():
            measure_poses(poses)
        else:
            print(f"skipped the pose measurement: {poses} not found")
        if a.renders:
            _measure_rendered()
            _measure_yale(shared_dir() / "data" / "CroppedYale", a.subjects)
    if not (a.build_template or a.measure):
        p.print_help()
    return 0


if __name__ == "__main__":  # pragma: no cover
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    os.environ.setdefault("GLOG_minloglevel", "2")
    raise SystemExit(_main())
