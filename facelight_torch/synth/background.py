"""The backgrounds of the synthetic renders (linear RGB behind the face): a smooth level (the Yale-like crops) or a
textured room (full frames: walls and shelves as rectangles, a bright window, multi-scale texture, edges).

Both depend only on the scene's ``background`` level and ``background_seed``, so a render is deterministic.

Example:
    >>> bg = background_linear(48, 64, np.full(3, 0.2), seed=3, textured=True)
    >>> bg.shape, bg.dtype, bool((bg >= 0).all())
    ((48, 64, 3), dtype('float32'), True)
"""
from __future__ import annotations

import numpy as np

__all__ = ["background_linear"]


def _smooth(H: int, W: int, level: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    import cv2

    grid = np.exp(0.35 * rng.standard_normal((4, 4, 1)))
    return cv2.resize(grid.astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)[..., None] * level


def _fractal(H: int, W: int, rng: np.random.Generator, scales=(3, 9, 27, 81), amp=(0.35, 0.2, 0.12, 0.08)) -> np.ndarray:
    """(H, W) float32 log-normal texture: random grids of several sizes, resized and summed in the log."""
    import cv2

    log = np.zeros((H, W), np.float32)
    for n, a in zip(scales, amp):
        g = rng.standard_normal((n, max(2, round(n * W / H)))).astype(np.float32)
        log += a * cv2.resize(g, (W, H), interpolation=cv2.INTER_CUBIC)
    return np.exp(log)


def _textured(H: int, W: int, level: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    import cv2

    def colour() -> np.ndarray:
        c = np.exp(0.35 * rng.standard_normal(3))
        return (c / c.mean()).astype(np.float32)

    img = np.empty((H, W, 3), np.float32)
    img[:] = level * colour()
    # a vertical gradient (light from the ceiling or a lamp)
    ramp = np.linspace(1 + rng.uniform(-0.4, 0.4), 1 + rng.uniform(-0.4, 0.4), H, dtype=np.float32)
    img *= ramp[:, None, None]
    # walls, doors, shelves, furniture: rectangles of other colours and levels
    for _ in range(int(rng.integers(2, 8))):
        x0, x1 = np.sort(rng.integers(-W // 4, W + W // 4, 2))
        y0, y1 = np.sort(rng.integers(-H // 4, H + H // 4, 2))
        lv = float(np.clip(rng.lognormal(np.log(max(level.mean(), 0.03)), 0.6), 0.005, 0.8))
        cv2.rectangle(img, (int(x0), int(y0)), (int(x1), int(y1)), (lv * colour()).tolist(), -1)
    # a bright window (often clipped by the camera)
    if rng.random() < 0.35:
        x0 = int(rng.integers(0, W)); y0 = int(rng.integers(0, H // 2))
        w = int(rng.integers(W // 8, W // 3)); h = int(rng.integers(H // 6, H // 2))
        cv2.rectangle(img, (x0, y0), (x0 + w, y0 + h), [float(rng.uniform(0.6, 1.5))] * 3, -1)
    # edges and thin structures (frames, cables, shelves)
    for _ in range(int(rng.integers(0, 6))):
        p0 = (int(rng.integers(0, W)), int(rng.integers(0, H)))
        p1 = (int(rng.integers(0, W)), int(rng.integers(0, H)))
        lv = float(rng.uniform(0.0, 0.5))
        cv2.line(img, p0, p1, (lv * colour()).tolist(), int(rng.integers(1, 6)), cv2.LINE_AA)
    img *= _fractal(H, W, rng)[..., None]
    # out of focus: the face is the focus plane
    k = int(rng.integers(0, 3)) * 2 + 1
    if k > 1:
        img = cv2.GaussianBlur(img, (k, k), 0)
    return np.clip(img, 0.0, None)


def background_linear(H: int, W: int, level: np.ndarray, seed: int, textured: bool = False) -> np.ndarray:
    """Linear RGB background (H, W, 3) of mean level about ``level`` (3,) (float32 when textured).

    Args:
        H, W: image size.
        level: (3,) linear level (and tint) of the scene's background.
        seed: the scene's ``background_seed``.
        textured: a textured room instead of the smooth field.
    """
    rng = np.random.default_rng(seed)
    if textured:
        return _textured(H, W, np.asarray(level, np.float32), rng)
    return _smooth(H, W, np.asarray(level), rng)  # the level's own dtype: the earlier renders' exact values
