"""The camera model of the synthetic renders: response curve, background, sensor noise, quantisation and JPEG."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from facelight_torch.errors import FacelightError
from facelight_torch.synth.background import background_linear
from facelight_torch.synth.skin import LUMA

if TYPE_CHECKING:
    from facelight_torch.synth.config import CameraConfig
    from facelight_torch.synth.scene import Scene

__all__ = ["apply_response", "inverse_response", "finish_image"]


def apply_response(linear: np.ndarray, gamma: float) -> np.ndarray:
    """Camera response ``clip(x, 0, 1) ** (1 / gamma)``.

    Example:
        >>> apply_response(np.array([0.25, 2.0]), 2.0)
        array([0.5, 1. ])
    """
    return np.clip(linear, 0.0, 1.0) ** (1.0 / gamma)


def inverse_response(display: np.ndarray, gamma: float) -> np.ndarray:
    """Inverse of :func:`apply_response` on [0, 1]: ``clip(x, 0, 1) ** gamma``, same shape (...) as ``display``.

    Example:
        >>> round(float(inverse_response(apply_response(np.array(0.25), 2.2), 2.2)), 12)
        0.25
    """
    return np.clip(display, 0.0, 1.0) ** gamma



def finish_image(rgb: np.ndarray, alpha: np.ndarray, scene: "Scene", camera: "CameraConfig",
                 overlay: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Background, occluders, sensor noise, quantisation and JPEG: premultiplied display RGB -> uint8 BGR.

    Args:
        rgb: (H, W, 3) float32 display values premultiplied by coverage (from the rasteriser).
        alpha: (H, W) float32 coverage.
        scene: the image's random choices (background level and seed, gamma, noise levels and seed, JPEG quality).
        camera: the camera section (``colour`` selects colour or grey output).
        overlay: optional occluder layer (display RGB (H, W, 3) premultiplied by its coverage, coverage (H, W)),
            composited over face and background (:mod:`facelight_torch.synth.occluders`).

    Returns:
        (H, W, 3) uint8 BGR; grey mode: 3 equal channels.
    """
    import cv2

    cc = camera
    H, W = alpha.shape
    bg = background_linear(H, W, scene.background, scene.background_seed, scene.textured_background)
    if not cc.colour:  # grey: the picture's one channel (channel 0 of the inputs; the output repeats it)
        bg = bg @ LUMA[:, None]
        rgb = rgb[..., :1]
    disp = rgb + (1 - alpha)[..., None] * apply_response(bg, scene.gamma)
    if overlay is not None:  # occluders in front of face and background (display values, premultiplied)
        o_rgb, o_alpha = overlay
        disp = (o_rgb if cc.colour else o_rgb[..., :1]) + (1 - o_alpha)[..., None] * disp
    lin = inverse_response(disp, scene.gamma)
    nrng = np.random.default_rng(scene.noise_seed)
    sigma = np.sqrt(scene.shot_noise * lin + scene.read_noise ** 2)
    lin = lin + sigma * nrng.standard_normal(lin.shape).astype(np.float32)
    out = np.clip(np.rint(apply_response(lin, scene.gamma) * 255.0), 0, 255).astype(np.uint8)
    out = np.ascontiguousarray(out[..., ::-1] if cc.colour else out[..., 0])
    if scene.jpeg_quality > 0:
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, scene.jpeg_quality])
        if not ok:
            raise FacelightError(f"JPEG encoding failed for image {scene.index}")
        out = cv2.imdecode(buf, cv2.IMREAD_COLOR if cc.colour else cv2.IMREAD_GRAYSCALE)
    if out.ndim == 2:
        out = np.repeat(out[..., None], 3, axis=2)
    return np.ascontiguousarray(out)
