"""Reading pixel intensities at sample positions: bilinear sampling with a small footprint.

Image values are floats in [0, 1] (uint8 / 255), linearised by the model's camera gamma where it has one.
Points are pixel coordinates (x right, y down) with the origin at the image's top-left corner, so pixel (i, j)
is read exactly at (i + 0.5, j + 0.5) (:data:`facelight_torch.camera.PIXEL_CENTRE`). Points outside the span of
pixel centres, or non-finite, give NaN, which the estimator treats as missing.

Example:
    >>> img = np.zeros((192, 168), np.float32)
    >>> img[20, 10] = 1.0
    >>> sample_bilinear(img, np.array([[10.5, 20.5], [10.0, 20.5]]))    # pixel (10, 20) at its centre; halfway
    array([1. , 0.5], dtype=float32)
"""
from __future__ import annotations

import numpy as np

from facelight_torch.camera import PIXEL_CENTRE
from facelight_torch.errors import InputError

__all__ = ["sample_bilinear", "sample_footprint", "sample_image", "sample_bilinear_torch", "FOOTPRINT", "point_spread",
           "footprint_radius", "DEFAULT_FOOTPRINT"]

#: the default sampling radius, in eye distances (every shipped config and model uses it)
DEFAULT_FOOTPRINT = 0.06

