"""Shadow rays against a triangle mesh through Embree 4's C API: the ray cast of ``trimesh.ray.ray_pyembree``
(embreex) with the same scene, the same float32 rays and so the same hits, without its per-element copy.

embreex (what trimesh casts with) fills Embree's vertex and index buffers one numpy scalar at a time (about 3.7 ms
CPU for the 6736-triangle SFM mesh, more than Embree's own BVH build) and trimesh wraps every query in a new mesh
object, hashes and unit-vector passes. Here the library that the embreex wheel ships (``embreex.libs/libembree4*``)
is called directly with ctypes: the buffers are filled with one ``memmove`` each, the scene is built with
embreex's settings (robust flag, default build quality: ``RTC_BUILD_QUALITY_LOW`` moved hits in a test, so it is
not used), and the rays are cast 16 at a time (``rtcOccluded16`` on packets filled by numpy). embreex's loop calls
``rtcIntersect1`` per ray and reports a hit when a triangle was found; both say whether anything lies on the ray in
``[0, 1e37]``, and 311 302 shadow rays of 32 renders gave the same answers with packets of 4, 8 and 16.
:class:`MeshRayCaster` maps the mesh and the rays exactly as trimesh does (shifted to the mesh's minimum corner,
scaled to a 100-unit box diagonal, rounded to float32, directions unitised by ``trimesh.util.unitize``), so
:meth:`MeshRayCaster.intersects_any` gives trimesh's ``RayMeshIntersector.intersects_any`` ray for ray
(``tests/test_synth_embree.py``; it is the same library, so the same CPU-specific kernels). When the library
cannot be loaded, :func:`available` is False and the callers use trimesh.

Example:
    >>> import trimesh
    >>> box = trimesh.creation.box()
    >>> caster = MeshRayCaster(box.vertices, box.faces)
    >>> caster.intersects_any(np.array([[0.0, 0.0, -2.0], [0.0, 2.0, -2.0]]), np.array([[0.0, 0.0, 1.0]] * 2))
    array([ True, False])
"""
from __future__ import annotations

import ctypes
import glob
import os
from typing import Any

import numpy as np

from facelight_torch.errors import FacelightError

__all__ = ["available", "warm_up", "MeshRayCaster"]

_RTC_SCENE_FLAG_ROBUST = 1 << 2
_RTC_GEOMETRY_TYPE_TRIANGLE = 0
_RTC_BUFFER_TYPE_INDEX, _RTC_BUFFER_TYPE_VERTEX = 0, 1
_RTC_FORMAT_UINT3, _RTC_FORMAT_FLOAT3 = 0x5003, 0x9003
#: embreex's ray: ``tnear`` 0, ``tfar`` 1e37 (as float32), every mask bit
_TFAR = np.float32(1e37)

_LIB: dict[str, Any] = {}


def _library_path() -> str | None:
    """The Embree 4 library embreex uses: the wheel's own (``embreex.libs/libembree4*``), else a system
    ``libembree4`` (embreex built against it), or None."""
    try:
        import embreex
    except ImportError:
        return None
    hits = sorted(glob.glob(os.path.join(os.path.dirname(embreex.__file__) + ".libs", "libembree4*")))
    if hits:
        return hits[0]
    import ctypes.util

    return ctypes.util.find_library("embree4")


