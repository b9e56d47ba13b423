"""Loader for the Cropped Extended Yale Face Database B.

Layout: ``ROOT/yaleBNN/yaleBNN_P00A+050E-20.pgm`` = light azimuth +50, elevation -20 degrees (positive azimuth:
light on the subject's right = the image's left; positive elevation: above). Images are 168x192 grey, aligned by
the eyes. The loader copes with the distribution's quirks: missing files, unreadable/truncated/empty files
(skipped and reported by name), ``*_Ambient.pgm`` frames (not labelled with a light; some are 640x480 uncropped:
skipped), images of another size (skipped). Black images (the flash did not fire) are loaded; the estimator flags
them as unusable.

Licence of the data: free for research use (Georghiades, Belhumeur, Kriegman, PAMI 2001; Lee, Ho, Kriegman,
PAMI 2005).

Example:
    >>> ds = load_yale(yale_root, subjects=["yaleB01"])          # e.g. $FACELIGHT_SHARED/data/CroppedYale
    >>> ds.images[0].direction.shape        # camera-frame unit light direction
    (3,)
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from facelight_torch.errors import InputError, read_bytes

__all__ = ["YaleImage", "YaleSet", "load_yale", "read_grey", "yale_direction", "detect_landmarks", "subject_landmarks",
           "YALE_SIZE", "NAME_RE", "POSE_NAME_RE", "mean_rotation", "yale_head_rotations"]

YALE_SIZE = (192, 168)  # (H, W)
# the crops come from 640 x 480 frames of a long lens: f = max(W, H) would be far too short for the PnP check
YALE_FOCAL_PX = 1000.0
# changes when the landmark finder changes (part of the landmark cache key)
LANDMARKS_VERSION = "finder-2"
# the file names: subject, camera position, light azimuth and elevation (yaleBNN_P00A+050E-20.pgm)
_NAME = r"^(yaleB\d\d)_{camera}A([+-]\d{{3}})E([+-]\d{{2}})\.pgm$"
NAME_RE = re.compile(_NAME.format(camera="P00"))  # the frontal camera (Cropped Yale B): subject, azimuth, elevation
POSE_NAME_RE = re.compile(_NAME.format(camera="(P0\d)"))  # any camera (yaleB-poses): subject, camera, az, el
_SUBJECT_RE = re.compile(r"^yaleB\d\d$")


def yale_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Camera-frame direction toward the light: ``(-sin A cos E, sin E, cos A cos E)``, (3,) float64.

    Example:
        >>> yale_direction(90.0, 0.0).round(6)        # light on the subject's right = the image's left
        array([-1.,  0.,  0.])
    """
    a, e = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    return np.array([-np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)])