#: offsets (in units of the footprint radius) of the taps averaged by :func:`sample_footprint`
FOOTPRINT = np.array([[0.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


def sample_bilinear(image: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` at ``points``.

    Args:
        image: (H, W) or (H, W, C) float array.
        points: (J, 2) pixel x, y.

    Returns:
        (J,) or (J, C) float32; NaN where a point is non-finite or outside [0.5, W - 0.5] x [0.5, H - 0.5]
        (the pixel centres).

    Example:
        >>> img = np.arange(12, dtype=np.float32).reshape(2, 3, 2)       # (H, W, C) = (2, 3, 2)
        >>> sample_bilinear(img, np.array([[1.0, 0.5], [0.2, 0.5]]))     # halfway between pixels 0 and 1; outside
        array([[ 1.,  2.],
               [nan, nan]], dtype=float32)
    """
    img = np.asarray(image)
    if img.ndim not in (2, 3):
        raise InputError(f"image must be (H, W) or (H, W, C), got {img.shape}")
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise InputError(f"points must be (J, 2), got {pts.shape}")
    H, W = img.shape[:2]
    x, y = pts[:, 0] - PIXEL_CENTRE, pts[:, 1] - PIXEL_CENTRE  # pixel-index coordinates: centres at integers
    ok = np.isfinite(x) & np.isfinite(y) & (x >= 0) & (y >= 0) & (x <= W - 1) & (y <= H - 1)
    xs = np.where(ok, x, 0.0)
    ys = np.where(ok, y, 0.0)
    x0 = np.minimum(xs.astype(np.int64), W - 2 if W > 1 else 0)
    y0 = np.minimum(ys.astype(np.int64), H - 2 if H > 1 else 0)
    fx, fy = xs - x0, ys - y0
    x1 = np.minimum(x0 + 1, W - 1)
    y1 = np.minimum(y0 + 1, H - 1)
    if img.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    v = (img[y0, x0] * (1 - fx) * (1 - fy) + img[y0, x1] * fx * (1 - fy)
         + img[y1, x0] * (1 - fx) * fy + img[y1, x1] * fx * fy).astype(np.float32)
    if not ok.all():
        v[~ok] = np.nan
    return v


def point_spread(points: np.ndarray) -> float:
    """RMS distance of the finite points (J, 2) from their centroid (pixels): the face's scale as seen by the
    points.

    Example:
        >>> point_spread(np.array([[0.0, 0.0], [2.0, 0.0], [np.nan, 1.0]]))
        1.0
    """
    p = np.asarray(points, np.float64)
    x, y = p[:, 0], p[:, 1]
    fin = np.isfinite(x) & np.isfinite(y)
    if not fin.all():
        x, y = x[fin], y[fin]
    n = len(x)
    if n < 2:
        return 0.0
    sx, sy = x.sum() / n, y.sum() / n
    return float(np.sqrt(max((x @ x + y @ y) / n - sx * sx - sy * sy, 0.0)))


def footprint_radius(points: np.ndarray, footprint: float, eye_per_spread: float) -> float:
    """Sampling radius in pixels: ``footprint`` eye distances, the eye distance estimated from the spread of the
    points (J, 2) (``eye_per_spread`` = eye distance / :func:`point_spread`).

    Computing it from the points alone lets any client (and the ONNX model) reproduce it from ``points``.
    Not checked: the per-frame path (the samplers check ``points``).

    Example:
        >>> footprint_radius(np.array([[0.0, 0.0], [20.0, 0.0]]), DEFAULT_FOOTPRINT, eye_per_spread=2.0)  # spread 10
        1.2
    """
    return footprint * eye_per_spread * point_spread(points)


def sample_footprint(image: np.ndarray, points: np.ndarray, radius: float) -> np.ndarray:
    """Mean of bilinear samples over a small cross-shaped footprint of ``radius`` pixels (noise reduction).

    Args:
        image: float (H, W) or (H, W, C).
        points: (J, 2) pixel x, y.
        radius: footprint radius in pixels.

    Returns:
        (J,) or (J, C), the image's dtype; a position is NaN if any of its taps is.

    Example:
        >>> img = np.zeros((5, 5), np.float32); img[2, 2] = 5.0                  # one bright pixel, centre (2.5, 2.5)
        >>> sample_footprint(img, np.array([[2.5, 2.5], [0.6, 2.5]]), radius=1.0)   # 1 of 5 taps on it; one outside
        array([ 1., nan], dtype=float32)
    """
    if radius <= 0:
        return sample_bilinear(image, points)
    pts = np.asarray(points, np.float64)
    taps = (pts[None, :, :] + radius * FOOTPRINT[:, None, :]).reshape(-1, 2)
    v = sample_bilinear(image, taps)
    v = v.reshape((len(FOOTPRINT), pts.shape[0]) + v.shape[1:])
    return v.mean(axis=0)


def sample_image(image: np.ndarray, points: np.ndarray, radius: float, gamma: float = 1.0,
                 out: np.ndarray | None = None) -> np.ndarray:
    """The per-frame sampler: footprint means straight from a uint8 frame (compiled, exact bilinear).

    Args:
        image: uint8 (H, W) grey or (H, W, 3) BGR.
        points: (J, 2) pixel x, y.
        radius: footprint radius in pixels (see :func:`footprint_radius`).
        gamma: camera gamma; values are ``(v / 255) ** gamma`` (applied before interpolation, by a table).
        out: optional (J, C) float32 buffer to reuse.

    Returns:
        (J,) or (J, 3) float32 (channels in the image's order); NaN where a tap is outside or non-finite.
        Same values as :func:`sample_footprint` on ``image / 255``.

    Example:
        >>> img = np.full((4, 4, 3), 255, np.uint8); img[..., 0] = 51           # B = 0.2, G = R = 1
        >>> sample_image(img, np.array([[2.0, 2.0]]), radius=0.5)
        array([[0.2, 1. , 1. ]], dtype=float32)
        >>> sample_image(img.astype(np.float32), np.array([[2.0, 2.0]]), radius=0.5)
        Traceback (most recent call last):
        ...
        TypeError: image must be a uint8 numpy array, got float32
    """
    from facelight_torch.light.kernels import sample_u8

    if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
        raise TypeError(f"image must be a uint8 numpy array, got {getattr(image, 'dtype', type(image).__name__)}")
    if image.ndim == 2:
        img3 = image[:, :, None]
    elif image.ndim == 3 and image.shape[2] in (1, 3):
        img3 = image
    else:
        raise InputError(f"image must be (H, W) or (H, W, 3), got {image.shape}")
    pts = np.asarray(points, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise InputError(f"points must be (J, 2), got {pts.shape}")
    C = img3.shape[2]
    J = pts.shape[0]
    if out is None or out.shape != (J, C) or out.dtype != np.float32:
        out = np.empty((J, C), np.float32)
    sample_u8(img3, _lut(float(gamma)), np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]),
              float(radius) if radius > 0 else 0.0, out)
    return out[:, 0] if C == 1 else out


_LUTS: dict[float, np.ndarray] = {}


def _lut(gamma: float) -> np.ndarray:
    t = _LUTS.get(gamma)
    if t is None:
        from facelight_torch.light.kernels import gamma_lut

        t = _LUTS[gamma] = gamma_lut(gamma)
    return t


def sample_bilinear_torch(image: "Tensor", points: "Tensor") -> tuple["Tensor", "Tensor"]:
    """Differentiable, export-friendly bilinear sampling.

    Args:
        image: (C, H, W) float tensor.
        points: (J, 2) pixel x, y.

    Returns:
        values (J, C) (zero where invalid) and valid (J,) bool (finite and inside the image).

    Example:
        >>> import torch
        >>> img = torch.arange(6.0).reshape(1, 2, 3)                             # (C, H, W)
        >>> sample_bilinear_torch(img, torch.tensor([[1.0, 0.5], [9.0, 0.5]]))
        (tensor([[0.5000],
                [0.0000]]), tensor([ True, False]))
    """
    import torch  # only here: the numpy sampling (and torch-free inference) never imports torch

    if image.ndim != 3:
        raise InputError(f"image must be (C, H, W), got {tuple(image.shape)}")
    if points.ndim != 2 or points.shape[-1] != 2:
        raise InputError(f"points must be (J, 2), got {tuple(points.shape)}")
    C, H, W = image.shape
    x, y = points[:, 0] - PIXEL_CENTRE, points[:, 1] - PIXEL_CENTRE  # pixel-index coordinates
    valid = torch.isfinite(x) & torch.isfinite(y) & (x >= 0) & (y >= 0) & (x <= W - 1) & (y <= H - 1)
    xs = torch.where(valid, x, torch.zeros_like(x))
    ys = torch.where(valid, y, torch.zeros_like(y))
    x0f = torch.clamp(torch.floor(xs), max=float(max(W - 2, 0)))
    y0f = torch.clamp(torch.floor(ys), max=float(max(H - 2, 0)))
    fx, fy = xs - x0f, ys - y0f
    x0, y0 = x0f.long(), y0f.long()
    x1 = torch.clamp(x0 + 1, max=W - 1)
    y1 = torch.clamp(y0 + 1, max=H - 1)
    flat = image.reshape(C, H * W)
    def g(yy, xx):
        return flat[:, yy * W + xx].T  # (J, C)
    v = (g(y0, x0) * ((1 - fx) * (1 - fy))[:, None] + g(y0, x1) * (fx * (1 - fy))[:, None]
         + g(y1, x0) * ((1 - fx) * fy)[:, None] + g(y1, x1) * (fx * fy)[:, None])
    v = torch.where(valid[:, None], v, torch.zeros_like(v))
    return v, valid