def _load() -> dict[str, Any] | None:
    """The library's functions and this process's device (made once), or None when it cannot be loaded."""
    if "ok" in _LIB:
        return _LIB if _LIB["ok"] else None
    _LIB["ok"] = False
    path = _library_path()
    if path is None:
        return None
    try:
        lib = ctypes.CDLL(path)
        vp, u32, sz, i32 = ctypes.c_void_p, ctypes.c_uint, ctypes.c_size_t, ctypes.c_int

        def fn(name: str, res: Any, *args: Any) -> Any:
            f = getattr(lib, name)
            f.restype, f.argtypes = res, list(args)
            return f

        funcs = {
            "new_device": fn("rtcNewDevice", vp, ctypes.c_char_p),
            "new_scene": fn("rtcNewScene", vp, vp),
            "set_scene_flags": fn("rtcSetSceneFlags", None, vp, i32),
            "new_geometry": fn("rtcNewGeometry", vp, vp, i32),
            "new_buffer": fn("rtcSetNewGeometryBuffer", vp, vp, i32, u32, i32, sz, sz),
            "commit_geometry": fn("rtcCommitGeometry", None, vp),
            "attach_geometry": fn("rtcAttachGeometry", u32, vp, vp),
            "release_geometry": fn("rtcReleaseGeometry", None, vp),
            "commit_scene": fn("rtcCommitScene", None, vp),
            "release_scene": fn("rtcReleaseScene", None, vp),
            "occluded16": fn("rtcOccluded16", None, vp, vp, vp, vp),
            "device_error": fn("rtcGetDeviceError", i32, vp),
        }
        device = funcs["new_device"](None)
        if not device:
            return None
    except (OSError, AttributeError):
        return None
    _LIB.update(funcs)
    _LIB["device"] = device
    _LIB["ok"] = True
    return _LIB


def available() -> bool:
    """True when Embree's library could be loaded (else the callers cast with trimesh)."""
    return _load() is not None


def warm_up() -> bool:
    """Load the library, make this process's Embree device and cast a first ray now (a renderer does it while it
    is set up, not in its first shadow ray). Returns :func:`available`."""
    if not available():
        return False
    with MeshRayCaster(np.eye(3), np.array([[0, 1, 2]])) as caster:
        caster.intersects_any(np.zeros((1, 3)), np.ones((1, 3)))
    return True


#: rays per ``rtcOccluded16`` call; an RTCRay16 is 12 fields x 16 lanes of 4 bytes (origin xyz, tnear, direction
#: xyz, time, tfar, mask, id, flags), 64-byte aligned
_LANES = 16
_FIELDS = 12


