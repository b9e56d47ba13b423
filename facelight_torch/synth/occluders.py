"""Occluders of the synthetic full frames: hair over the forehead and temples, a hand, a microphone, drawn in
front of face and background and lit by the scene's own light (diffuse, one normal per occluder).

They are 2-D shapes placed from the face's projected outline (its box and eye line), with cv2's anti-aliased
polygons giving the coverage; the renderer composites them over the face before the sensor's noise and JPEG
(:func:`facelight_torch.synth.sensor.finish_image`) and removes the pixels they cover from the shard's ``mask``,
so training can drop the sample positions they hide.

Example:
    >>> box = FaceBox(x0=20.0, x1=60.0, top=10.0, chin=62.0, eye_y=30.0, mouth=(40.0, 50.0))
    >>> rgb, cov = draw_occluders(80, 96, ("hair", "microphone"), 7, box, lambda n: np.full(3, 0.3), 2.2)
    >>> rgb.shape, cov.shape, bool(cov.max() > 0.9), bool(cov[75, 5] == 0)
    ((80, 96, 3), (80, 96), True, True)
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from facelight_torch.synth.sensor import apply_response
from facelight_torch.synth.skin import LUMA

__all__ = ["OCCLUDERS", "FaceBox", "draw_occluders"]

#: the occluder kinds, in drawing order
OCCLUDERS = ("hair", "hand", "microphone")


@dataclass
class FaceBox:
    """Where the face is in the image (px): its horizontal extent, top, chin, eye line and mouth centre."""

    x0: float
    x1: float
    top: float
    chin: float
    eye_y: float
    mouth: tuple[float, float]

    @property
    def width(self) -> float:
        return self.x1 - self.x0


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v)


def _stretched_noise(H: int, W: int, rng: np.random.Generator, cells: tuple[int, int], amp: float) -> np.ndarray:
    import cv2

    g = rng.standard_normal(cells).astype(np.float32)
    return np.exp(amp * cv2.resize(g, (W, H), interpolation=cv2.INTER_CUBIC))


def _hair(H, W, box: FaceBox, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import cv2

    w, cx = box.width, (box.x0 + box.x1) / 2
    fringe = box.top + rng.uniform(0.25, 1.0) * (box.eye_y - box.top)  # how far down the forehead
    n = 24
    xs = np.linspace(box.x0 - 0.12 * w, box.x1 + 0.12 * w, n)
    wave = rng.uniform(0.0, 0.08) * w * np.sin(np.linspace(0, rng.uniform(2, 9) * math.pi, n) + rng.uniform(0, 6))
    part = rng.uniform(-0.3, 0.3) * w + cx
    dip = -rng.uniform(0.0, 0.25) * (fringe - box.top) * np.exp(-((xs - part) / (0.12 * w)) ** 2)
    ys = fringe + wave + dip + 0.15 * w * ((xs - cx) / (0.6 * w)) ** 2  # higher at the temples
    # side locks down one or both sides of the face
    left = box.eye_y + rng.uniform(-0.2, 1.1) * (box.chin - box.eye_y) if rng.random() < 0.6 else ys[0]
    right = box.eye_y + rng.uniform(-0.2, 1.1) * (box.chin - box.eye_y) if rng.random() < 0.6 else ys[-1]
    lock = rng.uniform(0.04, 0.18) * w
    # the head of hair: an arc over the top of the face from one side lock to the other
    crown = rng.uniform(0.25, 0.5) * w
    t = np.linspace(0, math.pi, 16)
    ox = cx - np.cos(t) * (0.5 + rng.uniform(0.08, 0.2)) * w
    oy = box.eye_y - np.sin(t) * (box.eye_y - box.top + crown)
    pts = [(ox[0], left)] + list(zip(ox, oy)) + [(ox[-1], right), (box.x1 - lock, right)]
    pts += list(zip(xs[::-1], ys[::-1]))[1:-1]
    pts += [(box.x0 + lock, left)]
    cov = np.zeros((H, W), np.uint8)
    cv2.fillPoly(cov, [np.round(np.array(pts) * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
    tone = float(np.exp(rng.uniform(np.log(0.015), np.log(0.4)))) * np.array([1.0, rng.uniform(0.6, 0.9), rng.uniform(0.35, 0.75)])
    strands = _stretched_noise(H, W, rng, (6, max(8, int(W / max(w, 1) * 40))), 0.45)
    albedo = strands[..., None] * tone[None, None].astype(np.float32)
    normal = _unit([rng.uniform(-0.3, 0.3), rng.uniform(0.2, 0.8), 1.0])
    return cov.astype(np.float32) / 255.0, albedo, normal


def _hand(H, W, box: FaceBox, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import cv2

    w = box.width
    side = rng.choice([-1.0, 1.0])
    # palm centre on the chin, the mouth or a cheek
    mx, my = box.mouth
    cx = mx + side * rng.uniform(0.0, 0.45) * w
    cy = my + rng.uniform(-0.15, 0.45) * (box.chin - box.eye_y)
    s = rng.uniform(0.4, 0.65) * w  # palm length
    ang = rng.uniform(-40, 40) + (0 if rng.random() < 0.7 else 90 * side)  # fingers up (or sideways)
    cov = np.zeros((H, W), np.uint8)
    sc = 16
    P = lambda x, y: (int(round(x * sc)), int(round(y * sc)))  # noqa: E731
    cv2.ellipse(cov, P(cx, cy), P(0.38 * s, 0.5 * s), ang, 0, 360, 255, -1, cv2.LINE_AA, shift=4)
    a = math.radians(ang - 90)
    u = np.array([math.cos(a), math.sin(a)])  # along the fingers (image coordinates)
    v = np.array([-u[1], u[0]])
    curl = rng.uniform(0.4, 1.0)
    for k, off in enumerate((-0.27, -0.09, 0.09, 0.27)):
        base = np.array([cx, cy]) + 0.35 * s * u + off * s * v
        tip = base + curl * (0.45 + 0.1 * (k in (1, 2))) * s * u
        cv2.line(cov, P(*base), P(*tip), 255, max(1, int(0.16 * s)), cv2.LINE_AA, shift=4)
    # the forearm, to the bottom of the frame
    wrist = np.array([cx, cy]) - 0.45 * s * u
    elbow = wrist - 3.0 * s * u + np.array([0, 2.0 * s])
    cv2.line(cov, P(*wrist), P(*elbow), 255, max(1, int(0.55 * s)), cv2.LINE_AA, shift=4)
    tone = rng.uniform(0.08, 0.6) * np.array([1.0, rng.uniform(0.62, 0.8), rng.uniform(0.45, 0.65)])
    albedo = _stretched_noise(H, W, rng, (12, 16), 0.08)[..., None] * tone[None, None].astype(np.float32)
    normal = _unit([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.0])
    return cov.astype(np.float32) / 255.0, albedo, normal


def _microphone(H, W, box: FaceBox, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    import cv2

    w = box.width
    mx, my = box.mouth
    r = rng.uniform(0.09, 0.18) * w
    cx = mx + rng.uniform(-0.4, 0.4) * w
    cy = my + rng.uniform(0.0, 0.55) * (box.chin - box.eye_y)
    cov = np.zeros((H, W), np.uint8)
    sc = 16
    P = lambda x, y: (int(round(x * sc)), int(round(y * sc)))  # noqa: E731
    tilt = math.radians(rng.uniform(-35, 35))
    end = (cx + math.sin(tilt) * 4 * w, cy + math.cos(tilt) * 4 * w)
    cv2.line(cov, P(cx, cy), P(*end), 255, max(1, int(rng.uniform(0.5, 0.9) * r)), cv2.LINE_AA, shift=4)
    cv2.circle(cov, P(cx, cy), int(round(r * sc)), 255, -1, cv2.LINE_AA, shift=4)
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    grille = 0.75 + 0.25 * np.cos(2 * math.pi * (xx + yy) / max(2.0, 0.12 * r)) * np.cos(
        2 * math.pi * (xx - yy) / max(2.0, 0.12 * r))
    tone = rng.uniform(0.02, 0.3)
    albedo = (tone * grille)[..., None].repeat(3, axis=2).astype(np.float32)
    normal = _unit([rng.uniform(-0.3, 0.3), rng.uniform(-0.1, 0.5), 1.0])
    return cov.astype(np.float32) / 255.0, albedo, normal


_DRAW = {"hair": _hair, "hand": _hand, "microphone": _microphone}


def draw_occluders(H: int, W: int, kinds: tuple[str, ...], seed: int, box: FaceBox,
                   light_at: Callable[[np.ndarray], np.ndarray], gamma: float, grey: bool = False
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The occluder layer of one image.

    Args:
        H, W: image size.
        kinds: occluders to draw (of :data:`OCCLUDERS`), drawn in that order (later ones in front).
        seed: the scene's ``occluder_seed``.
        box: where the face is.
        light_at: camera-frame unit normal (3,) -> linear camera value (3,) of a white diffuse surface there
            (the scene's light with exposure and white balance).
        gamma: the camera response ``display = linear ** (1 / gamma)``.
        grey: a grey camera: the layer's 3 channels are the luminance.

    Returns:
        display RGB (H, W, 3) float32 premultiplied by the coverage, and the coverage (H, W) float32 in [0, 1].
    """
    rgb = np.zeros((H, W, 3), np.float32)
    cov = np.zeros((H, W), np.float32)
    for i, k in enumerate(kinds):
        if k not in _DRAW:
            raise ValueError(f"unknown occluder {k!r}; known: {OCCLUDERS}")
        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(i,)))
        c, albedo, normal = _DRAW[k](H, W, box, rng)
        lin = albedo * np.asarray(light_at(normal), np.float32)[None, None]
        if grey:
            lin = np.repeat(lin @ LUMA[:, None], 3, axis=2)
        disp = apply_response(lin, gamma).astype(np.float32)
        rgb = c[..., None] * disp + (1 - c)[..., None] * rgb
        cov = c + (1 - c) * cov
    return rgb, cov
