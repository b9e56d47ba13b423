"""Differentiable SH shading (kornia style: plain functions plus thin ``nn.Module`` wrappers).

A surface point's radiance transfer ``t`` (K SH coefficients, see CONVENTIONS.md) and a light's SH ``E`` give
the outgoing intensity ``t . E``. For RGB light (3, K) every point gets three values (R, G, B). The same
operation serves the face RTFs (``I = T E``), object PRT (vertex colours) and dense per-pixel transfer maps.

Every function is differentiable in both arguments and uses only matmul/broadcasting (exportable to ONNX).

Example:
    >>> T = torch.randn(100, 9)                 # (N, K) transfer
    >>> E = torch.randn(3, 9)                   # (3, K) RGB light
    >>> sh_shading(T, E).shape                  # (N, 3)
    torch.Size([100, 3])
    >>> sh_shading_image(torch.randn(2, 8, 8, 9), E).shape   # dense maps -> (B, 3, H, W)
    torch.Size([2, 3, 8, 8])
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from facelight_torch.errors import InputError

__all__ = ["sh_shading", "sh_shading_image", "SHShading", "SHShadingImage"]


def _check_tensor(x: object, name: str) -> Tensor:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be floating point, got {x.dtype}")
    return x


def _light_rows(light: Tensor, K: int, batch: int | None) -> Tensor:
    """Light as (C, K) or (B, C, K); grey (K,) becomes (1, K)."""
    _check_tensor(light, "light")
    if light.shape[-1] != K:
        raise InputError(f"light must have K={K} coefficients in its last dimension (same as transfer), "
                         f"got shape {tuple(light.shape)}")
    if light.ndim == 1:
        return light[None]
    if light.ndim == 2:
        return light
    if light.ndim == 3:
        if batch is not None and light.shape[0] not in (1, batch):
            raise InputError(f"light batch {light.shape[0]} does not match transfer batch {batch}")
        return light
    raise InputError(f"light must be (K,), (C, K) or (B, C, K), got {tuple(light.shape)}")


def sh_shading(transfer: Tensor, light: Tensor) -> Tensor:
    """Shade points: ``out[..., n, c] = sum_k transfer[..., n, k] * light[..., c, k]``.

    Args:
        transfer: (N, K) or (B, N, K) per-point transfer (RTF / PRT) coefficients.
        light: (K,) grey, (C, K) (C = 3: rows R, G, B) or (B, C, K) per-batch light.

    Returns:
        (N, C) for (N, K) transfer with unbatched light; (B, N, C) when either input is batched.

    Raises:
        TypeError: non-tensor or integer inputs. InputError (a ValueError): mismatched K or batch, wrong ranks.

    Example:
        >>> sh_shading(torch.eye(4), torch.arange(12.).reshape(3, 4))   # row n = light[:, n]
        tensor([[ 0.,  4.,  8.],
                [ 1.,  5.,  9.],
                [ 2.,  6., 10.],
                [ 3.,  7., 11.]])
    """
    _check_tensor(transfer, "transfer")
    if transfer.ndim not in (2, 3):
        raise InputError(f"transfer must be (N, K) or (B, N, K), got {tuple(transfer.shape)}")
    K = transfer.shape[-1]
    batch = transfer.shape[0] if transfer.ndim == 3 else None
    E = _light_rows(light, K, batch).to(transfer.dtype)
    # (..., N, K) @ (..., K, C) -> (..., N, C)
    return transfer @ E.transpose(-1, -2)


def sh_shading_image(transfer_map: Tensor, light: Tensor) -> Tensor:
    """Shade a dense per-pixel transfer map into an image (kornia layout, channels first).

    Args:
        transfer_map: (H, W, K) or (B, H, W, K) per-pixel transfer.
        light: (K,), (C, K) or (B, C, K).

    Returns:
        (B, C, H, W) image (B = 1 for an unbatched map and light).

    Example:
        >>> sh_shading_image(torch.ones(4, 5, 9), torch.ones(3, 9)).shape
        torch.Size([1, 3, 4, 5])
    """
    _check_tensor(transfer_map, "transfer_map")
    if transfer_map.ndim == 3:
        transfer_map = transfer_map[None]
    if transfer_map.ndim != 4:
        raise InputError(f"transfer_map must be (H, W, K) or (B, H, W, K), got {tuple(transfer_map.shape)}")
    B, H, W, K = transfer_map.shape
    E = _light_rows(light, K, B).to(transfer_map.dtype)
    out = sh_shading(transfer_map.reshape(B, H * W, K), E if E.ndim == 3 else E[None])  # (B, HW, C)
    return out.transpose(1, 2).reshape(B, -1, H, W)


class SHShading(nn.Module):
    """Module form of :func:`sh_shading`: ``forward(transfer (N, K) | (B, N, K), light) -> (N, C) | (B, N, C)``.

    Example:
        >>> SHShading()(torch.randn(10, 25), torch.randn(3, 25)).shape
        torch.Size([10, 3])
    """

    def forward(self, transfer: Tensor, light: Tensor) -> Tensor:
        """:func:`sh_shading`: transfer (N, K) or (B, N, K), light (K,), (C, K) or (B, C, K) -> (N, C) | (B, N, C)."""
        return sh_shading(transfer, light)


class SHShadingImage(nn.Module):
    """Module form of :func:`sh_shading_image`: ``forward(map (H, W, K) | (B, H, W, K), light) -> (B, C, H, W)``.

    Example:
        >>> SHShadingImage()(torch.ones(2, 4, 5, 9), torch.ones(9)).shape      # grey light: C = 1
        torch.Size([2, 1, 4, 5])
    """

    def forward(self, transfer_map: Tensor, light: Tensor) -> Tensor:
        """:func:`sh_shading_image`: map (H, W, K) or (B, H, W, K), light (K,), (C, K) or (B, C, K) -> (B, C, H, W)."""
        return sh_shading_image(transfer_map, light)
