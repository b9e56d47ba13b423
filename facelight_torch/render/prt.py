"""Precomputed radiance transfer (PRT) of meshes: per-vertex SH transfer vectors with shadowing, and a disk cache.

Definition (diffuse, shadowed, no interreflections). For a vertex ``p`` with unit normal ``n``::

    T_k(p) = integral over the sphere of  V(p, w) * max(n . w, 0) * Y_k(w)  dw          (k = 0..K-1)

where ``V`` is 1 when the ray from ``p`` in direction ``w`` escapes (hits neither the object itself nor any of
the extra occluder meshes, e.g. the head proxy) and 0 otherwise, and ``Y_k`` is the real SH basis of
:mod:`facelight_torch.light.sh`. With a light given as radiance SH ``E`` (K,) the vector ``T . E`` is the **irradiance**
at the vertex. For an unoccluded vertex ``T_lm = A_l Y_lm(n)`` (``A_l`` = :func:`sh.clamped_cosine_bands`), so
``T . E`` equals ``sh.irradiance_from_radiance(E)`` evaluated at ``n``: the same convention.

**No 1/pi is folded in**: ``T`` carries no BRDF. A Lambertian surface of reflectance ``rho`` has outgoing radiance
``rho / pi * (T . E)``; facelight writes shading as ``albedo * (T . E)`` with ``albedo = rho / pi`` absorbed
into the scale of the light, which is harmless because the face (the light estimator) and the virtual objects
(the compositor) use the same ``albedo * (T . E)`` formula, so any constant cancels.

Monte Carlo: ``rays`` cosine-weighted directions per vertex (pdf ``cos / pi``) from a randomly shifted rank-1
(Fibonacci) lattice, i.e. stratified in both coordinates, with a per-vertex random shift from a fixed ``seed``.
By default the unoccluded part is exact (a control variate): ``T = A_l Y_lm(n) - pi / N * sum_{blocked i} Y(w_i)``,
so unoccluded vertices carry no noise at all; ``exact_unoccluded=False`` gives the plain estimator
``pi / N * sum_{free i} Y(w_i)``. Ray origins are offset along the normal (``offset``, default 1e-3 of the
object's bounding-box diagonal) to avoid self-hit acne. Rays are cast with embreex (Embree) when available, else
with trimesh's ray module.

Cache: results are stored in ``$FACELIGHT_CACHE/prt`` (default ``~/.cache/facelight/prt``) as ``<sha256>.npy``,
keyed by the mesh, normals and occluder bytes, degree, rays, seed, options and :data:`PRT_VERSION`; files are
written atomically, and an unreadable cache file is recomputed.

Example:
    >>> import trimesh
    >>> s = trimesh.creation.icosphere(3)
    >>> T = compute_transfer(s.vertices, s.faces, degree=2, rays=64)      # (642, 9) float32
    >>> from facelight_torch.light.sh import project_directional
    >>> E = project_directional(torch.tensor([0., 0., 1.]), 2).numpy()     # light from the camera
    >>> irradiance = T @ E                                                 # (642,)
    >>> irradiance.shape
    (642,)

Benchmark: ``python -m facelight_torch.render.prt --bench`` (10k vertices x 256 rays, prints seconds).
"""
from __future__ import annotations

import hashlib
import math
import os
import time
import warnings
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from facelight_torch.atomic import atomic_path
from facelight_torch.errors import InputError
from facelight_torch.light.sh_numpy import band_index, clamped_cosine_values, num_coeffs, sh_basis_np

__all__ = [
    "PRT_VERSION",
    "compute_transfer",
    "cosine_lattice",
    "default_cache_dir",
    "cached_arrays",
    "library_version",
    "RayCaster",
    "vertex_normals",
    "bench",
]

PRT_VERSION = 1
MAX_PRT_DEGREE = 4
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0

MeshLike = "trimesh.Trimesh | tuple[np.ndarray, np.ndarray]"


def default_cache_dir() -> Path:
    """``$FACELIGHT_CACHE/prt`` when the variable is set, else ``~/.cache/facelight/prt``.

    Example:
        >>> default_cache_dir().name
        'prt'
    """
    env = os.environ.get("FACELIGHT_CACHE")
    root = Path(env).expanduser() if env else Path.home() / ".cache" / "facelight"
    return root / "prt"


