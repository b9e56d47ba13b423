"""Shadow rays against a triangle mesh through Embree 4's C API: the ray cast of ``trimesh.ray.ray_pyembree``
(embreex) with the same scene, the same float32 rays and so the same hits, without its per-element copy.

embreex (what trimesh casts with) fills Embree's vertex and index buffers one numpy scalar at a time (about 3.7 ms
CPU for the 6736-triangle SFM mesh, more than Embree's own BVH build) and trimesh wraps every query in a new mesh
object, hashes and unit-vector passes. Here the library that the embreex wheel ships (``embreex.libs/libembree4*``)
is called directly with ctypes: the buffers are filled with one ``memmove`` each, the scene is built with
embreex's settings (robust flag, default build quality: ``RTC_BUILD_QUALITY_LOW`` moved hits in a test, so it is
not used), and the rays are cast in one compiled loop (numba calling ``rtcOccluded1``; embreex's loop calls
``rtcIntersect1`` and reports a hit when a triangle was found: for a shadow ray both say whether anything lies on
the ray in ``[0, 1e37]``). :class:`MeshRayCaster` maps the mesh and the rays exactly as trimesh does (shifted to the
mesh's minimum corner, scaled to a 100-unit box diagonal, rounded to float32, directions unitised by
``trimesh.util.unitize``), so :meth:`MeshRayCaster.intersects_any` returns trimesh's
``RayMeshIntersector.intersects_any`` bit for bit (``tests/test_synth_embree.py``). When the library cannot be
loaded, :func:`available` is False and the callers use trimesh.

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

__all__ = ["available", "MeshRayCaster"]

_RTC_SCENE_FLAG_ROBUST = 1 << 2
_RTC_GEOMETRY_TYPE_TRIANGLE = 0
_RTC_BUFFER_TYPE_INDEX, _RTC_BUFFER_TYPE_VERTEX = 0, 1
_RTC_FORMAT_UINT3, _RTC_FORMAT_FLOAT3 = 0x5003, 0x9003
#: embreex's ray: ``tnear`` 0, ``tfar`` 1e37 (as float32), every mask bit
_TFAR = np.float32(1e37)

_LIB: dict[str, Any] = {}


def _library_path() -> str | None:
    """The Embree 4 library of the installed embreex wheel (``embreex.libs/libembree4*``), or None."""
    try:
        import embreex
    except ImportError:
        return None
    hits = sorted(glob.glob(os.path.join(os.path.dirname(embreex.__file__) + ".libs", "libembree4*")))
    return hits[0] if hits else None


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
        }
        device = funcs["new_device"](None)
        if not device:
            return None
    except (OSError, AttributeError):
        return None
    _LIB.update(funcs)
    _LIB["device"] = device
    import llvmlite.binding as llvm

    llvm.load_library_permanently(path)  # the compiled loop links rtcOccluded1 by name (so numba can cache it)
    _LIB["ok"] = True
    return _LIB


def _occluded_loop_fn() -> Any:
    """The compiled ray loop (numba, cached on disk), defined on first use so that importing this module does
    not import numba."""
    if "loop" not in _LIB:
        from facelight_torch.synth import embree_loop

        _LIB["loop"] = embree_loop.occluded_loop
    return _LIB["loop"]


def available() -> bool:
    """True when Embree's library could be loaded (else the callers cast with trimesh)."""
    return _load() is not None


def _aligned_ray() -> np.ndarray:
    """A 16-byte aligned (12,) uint32 view for one RTCRay."""
    raw = np.zeros(16 + 12, np.uint32)
    skip = (-raw.ctypes.data % 16) // 4
    return raw[skip: skip + 12]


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
        self._ray = _aligned_ray()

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
        out = np.zeros(len(o), np.bool_)
        _occluded_loop_fn()(int(self._scene), o, d, self._ray, out)
        return out
