"""The compiled loop of :mod:`facelight_torch.synth.embree`: one ``rtcOccluded1`` per ray (numba, cached on disk).

``rtcOccluded1`` is linked by name (:class:`numba.types.ExternalFunction`), so the library must be loaded into the
process first (``llvmlite.binding.load_library_permanently``, done by :func:`facelight_torch.synth.embree.available`
before this module is imported); the pointers are passed as 64-bit integers (the registers of ``void*`` in the
x86-64 and arm64 calling conventions).
"""
from __future__ import annotations

import numpy as np
from numba import njit, types

__all__ = ["occluded_loop"]

_rtc_occluded1 = types.ExternalFunction("rtcOccluded1", types.void(types.uint64, types.uint64, types.uint64))
_TFAR = np.float32(1e37)  # embreex's ray: tnear 0, tfar 1e37 (as float32), every mask bit


@njit(cache=True, nogil=True)
def occluded_loop(scene, origins, dirs, ray, out):  # pragma: no cover - compiled
    """For each ray i (origins, dirs (n, 3) float32): ``out[i] = ``whether anything of ``scene`` lies on it in
    [0, 1e37]. ``ray`` is a 16-byte aligned (12,) uint32 buffer for one RTCRay (48 bytes)."""
    f = ray.view(np.float32)
    addr = np.uint64(ray.ctypes.data)
    sc = np.uint64(scene)
    for i in range(origins.shape[0]):
        f[0] = origins[i, 0]
        f[1] = origins[i, 1]
        f[2] = origins[i, 2]
        f[3] = 0.0  # tnear
        f[4] = dirs[i, 0]
        f[5] = dirs[i, 1]
        f[6] = dirs[i, 2]
        f[7] = 0.0  # time
        f[8] = _TFAR
        ray[9] = 0xFFFFFFFF  # mask
        ray[10] = 0  # id
        ray[11] = 0  # flags
        _rtc_occluded1(sc, addr, np.uint64(0))
        out[i] = f[8] < 0  # Embree 4 sets tfar to -inf on a hit
