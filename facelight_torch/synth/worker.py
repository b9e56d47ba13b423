"""What a render worker does: render one shard of images into its file, and the state of a worker process.

A shard is the unit of work of every engine (in-process, a multiprocessing pool, Ray tasks): its bytes depend only
on the config, the seed and the shard's image range, so any engine and worker count gives the same files.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from facelight_torch.atomic import atomic_path
from facelight_torch.config import from_dict
from facelight_torch.synth.config import SyntheticConfig
from facelight_torch.synth.renderer import FaceRenderer
from facelight_torch.synth.shards import SHARD_ARRAYS, sha256_file, shard_name, write_npz_deterministic

__all__ = ["render_shard", "render_piece", "configure_process", "process_renderer"]


def _render_arrays(renderer: FaceRenderer, first: int, count: int,
                   progress: Callable[[int], None] | None) -> dict[str, np.ndarray]:
    """Images ``first .. first+count-1`` rendered and stacked per shard array name."""
    items = []
    for i in range(first, first + count):
        items.append(renderer.render(i))
        if progress is not None:
            progress(1)
    return {SHARD_ARRAYS[k]: np.stack([it[k] for it in items]) for k in SHARD_ARRAYS}


def render_shard(renderer: FaceRenderer, shard: int, first: int, count: int, out_dir: str | os.PathLike,
                 progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Render images ``first .. first+count-1`` into ``out_dir/shard_XXXXX.npz`` (atomically).

    Returns the manifest entry ``{file, index, first, count, sha256, seconds}``.
    """
    t0 = time.perf_counter()
    arrays = _render_arrays(renderer, first, count, progress)
    target = Path(out_dir) / shard_name(shard)
    with atomic_path(target) as tmp:
        write_npz_deterministic(tmp, arrays, renderer.cfg.compress)
        tmp.chmod(0o644)
    return {"file": target.name, "index": shard, "first": first, "count": count, "sha256": sha256_file(target),
            "seconds": round(time.perf_counter() - t0, 3)}


def _spool_file(spool_dir: str, shard: int, first: int) -> Path:
    """A new temporary file in the data set's folder, named so that the driver's start-up clean-up of an
    interrupted run's temporary files (``.shard_*.npz.*.tmp.npz``) removes it."""
    fd, name = tempfile.mkstemp(prefix=f".{shard_name(shard)}.{first:08d}.", suffix=".tmp.npz", dir=spool_dir)
    os.close(fd)
    return Path(name)


def render_piece(renderer: FaceRenderer, first: int, count: int, encode: bool,
                 progress: Callable[[int], None] | None = None, shard: int = 0,
                 spool_dir: str | None = None) -> dict[str, Any]:
    """Render images ``first .. first+count-1`` and return them for the driver to store.

    Args:
        renderer: the process's renderer.
        first, count: the image range (a whole shard or a piece of one).
        encode: True: return the shard file's bytes (``npz``, what :func:`render_shard` would write, with its
            ``sha256``); False: return the stacked per-image ``arrays`` (the driver joins the pieces of a shard).
        progress: called with 1 after every image.
        shard: the shard's index (names the spool file).
        spool_dir: a folder the driver reads too (the data set's folder, pool workers): the shard file or the
            piece's arrays (an uncompressed npz) are written to a temporary file there and only its name is
            returned (``file``), so the worker does not wait for the driver to read megabytes through a pipe.

    Returns:
        ``{"npz": bytes, "sha256": hex}`` or ``{"arrays": {name: (n, ...)}}`` (with ``spool_dir``: ``{"file": path,
        "sha256": hex}`` or ``{"file": path}``), all with ``seconds`` (wall) and
        ``cpu_seconds`` (the worker process's CPU time, all its threads) and ``thread_cpu_seconds`` (the rendering
        thread's alone; the rest is llvmpipe's and MediaPipe's threads and, on Ray, the worker's own service
        threads) of the piece.
    """
    t0, c0, h0 = time.perf_counter(), time.process_time(), time.thread_time()
    arrays = _render_arrays(renderer, first, count, progress)
    out: dict[str, Any] = {}
    if encode:
        buf = io.BytesIO()
        write_npz_deterministic(buf, arrays, renderer.cfg.compress)
        out["npz"] = buf.getvalue()
        out["sha256"] = hashlib.sha256(out["npz"]).hexdigest()
    else:
        out["arrays"] = arrays
    if spool_dir is not None:
        path = _spool_file(spool_dir, shard, first)
        if encode:
            path.write_bytes(out.pop("npz"))
        else:
            write_npz_deterministic(path, out.pop("arrays"), compress=False)
        path.chmod(0o644)
        out["file"] = str(path)
    out["seconds"] = round(time.perf_counter() - t0, 3)
    out["cpu_seconds"] = time.process_time() - c0  # this process's CPU (all its threads): load-independent cost
    out["thread_cpu_seconds"] = time.thread_time() - h0
    return out


