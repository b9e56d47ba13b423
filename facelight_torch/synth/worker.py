"""What a render worker does: render one shard of images into its file, and the state of a worker process.

A shard is the unit of work of every engine (in-process, a multiprocessing pool, Ray tasks): its bytes depend only
on the config, the seed and the shard's image range, so any engine and worker count gives the same files.
"""
from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from facelight_torch.atomic import atomic_path
from facelight_torch.config import from_dict
from facelight_torch.synth.config import SyntheticConfig
from facelight_torch.synth.renderer import FaceRenderer
from facelight_torch.synth.shards import SHARD_ARRAYS, sha256_file, shard_name, write_npz_deterministic

__all__ = ["render_shard"]


def render_shard(renderer: FaceRenderer, shard: int, first: int, count: int, out_dir: str | os.PathLike,
                 progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """Render images ``first .. first+count-1`` into ``out_dir/shard_XXXXX.npz`` (atomically).

    Returns the manifest entry ``{file, index, first, count, sha256, seconds}``.
    """
    t0 = time.perf_counter()
    items = []
    for i in range(first, first + count):
        items.append(renderer.render(i))
        if progress is not None:
            progress(1)
    arrays = {SHARD_ARRAYS[k]: np.stack([it[k] for it in items]) for k in SHARD_ARRAYS}
    target = Path(out_dir) / shard_name(shard)
    with atomic_path(target) as tmp:
        write_npz_deterministic(tmp, arrays, renderer.cfg.compress)
        tmp.chmod(0o644)
    return {"file": target.name, "index": shard, "first": first, "count": count, "sha256": sha256_file(target),
            "seconds": round(time.perf_counter() - t0, 3)}


# worker process state (one renderer per process)
_W: dict[str, Any] = {}


def pool_init(cfg_dict: dict, model_dir: str | None, out_dir: str, queue: Any, single_thread: bool) -> None:
    if single_thread:
        for k in ("LP_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            os.environ[k] = "1"
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    with contextlib.suppress(Exception):
        import cv2

        cv2.setNumThreads(1)
    _W["cfg"] = from_dict(SyntheticConfig, cfg_dict)
    _W["model_dir"] = model_dir
    _W["out"] = out_dir
    _W["queue"] = queue
    _W["renderer"] = None


def pool_task(task: tuple[int, int, int]) -> dict[str, Any]:
    if _W["renderer"] is None:
        _W["renderer"] = FaceRenderer(_W["cfg"], _W["model_dir"])
    q = _W["queue"]
    return render_shard(_W["renderer"], *task, _W["out"], progress=(lambda n: q.put(n)) if q is not None else None)