def _as_mesh_arrays(vertices: np.ndarray, faces: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    v = np.ascontiguousarray(np.asarray(vertices, dtype=np.float32))
    f = np.ascontiguousarray(np.asarray(faces, dtype=np.int32))
    if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
        raise InputError(f"{what}: vertices must be (V, 3) with V > 0, got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] == 0:
        raise InputError(f"{what}: faces must be (F, 3) with F > 0, got {f.shape}")
    if not np.all(np.isfinite(v)):
        raise InputError(f"{what}: vertices contain NaN or infinity")
    if f.min() < 0 or f.max() >= v.shape[0]:
        raise InputError(f"{what}: face indices out of range 0..{v.shape[0] - 1} (min {f.min()}, max {f.max()})")
    return v, f


def _occluder_arrays(occ, i: int) -> tuple[np.ndarray, np.ndarray]:
    if hasattr(occ, "vertices") and hasattr(occ, "faces"):
        return _as_mesh_arrays(occ.vertices, occ.faces, f"occluder {i}")
    try:
        v, f = occ
    except (TypeError, ValueError):
        raise InputError(f"occluder {i}: expected a trimesh.Trimesh or a (vertices, faces) pair, "
                         f"got {type(occ).__name__}") from None
    return _as_mesh_arrays(v, f, f"occluder {i}")


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) float32 (zero-area or isolated vertices get +z).

    Example:
        >>> import trimesh
        >>> s = trimesh.creation.icosphere(2)
        >>> n = vertex_normals(s.vertices, s.faces)      # (V, 3): on a unit sphere, the positions
        >>> bool(np.allclose(n, s.vertices, atol=0.05))
        True
        >>> vertex_normals(s.vertices[:, :2], s.faces)
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: vertex_normals needs vertices (V, 3) and faces (F, 3), got (162, 2) and (320, 3)
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
        raise InputError(f"vertex_normals needs vertices (V, 3) and faces (F, 3), got {v.shape} and {f.shape}")
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 * area
    n = np.zeros_like(v)
    for j in range(3):
        np.add.at(n, f[:, j], fn)
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    out = np.where(ln > 1e-20, n / np.maximum(ln, 1e-30), np.array([0.0, 0.0, 1.0]))
    return out.astype(np.float32)


def cosine_lattice(n: int) -> np.ndarray:
    """A rank-1 (Fibonacci) lattice of ``n`` points in the unit square, (n, 2) float64, one per row stratum.

    Example:
        >>> cosine_lattice(4).round(3)
        array([[0.125, 0.   ],
               [0.375, 0.618],
               [0.625, 0.236],
               [0.875, 0.854]])
    """
    if n < 1:
        raise InputError(f"rays must be >= 1, got {n}")
    i = np.arange(n, dtype=np.float64)
    return np.stack([(i + 0.5) / n, np.mod(i * _GOLDEN, 1.0)], axis=1)


def _onb(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tangent and bitangent (each (V, 3)) of unit normals ``n`` (Duff et al. 2017, branch-free)."""
    sign = np.where(n[:, 2] >= 0, 1.0, -1.0)
    a = -1.0 / (sign + n[:, 2])
    b = n[:, 0] * n[:, 1] * a
    t = np.stack([1.0 + sign * n[:, 0] ** 2 * a, sign * b, -sign * n[:, 0]], axis=1)
    bt = np.stack([b, sign + n[:, 1] ** 2 * a, -n[:, 1]], axis=1)
    return t, bt


class RayCaster:
    """Occlusion queries against a set of triangle meshes (Embree via embreex, else trimesh).

    Args:
        meshes: sequence of (vertices (V, 3), faces (F, 3)) pairs; they are merged into one scene.

    Example:
        >>> import trimesh
        >>> s = trimesh.creation.icosphere(2)
        >>> rc = RayCaster([(s.vertices, s.faces)])
        >>> rc.occluded(np.array([[0.0, 0.0, 3.0], [0.0, 0.0, 3.0]]), np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]))
        array([ True, False])
    """

    def __init__(self, meshes: Sequence[tuple[np.ndarray, np.ndarray]]) -> None:
        vs, fs, base = [], [], 0
        for v, f in meshes:
            vs.append(np.asarray(v, np.float64))
            fs.append(np.asarray(f, np.int64) + base)
            base += len(v)
        v = np.concatenate(vs)
        f = np.concatenate(fs)
        # Embree works in float32: move to a box near the origin of unit-ish size for precision.
        self._origin = v.min(axis=0)
        self._scale = 1.0 / max(float(np.ptp(v, axis=0).max()), 1e-12)
        vs_ = ((v - self._origin) * self._scale).astype(np.float32)
        try:
            from embreex import rtcore_scene
            from embreex.mesh_construction import TriangleMesh

            self._scene = rtcore_scene.EmbreeScene()
            TriangleMesh(scene=self._scene, vertices=vs_, indices=f.astype(np.int32))
            self.backend = "embree"
        except ImportError:  # pragma: no cover - embreex is a dependency
            import trimesh

            self._mesh = trimesh.Trimesh(vs_, f, process=False)
            self._scene = None
            self.backend = "trimesh"

    def occluded(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """(N,) bool: does the ray ``origins + t * directions`` (t > 0, unit directions), both (N, 3), hit any
        triangle? (Example: the class docstring.) :class:`~facelight_torch.errors.InputError` for other shapes."""
        if np.ndim(origins) != 2 or np.shape(origins)[1] != 3 or np.shape(directions) != np.shape(origins):
            raise InputError(f"ray origins and directions must both be (N, 3), got {np.shape(origins)} and "
                             f"{np.shape(directions)}")
        o = ((np.asarray(origins, np.float64) - self._origin) * self._scale).astype(np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        if self._scene is not None:
            return self._scene.run(o, d, query="OCCLUDED") != -1
        return self._mesh.ray.intersects_any(o, d)  # pragma: no cover


def _cache_key(v: np.ndarray, f: np.ndarray, n: np.ndarray, occ: list[tuple[np.ndarray, np.ndarray]],
               degree: int, rays: int, seed: int, exact: bool, offset: float) -> str:
    h = hashlib.sha256()
    h.update(f"facelight-prt v{PRT_VERSION} L{degree} N{rays} s{seed} x{int(exact)} o{offset!r}".encode())
    for a in (v, f, n):
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    h.update(f"occ{len(occ)}".encode())
    for ov, of in occ:
        h.update(str(ov.shape).encode())
        h.update(ov.tobytes())
        h.update(str(of.shape).encode())
        h.update(of.tobytes())
    return h.hexdigest()


def cached_arrays(tag: str, key: Sequence, build: Callable[[], Sequence[np.ndarray]], cache_dir: str | os.PathLike | None = None
                  ) -> tuple[np.ndarray, ...]:
    """The arrays ``build()`` returns (any shape and dtype, as a tuple), kept in the disk cache (next to the PRT
    entries) under a hash of ``tag`` and ``key`` (arrays by dtype, shape and bytes; anything else by ``repr``,
    e.g. library versions).

    For geometry that the video loop's start-up would otherwise import trimesh and scipy for (~1 s, ~60 MB):
    the assets' unit icosphere and the decimated shadow receiver. A missing or unreadable entry is rebuilt; an
    unwritable cache only warns.

    Example:
        >>> cached_arrays("demo", (np.arange(3), "v1"), lambda: (np.ones(2),), cache_dir=tmp)[0]
        array([1., 1.])
    """
    h = hashlib.sha256(f"facelight-arrays {tag}".encode())
    for k in key:
        if isinstance(k, np.ndarray):
            h.update(f"{k.dtype}{k.shape}".encode())
            h.update(np.ascontiguousarray(k).tobytes())
        else:
            h.update(repr(k).encode())
    folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = folder / f"{tag}-{h.hexdigest()[:32]}.npz"
    if path.is_file():
        try:
            with np.load(path, allow_pickle=False) as z:
                return tuple(z[f"a{i}"] for i in range(len(z.files)))
        except (OSError, ValueError, KeyError) as e:
            warnings.warn(f"{path}: unreadable cache entry ({e}); rebuilding")
    out = tuple(np.asarray(a) for a in build())
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **{f"a{i}": a for i, a in enumerate(out)})
    except OSError as e:
        warnings.warn(f"{path}: cannot write the cache ({e}); continuing without it")
    return out


def library_version(name: str) -> str:
    """An installed package's identity for cache keys, without importing it: the path and modification time of
    its ``__init__`` (a re-install changes them; ``importlib.metadata`` would scan every installed distribution,
    ~40 ms a call); "" when it is not installed.

    Example:
        >>> library_version("numpy") != "" and library_version("no_such_package_x") == ""
        True
    """
    import importlib.util

    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return ""
    if spec is None or not spec.origin:
        return ""
    try:
        return f"{spec.origin}:{os.stat(spec.origin).st_mtime_ns}"
    except OSError:
        return spec.origin


def compute_transfer(
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray | None = None,
    occluders: Iterable = (),
    degree: int = 2,
    rays: int = 256,
    seed: int = 0,
    *,
    exact_unoccluded: bool = True,
    offset: float | None = None,
    cache: bool = True,
    cache_dir: str | os.PathLike | None = None,
    chunk_rays: int = 1 << 19,
) -> np.ndarray:
    """Per-vertex shadowed diffuse transfer ``T`` (V, K), float32, with ``T . E`` = irradiance (see module doc).

    Args:
        vertices: (V, 3) mesh vertices (any unit; the head assets use mm).
        faces: (F, 3) triangle indices; the mesh shadows itself.
        normals: (V, 3) unit vertex normals; default area-weighted normals of the mesh.
        occluders: extra meshes that cast shadows but get no transfer (trimesh.Trimesh or (vertices, faces)).
        degree: SH degree L, 0..4 (K = (L + 1) ** 2).
        rays: Monte Carlo rays per vertex.
        seed: random seed of the per-vertex lattice shifts (results are deterministic).
        exact_unoccluded: use the analytic unoccluded lobe as a control variate (see module doc).
        offset: ray-origin offset along the normal; default 1e-3 x the object's bounding-box diagonal.
        cache: read/write the disk cache (see :func:`default_cache_dir`).
        cache_dir: cache folder overriding the default.
        chunk_rays: rays per batch (memory bound: ~100 bytes per ray).

    Returns:
        (V, K) float32 transfer vectors.

    Example:
        >>> import trimesh
        >>> sphere = trimesh.creation.icosphere(2)
        >>> plane = (np.array([[-3, -3, 1.5], [3, -3, 1.5], [3, 3, 1.5], [-3, 3, 1.5]]), np.array([[0, 1, 2], [0, 2, 3]]))
        >>> T = compute_transfer(sphere.vertices, sphere.faces, occluders=[plane], rays=256)   # shadowed from +z
        >>> T.shape
        (162, 9)
    """
    if not isinstance(degree, int) or not 0 <= degree <= MAX_PRT_DEGREE:
        raise InputError(f"PRT degree must be an int in 0..{MAX_PRT_DEGREE}, got {degree!r}")
    if not isinstance(rays, int) or rays < 1:
        raise InputError(f"rays must be a positive int, got {rays!r}")
    v, f = _as_mesh_arrays(vertices, faces, "mesh")
    if normals is None:
        n = vertex_normals(v, f)
    else:
        n = np.ascontiguousarray(np.asarray(normals, np.float32))
        if n.shape != v.shape:
            raise InputError(f"normals must have the shape of the vertices {v.shape}, got {n.shape}")
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        if not np.all(np.isfinite(n)) or np.any(ln < 1e-6):
            raise InputError("normals contain NaN, infinity or zero vectors")
        n = (n / ln).astype(np.float32)
    occ = [_occluder_arrays(o, i) for i, o in enumerate(occluders)]
    if offset is None:
        offset = 1e-3 * float(np.linalg.norm(np.ptp(v, axis=0)))
    offset = float(offset)

    path = None
    if cache:
        folder = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        path = folder / f"{_cache_key(v, f, n, occ, degree, rays, seed, exact_unoccluded, offset)}.npy"
        if path.is_file():
            try:
                T = np.load(path, allow_pickle=False)
                if T.shape == (v.shape[0], num_coeffs(degree)) and T.dtype == np.float32:
                    return T
                warnings.warn(f"{path}: PRT cache entry has shape {T.shape} {T.dtype}; recomputing")
            except (OSError, ValueError) as e:
                warnings.warn(f"{path}: unreadable PRT cache entry ({e}); recomputing")

    T = _transfer(v, f, n, occ, degree, rays, seed, exact_unoccluded, offset, chunk_rays)

    if path is not None:
        try:
            with atomic_path(path) as tmp:
                np.save(tmp, T, allow_pickle=False)
        except OSError as e:
            warnings.warn(f"{path}: cannot write the PRT cache ({e}); continuing without it")
    return T


def _transfer(v: np.ndarray, f: np.ndarray, n: np.ndarray, occ: list, degree: int, rays: int, seed: int,
              exact: bool, offset: float, chunk_rays: int) -> np.ndarray:
    V, K = v.shape[0], num_coeffs(degree)
    caster = RayCaster([(v, f)] + occ)
    rng = np.random.default_rng(seed)
    shifts = rng.random((V, 2))  # Cranley-Patterson rotation of the lattice per vertex
    lattice = cosine_lattice(rays)  # (N, 2)
    weight = math.pi / rays
    nd = n.astype(np.float64)
    out = np.zeros((V, K), np.float64)
    if exact:
        a = np.asarray(clamped_cosine_values(degree))[band_index(degree)]
        out[:] = sh_basis_np(nd, degree) * a
    cv = max(1, chunk_rays // rays)
    for s in range(0, V, cv):
        e = min(V, s + cv)
        u = np.mod(lattice[None, :, :] + shifts[s:e, None, :], 1.0)  # (C, N, 2)
        r = np.sqrt(u[..., 0])
        phi = 2.0 * math.pi * u[..., 1]
        lx, ly, lz = r * np.cos(phi), r * np.sin(phi), np.sqrt(np.maximum(0.0, 1.0 - u[..., 0]))
        t, b = _onb(nd[s:e])
        dirs = lx[..., None] * t[:, None, :] + ly[..., None] * b[:, None, :] + lz[..., None] * nd[s:e, None, :]
        dirs = dirs.reshape(-1, 3)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        org = np.repeat(v[s:e].astype(np.float64) + offset * nd[s:e], rays, axis=0)
        blocked = caster.occluded(org, dirs)
        sel = blocked if exact else ~blocked
        idx = np.nonzero(sel)[0]
        if idx.size:
            y = sh_basis_np(dirs[idx], degree)  # (M, K)
            rows = idx // rays + s
            acc = np.zeros((e - s, K), np.float64)
            _segment_sum(acc, rows - s, y)
            out[s:e] += (-weight if exact else weight) * acc
    return out.astype(np.float32)


def _segment_sum(acc: np.ndarray, rows: np.ndarray, y: np.ndarray) -> None:
    """``acc[rows] += y`` row-wise (``np.bincount`` per column, much faster than ``np.add.at``)."""
    for k in range(y.shape[1]):
        acc[:, k] += np.bincount(rows, weights=y[:, k], minlength=acc.shape[0])


def bench(vertices: int = 10242, rays: int = 256, degree: int = 2, with_head: bool = True) -> float:
    """Time :func:`compute_transfer` (no cache) on an icosphere of ~10k vertices, optionally shadowed by the SFM
    mean head; prints and returns the seconds (a benchmark command, ``python -m facelight_torch.render.prt
    --bench``: no example)."""
    import trimesh

    sub = max(0, int(round(math.log((vertices - 2) / 10, 4))))
    s = trimesh.creation.icosphere(subdivisions=sub, radius=15.0)
    s.apply_translation([0.0, 0.0, 25.0])
    occ = []
    note = "no occluder"
    if with_head:
        try:
            from facelight_torch.synth.facemodel import FaceModel

            fm = FaceModel.load()
            occ = [(fm.mean, fm.triangles)]
            note = "SFM mean head as occluder"
        except Exception as e:  # noqa: BLE001 - the benchmark runs without the model too
            plane = trimesh.creation.box(extents=[200, 200, 2])
            occ = [plane]
            note = f"plane occluder (SFM unavailable: {type(e).__name__})"
    t0 = time.perf_counter()
    T = compute_transfer(s.vertices, s.faces, occluders=occ, degree=degree, rays=rays, cache=False)
    dt = time.perf_counter() - t0
    print(f"PRT: {T.shape[0]} vertices x {rays} rays, degree {degree}, {note}, "
          f"backend {RayCaster([(s.vertices, s.faces)]).backend}: "
          f"{dt:.2f} s")
    return dt


def _main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m facelight_torch.render.prt", description=__doc__.splitlines()[0])
    p.add_argument("--bench", action="store_true", help="time 10k vertices x 256 rays")
    p.add_argument("--rays", type=int, default=256)
    p.add_argument("--degree", type=int, default=2)
    p.add_argument("--vertices", type=int, default=10242)
    p.add_argument("--no-head", action="store_true", help="benchmark without the head occluder")
    a = p.parse_args(argv)
    if not a.bench:
        p.print_help()
        return 0
    bench(a.vertices, a.rays, a.degree, with_head=not a.no_head)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(_main())