# ---------------------------------------------------------------------------------------------------------------
# the state of a worker process: one renderer, created on the first piece and reused


_W: dict[str, Any] = {}
#: thread pools that would oversubscribe the cores when every core runs its own render worker. llvmpipe gets 0:
#: it rasterises in the calling thread instead of handing every draw to one raster thread and waiting for it (the
#: same pixels; 6-9 ms less CPU per face, 62-68 against 71-74 ms in one process, 2 interleaved runs at load 13-16)
SINGLE_THREAD_ENV = {"LP_NUM_THREADS": "0", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
                     "OPENBLAS_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1", "TBB_NUM_THREADS": "1"}


def configure_process(single_thread: bool = True) -> None:
    """Set up a render worker process before its renderer exists: EGL, and one thread per pool (BLAS, OpenMP,
    OpenCV, torch; llvmpipe rasterises in the rendering thread) when every core runs its own worker.

    The variables only reach libraries loaded after this call; numpy's OpenBLAS is loaded already (a spawned pool
    worker imports this module to run it), so the pools that are loaded are set to one thread with threadpoolctl.
    (The renders' bytes do not depend on this: :meth:`FaceRenderer.render` pins BLAS and OpenMP itself.)"""
    if single_thread:
        os.environ.update(SINGLE_THREAD_ENV)
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1)  # process-wide, for the libraries loaded so far
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    with contextlib.suppress(Exception):
        import cv2

        cv2.setNumThreads(1)
    if single_thread and "torch" in sys.modules:
        with contextlib.suppress(Exception):
            sys.modules["torch"].set_num_threads(1)


def process_renderer(cfg_dict: dict, model_dir: str | None) -> FaceRenderer:
    """This process's renderer for a config (created once; a different config replaces it)."""
    key = json.dumps([cfg_dict, model_dir], sort_keys=True)
    if _W.get("key") != key:
        old = _W.pop("renderer", None)
        if old is not None:
            old.close()
        _W["renderer"] = FaceRenderer(from_dict(SyntheticConfig, cfg_dict), model_dir)
        _W["key"] = key
    return _W["renderer"]


def pool_init(cfg_dict: dict, model_dir: str | None, queue: Any, single_thread: bool,
              spool_dir: str | None = None) -> None:
    """Initializer of a multiprocessing pool worker (``spool_dir``: see :func:`render_piece`)."""
    configure_process(single_thread)
    _W["cfg_dict"] = cfg_dict
    _W["model_dir"] = model_dir
    _W["queue"] = queue
    _W["spool_dir"] = spool_dir


def pool_task(piece: tuple[int, int, int, bool]) -> tuple[tuple[int, int, int, bool], dict[str, Any]]:
    """One piece ``(shard, first, count, encode)`` in a pool worker; returns the piece and :func:`render_piece`'s
    result."""
    r = process_renderer(_W["cfg_dict"], _W["model_dir"])
    q = _W["queue"]
    shard, first, count, encode = piece
    return piece, render_piece(r, first, count, encode, progress=(lambda n: q.put(n)) if q is not None else None,
                               shard=shard, spool_dir=_W.get("spool_dir"))