def _aligned(n: int, dtype: Any) -> np.ndarray:
    """A 64-byte aligned (n,) array of zeros."""
    item = np.dtype(dtype).itemsize
    raw = np.zeros(n + 64 // item, dtype)
    skip = (-raw.ctypes.data % 64) // item
    return raw[skip: skip + n]


class MeshRayCaster:
    """An Embree scene of one triangle mesh, with trimesh's mapping of mesh and rays (see the module docstring).

    Args:
        vertices: (V, 3) float vertices.
        faces: (F, 3) int triangles.

    Raises:
        FacelightError: Embree's library cannot be loaded (check :func:`available` first).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray) -> None:
        lib = _load()
        if lib is None:
            raise FacelightError("Embree 4 library of the embreex package not found (pip install embreex)")
        self._lib = lib
        v = np.asarray(vertices, np.float64)
        f = np.asarray(faces)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise ValueError(f"vertices must be (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
        # trimesh: RayMeshIntersector scales to a box of diagonal 100 (the bounds of the referenced vertices),
        # _EmbreeWrap shifts by the minimum of all vertices and rounds to float32
        used = np.zeros(len(v), bool)
        used[f.reshape(-1)] = True
        ref = v[used]
        extents = np.ptp(np.array([ref.min(axis=0), ref.max(axis=0)]), axis=0)
        diag = float((extents ** 2).sum() ** 0.5)
        self.scale = 100.0 / (diag if diag >= 1e-12 else 1.0)  # trimesh's tol.zero, scale 1 for a point
        self.origin = v.min(axis=0)
        scaled = ((v - self.origin) * self.scale).astype(np.float32)
        dev = lib["device"]
        self._scene = lib["new_scene"](dev)
        lib["set_scene_flags"](self._scene, _RTC_SCENE_FLAG_ROBUST)
        geom = lib["new_geometry"](dev, _RTC_GEOMETRY_TYPE_TRIANGLE)
        vbuf = np.zeros((len(v), 4), np.float32)  # embreex's layout: float3 with a 16-byte stride
        vbuf[:, :3] = scaled
        ptr = lib["new_buffer"](geom, _RTC_BUFFER_TYPE_VERTEX, 0, _RTC_FORMAT_FLOAT3, 16, len(v))
        ctypes.memmove(ptr, vbuf.ctypes.data, vbuf.nbytes)
        ibuf = np.ascontiguousarray(f.astype(np.int32).view(np.uint32))
        ptr = lib["new_buffer"](geom, _RTC_BUFFER_TYPE_INDEX, 0, _RTC_FORMAT_UINT3, 12, len(f))
        ctypes.memmove(ptr, ibuf.ctypes.data, ibuf.nbytes)
        lib["commit_geometry"](geom)
        lib["attach_geometry"](self._scene, geom)
        lib["release_geometry"](geom)
        lib["commit_scene"](self._scene)
        err = lib["device_error"](dev)
        if err:
            self.close()
            raise FacelightError(f"Embree could not build the scene of {len(v)} vertices, {len(f)} triangles "
                                 f"(RTCError {err})")
        self._rays = np.zeros((0, _FIELDS, _LANES), np.float32)  # packets, grown on demand
        self._valid = np.zeros((0, _LANES), np.int32)

    def close(self) -> None:
        """Release the scene."""
        if getattr(self, "_scene", None):
            self._lib["release_scene"](self._scene)
            self._scene = None

    def __del__(self) -> None:
        self.close()

    def __enter__(self) -> "MeshRayCaster":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def intersects_any(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Whether each ray hits the mesh: trimesh's ``RayMeshIntersector.intersects_any``.

        Args:
            origins: (n, 3) ray origins (mesh units).
            directions: (n, 3) ray directions (unitised here, as trimesh does).

        Returns:
            (n,) bool.
        """
        from trimesh.util import unitize

        if self._scene is None:
            raise RuntimeError("MeshRayCaster is closed")
        o = np.array(origins, dtype=np.float32)
        d = np.array(directions, dtype=np.float32)
        if o.ndim != 2 or o.shape[1] != 3 or o.shape != d.shape:
            raise ValueError(f"origins and directions must both be (n, 3), got {o.shape} and {d.shape}")
        d = np.ascontiguousarray(unitize(d).astype(np.float32))
        o = np.ascontiguousarray(((np.array(o, dtype=np.float64) - self.origin) * self.scale).astype(np.float32))
        return self._occluded(o, d)

    def _occluded(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """``rtcOccluded16`` over packets of the scene-space float32 rays o, d (n, 3): (n,) bool."""
        n = len(o)
        npk = -(-n // _LANES)
        if len(self._rays) < npk:  # grow the packet buffers (aligned: Embree's packet loads need it)
            self._rays = _aligned(npk * _FIELDS * _LANES, np.float32).reshape(npk, _FIELDS, _LANES)
            u = self._rays.view(np.uint32)
            u[:, 9] = 0xFFFFFFFF  # mask; tnear, time, id and flags stay 0 (a query only writes tfar)
            self._valid = _aligned(2 * _LANES, np.int32).reshape(2, _LANES)  # a full packet, the last one
            self._valid[0] = -1
        rays, valid = self._rays, self._valid
        full, rem = divmod(n, _LANES)
        m = full * _LANES
        rays[:full, 0:3] = o[:m].reshape(full, _LANES, 3).transpose(0, 2, 1)  # lanes last
        rays[:full, 4:7] = d[:m].reshape(full, _LANES, 3).transpose(0, 2, 1)
        if rem:
            rays[full, 0:3, :rem] = o[m:].T
            rays[full, 4:7, :rem] = d[m:].T
            valid[1] = 0
            valid[1, :rem] = -1
        rays[:npk, 8] = _TFAR
        call, scene = self._lib["occluded16"], self._scene
        r0, step, v_full = rays.ctypes.data, _FIELDS * _LANES * 4, valid.ctypes.data
        for k in range(full):
            call(v_full, scene, r0 + k * step, None)
        if rem:
            call(v_full + _LANES * 4, scene, r0 + full * step, None)
        err = self._lib["device_error"](self._lib["device"])
        if err:
            raise FacelightError(f"Embree's ray query failed (RTCError {err})")
        return rays[:npk, 8].reshape(-1)[:n] < 0  # Embree 4 sets tfar to -inf on a hit