def read_grey(path: str | Path) -> np.ndarray:
    """Read an image file as uint8 grey (H, W); raises :class:`InputError` naming the file if it is unusable.

    Example:
        >>> f = tmp / "tiny.pgm"; _ = f.write_bytes(b"P5 3 2 255 " + bytes(range(6)))
        >>> read_grey(f)
        array([[0, 1, 2],
               [3, 4, 5]], dtype=uint8)
        >>> _ = f.write_bytes(b"P5 3 2 255 " + bytes(4)); read_grey(f)
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: ...tiny.pgm: truncated PGM (4 of 6 pixel bytes)
    """
    import cv2

    p = Path(path)
    data = read_bytes(p, "image file", InputError)
    # PGM: check the payload length ourselves, OpenCV decodes a truncated P5 file silently padded or not at all
    if data[:2] == b"P5":
        m = re.match(rb"P5\s+(?:#[^\n]*\n\s*)*(\d+)\s+(?:#[^\n]*\n\s*)*(\d+)\s+(?:#[^\n]*\n\s*)*(\d+)\s", data)
        if not m:
            raise InputError(f"{p}: corrupt PGM header")
        w, h, maxval = int(m.group(1)), int(m.group(2)), int(m.group(3))
        need = w * h * (2 if maxval > 255 else 1)
        if len(data) - m.end() < need:
            raise InputError(f"{p}: truncated PGM ({len(data) - m.end()} of {need} pixel bytes)")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{p}: not a readable image")
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    if img.ndim == 3:
        img = cv2.cvtColor(img[:, :, :3], cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        raise InputError(f"{p}: unsupported pixel type {img.dtype}")
    return img


@dataclass
class YaleImage:
    """One labelled image: subject, light angles and direction, pixels.

    Attributes:
        path: the image file; subject: e.g. ``yaleB01``.
        azimuth, elevation: the light's angles in degrees (CONVENTIONS.md, "Yale B angles").
        image: (H, W) uint8 grey (192 x 168 in the cropped set).

    Example:
        >>> im = YaleImage(Path("yaleB01_P00A+090E+00.pgm"), "yaleB01", 90.0, 0.0, np.zeros((192, 168), np.uint8))
        >>> im.direction.round(6) + 0.0                       # light on the subject's right = image left (-x)
        array([-1.,  0.,  0.])
    """

    path: Path
    subject: str
    azimuth: float
    elevation: float
    image: np.ndarray

    @property
    def direction(self) -> np.ndarray:
        """(3,) unit direction toward the light, camera frame (:func:`yale_direction`)."""
        return yale_direction(self.azimuth, self.elevation)


@dataclass
class YaleSet:
    """Images found and files skipped (path, reason).

    Example:
        >>> img = np.zeros((192, 168), np.uint8)
        >>> ds = YaleSet(Path("."), [YaleImage(Path("a"), s, 0.0, 0.0, img) for s in ("yaleB02", "yaleB01", "yaleB02")])
        >>> ds.subjects(), {k: len(v) for k, v in ds.by_subject().items()}, ds.n_found
        (['yaleB01', 'yaleB02'], {'yaleB02': 2, 'yaleB01': 1}, 3)
    """

    root: Path
    images: list[YaleImage] = field(default_factory=list)
    skipped: list[tuple[Path, str]] = field(default_factory=list)
    ignored: list[Path] = field(default_factory=list)  # ambient frames and other unlabelled files

    @property
    def n_found(self) -> int:
        """All labelled image files found (usable or not)."""
        return len(self.images) + len(self.skipped)

    def subjects(self) -> list[str]:
        """The subjects' names, sorted (example: the class docstring)."""
        return sorted({im.subject for im in self.images})

    def by_subject(self) -> dict[str, list[YaleImage]]:
        """The images of each subject, in the order first seen (example: the class docstring)."""
        out: dict[str, list[YaleImage]] = {}
        for im in self.images:
            out.setdefault(im.subject, []).append(im)
        return out


def load_yale(root: str | Path, subjects: list[str] | None = None) -> YaleSet:
    """Scan ``root`` (the ``CroppedYale`` folder) and read all labelled images.

    Args:
        root: folder with ``yaleBNN`` sub-folders.
        subjects: names to keep (e.g. ``["yaleB01", "yaleB02"]``); ``None`` keeps all.

    Raises:
        InputError: ``root`` is not a folder, a requested subject is missing, or no labelled image was found.

    Example (with the data: the module docstring):
        >>> load_yale(tmp / "no-such-folder")
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: ...no-such-folder: Yale B folder not found
    """
    r = Path(root)
    if not r.is_dir():
        raise InputError(f"{r}: Yale B folder not found")
    folders = sorted(p for p in r.iterdir() if p.is_dir() and _SUBJECT_RE.match(p.name))
    if subjects is not None:
        bad = [s for s in subjects if not _SUBJECT_RE.match(s)]
        if bad:
            raise InputError(f"subject names must look like yaleB01, got {bad}")
        have = {p.name for p in folders}
        missing = [s for s in subjects if s not in have]
        if missing:
            raise InputError(f"{r}: subjects not found: {', '.join(missing)}")
        folders = [p for p in folders if p.name in set(subjects)]
    ds = YaleSet(r)
    for folder in folders:
        for f in sorted(folder.iterdir()):
            m = NAME_RE.match(f.name)
            if not m or m.group(1) != folder.name:
                if f.suffix.lower() == ".pgm":
                    ds.ignored.append(f)
                continue
            try:
                img = read_grey(f)
            except InputError as e:
                ds.skipped.append((f, str(e)))
                continue
            if img.shape != YALE_SIZE:
                ds.skipped.append((f, f"{f}: size {img.shape[1]}x{img.shape[0]}, expected 168x192"))
                continue
            ds.images.append(YaleImage(f, m.group(1), float(m.group(2)), float(m.group(3)), img))
    if not ds.images:
        raise InputError(f"{r}: no usable labelled Yale B image found ({len(ds.skipped)} unreadable)")
    return ds


def _cache_dir() -> Path:
    import os

    return Path(os.environ.get("FACELIGHT_CACHE", Path.home() / ".cache" / "facelight")) / "landmarks"


def detect_landmarks(ds: YaleSet, cache: bool = True, progress: bool = False) -> np.ndarray:
    """FaceMesh landmarks of every image in ``ds``, (N, 468, 3) float32, NaN rows where no face was found.

    Found by :class:`~facelight_torch.face.finder.FaceFinder` for stills: FaceMesh on the canvas, on two
    tone-mapped copies and on the detector's crop; sets whose PnP residual against the template is above
    :data:`~facelight_torch.face.finder.RESIDUAL_MAX` are rejected, and of the rest the medoid is kept.

    Results are cached on disk by image content (``$FACELIGHT_CACHE/landmarks``, default ``~/.cache/facelight``).
    """
    import hashlib

    from facelight_torch.face.finder import FaceFinder, pnp_check
    from facelight_torch.face.tracking import PNP_LANDMARKS, Camera, load_template

    # the key names the landmark finder's version, so a changed finder does not reuse old detections
    keys = [hashlib.sha1(LANDMARKS_VERSION.encode() + im.image.tobytes()).hexdigest() for im in ds.images]
    cdir = _cache_dir()
    out = np.full((len(ds.images), 468, 3), np.nan, np.float32)
    todo = []
    for i, k in enumerate(keys):
        f = cdir / f"{k}.npy"
        if cache and f.is_file():
            try:
                out[i] = np.load(f)
                continue
            except (OSError, ValueError):
                pass
        todo.append(i)
    if todo:
        from tqdm import tqdm

        h, w = YALE_SIZE
        check = pnp_check(load_template(), Camera.for_frame(w, h, YALE_FOCAL_PX), PNP_LANDMARKS)
        with FaceFinder(static_image_mode=True) as ff:
            for i in tqdm(todo, desc="landmarks", disable=not progress, unit="img"):
                f = ff.find(ds.images[i].image, check)
                if f is not None:
                    out[i] = f.landmarks
                if cache:
                    from facelight_torch.atomic import atomic_path

                    try:
                        cdir.mkdir(parents=True, exist_ok=True)
                        with atomic_path(cdir / f"{keys[i]}.npy") as tmp:
                            np.save(tmp, out[i])
                    except OSError:
                        pass
    return out


def subject_landmarks(ds: YaleSet, per_image: np.ndarray) -> np.ndarray:
    """Per-image landmarks replaced by the median over the same subject's detections, (N, 468, 3).

    Yale B images of one subject share the pose (a tracked still head); the median is robust to the odd bad
    detection under harsh light. Subjects without any detection keep NaN. ``per_image`` is (N, 468, C) float
    with N = ``len(ds.images)`` (:class:`InputError` otherwise).

    Example:
        >>> img = np.zeros((192, 168), np.uint8)
        >>> ds = YaleSet(Path("."), [YaleImage(Path("a"), "yaleB01", 0.0, 0.0, img)] * 3)
        >>> lm = np.stack([np.full((468, 3), v) for v in (1.0, 2.0, np.nan)])    # the third: no face found
        >>> subject_landmarks(ds, lm)[:, 0, 0]
        array([1.5, 1.5, 1.5])
    """
    if per_image.ndim != 3 or per_image.shape[0] != len(ds.images) or per_image.shape[1] != 468:
        raise InputError(f"per-image landmarks must be (N, 468, C) with N = {len(ds.images)} images, got "
                         f"{per_image.shape}")
    out = np.full_like(per_image, np.nan)
    subj = np.array([im.subject for im in ds.images])
    for s in np.unique(subj):
        idx = np.flatnonzero(subj == s)
        good = idx[np.isfinite(per_image[idx, 0, 0])]
        if len(good):
            out[idx] = np.median(per_image[good], axis=0)
    return out


# ---------------------------------------------------------------- head poses of the subjects
# Every subject sat still in front of the frontal (P00) camera, so one pose per subject is tracked, from the
# subject's landmarks (median over its images) and the head-frame template (face.tracking.solve_pose, focal
# YALE_FOCAL_PX). The crops (168 x 192, pasted into FaceMesh's canvas) read a pitch about 10 deg away from the
# full 640 x 480 frames of the same photographs (yaleB-poses, which define frontal: the P00 frames read pitch
# -0.1 deg in the head frame), so the absolute crop pose is not used: each subject's rotation is taken relative
# to the mean rotation of all subjects (R_i = R_crop_i @ mean(R_crop)^T): the average Yale head is frontal, and
# each subject keeps its own turn. Used to put the labels into each face's head frame (training with
# data.head_pose "tracked", facelight evaluate yale --labels head).

def mean_rotation(Rs: np.ndarray) -> np.ndarray:
    """Chordal mean (3, 3) of rotations (M, 3, 3): the rotation nearest to their arithmetic mean.

    Example:
        >>> from facelight_torch.camera import rotation_from_euler
        >>> mean_rotation(np.stack([rotation_from_euler(10.0, 0.0), rotation_from_euler(-10.0, 0.0)])).round(6)
        array([[1., 0., 0.],
               [0., 1., 0.],
               [0., 0., 1.]])
    """
    Rs = np.asarray(Rs, np.float64)
    if Rs.ndim != 3 or Rs.shape[1:] != (3, 3) or len(Rs) == 0:
        raise InputError(f"rotations must be (M, 3, 3) with M >= 1, got {Rs.shape}")
    U, _, Vt = np.linalg.svd(Rs.mean(0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def yale_head_rotations(landmarks: np.ndarray, person: np.ndarray, image_size: tuple[int, int] = (168, 192)
                        ) -> tuple[np.ndarray, dict]:
    """Per-image head rotations (N, 3, 3) relative to the mean subject pose, and a stats dict (deg).

    Args:
        landmarks: (N, 468, >= 2) pixel landmarks (NaN where none were found).
        person: (N,) subject label of each image.
        image_size: (W, H) of the crops.

    Example (``landmarks`` a frontal face's (468, 2) landmarks in a 640 x 480 frame):
        >>> R, stats = yale_head_rotations(np.stack([landmarks] * 2), np.array(["a", "a"]), (640, 480))
        >>> R.shape, bool(np.allclose(R, np.eye(3))), stats["subjects"]      # one subject: the mean pose itself
        ((2, 3, 3), True, 1)
    """
    from facelight_torch.face.head_frame import head_points
    from facelight_torch.face.tracking import PNP_LANDMARKS, Camera, euler_angles, load_template, solve_pose

    lm = np.asarray(landmarks, np.float64)
    if lm.ndim != 3 or lm.shape[1] != 468 or lm.shape[0] != len(person):
        raise InputError(f"landmarks must be (N, 468, >= 2) with N = {len(person)}, got {lm.shape}")
    tpl = head_points(load_template())[PNP_LANDMARKS]
    cam = Camera.for_frame(image_size[0], image_size[1], YALE_FOCAL_PX)
    subjects = list(dict.fromkeys(person.tolist()))
    R_sub: dict = {}
    for s in subjects:
        idx = np.nonzero(person == s)[0]
        pts = np.nanmedian(lm[idx][:, PNP_LANDMARKS, :2], axis=0)
        if not np.all(np.isfinite(pts)):
            continue  # no landmarks: frontal
        R, _, _ = solve_pose(pts, tpl, cam)
        R_sub[s] = R
    if not R_sub:
        raise InputError("no subject has landmarks: cannot track the Yale B head poses")
    M = mean_rotation(np.stack(list(R_sub.values())))
    rel = {s: R @ M.T for s, R in R_sub.items()}
    out = np.stack([rel.get(s, np.eye(3)) for s in person.tolist()])
    e = np.array([euler_angles(R) for R in rel.values()])
    stats = {"subjects": len(rel), "mean_crop_pose_deg": euler_angles(M).tolist(),
             "relative_std_deg": e.std(0).tolist(), "relative_max_abs_deg": np.abs(e).max(0).tolist()}
    return out, stats
