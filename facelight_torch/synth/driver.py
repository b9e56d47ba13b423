"""The render-faces driver: plans the shards of a data set, resumes a partial one, runs the shards on an engine
(in-process, or a pool of worker processes each with its own EGL renderer) and keeps ``manifest.json`` current.

Resume: shards already listed in the manifest whose file exists with the recorded sha256 and count are kept;
every other shard is (re-)rendered; the manifest is rewritten (atomically) after every finished shard.

Measured (2 shared CPU cores, Mesa llvmpipe): ``--workers 2`` on 512 grey faces: 24 faces/s including 3 s
start-up, 29 faces/s steady.
"""
from __future__ import annotations

import contextlib
import os
import sys
import time
from typing import Any

from facelight_torch.atomic import ensure_writable_dir, write_json
from facelight_torch.config import ConfigError, to_dict
from facelight_torch.errors import FacelightError
from facelight_torch.synth import worker
from facelight_torch.synth.config import SyntheticConfig
from facelight_torch.synth.renderer import FaceRenderer
from facelight_torch.synth.shards import diff_keys, manifest_base, plan_shards, read_manifest, sha256_file, shard_name

__all__ = ["render_dataset"]


def render_dataset(cfg: SyntheticConfig, out_dir: str | os.PathLike, workers: int = 1, limit: int | None = None,
                   model_dir: str | os.PathLike | None = None, progress: bool = True) -> dict[str, Any]:
    """Render (or resume) a dataset into ``out_dir``; returns the final manifest plus timing fields.

    Shards already listed in ``manifest.json`` whose file exists with the recorded sha256 and count are kept;
    every other shard is (re-)rendered. A manifest written by a different config or seed is an error naming
    the differing keys. Stale temporary files of an interrupted run are removed.
    """
    out = ensure_writable_dir(out_dir)
    total = cfg.num_images if limit is None else max(0, min(cfg.num_images, int(limit)))
    if total < 1:
        raise ConfigError(f"nothing to render: num_images={cfg.num_images}, limit={limit}")
    plan = plan_shards(total, cfg.shard_size)
    mpath = out / "manifest.json"
    manifest = manifest_base(cfg, total)
    done: dict[int, dict] = {}
    if mpath.exists():
        old = read_manifest(mpath)
        diff = diff_keys(old.get("config"), manifest["config"])
        if diff or old.get("shard_size") != cfg.shard_size or old.get("seed") != cfg.seed:
            raise FacelightError(f"{mpath}: the folder holds a dataset rendered with a different config "
                                 f"(differs in {', '.join(diff) or 'seed/shard_size'}); use another --out folder")
        by_index = {int(s["index"]): s for s in old.get("shards", []) if isinstance(s, dict) and "index" in s}
        for s, f, c in plan:
            e = by_index.get(s)
            p = out / shard_name(s)
            if e and e.get("first") == f and e.get("count") == c and p.is_file() and sha256_file(p) == e.get("sha256"):
                done[s] = e
    for stale in list(out.glob(".shard_*.npz.*.tmp.npz")) + list(out.glob(".manifest.json.*.tmp.json")):
        with contextlib.suppress(OSError):
            stale.unlink()

    def save(complete: bool) -> None:
        manifest["shards"] = [done[s] for s in sorted(done)]
        manifest["complete"] = complete
        write_json(mpath, manifest)

    todo = [t for t in plan if t[0] not in done]
    save(not todo)
    n_todo = sum(c for _, _, c in todo)
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_todo, unit="face", desc="render-faces", file=sys.stderr, dynamic_ncols=True)
    first_tick: list[float] = []

    def tick(n: int) -> None:
        if not first_tick:
            first_tick.append(time.perf_counter())
        if bar is not None:
            bar.update(n)

    try:
        if todo and workers <= 1:
            with FaceRenderer(cfg, model_dir) as r:
                for task in todo:
                    done[task[0]] = worker.render_shard(r, *task, out, progress=tick)
                    save(len(done) == len(plan))
        elif todo:
            import multiprocessing as mp
            import queue as queue_mod

            ctx = mp.get_context("spawn")
            q = ctx.Queue()
            args = (to_dict(cfg), None if model_dir is None else str(model_dir), str(out), q, True)
            with ctx.Pool(min(workers, len(todo)), initializer=worker.pool_init, initargs=args) as pool:
                pending = pool.imap_unordered(worker.pool_task, todo)
                remaining = len(todo)
                while remaining:
                    try:
                        entry = pending.next(timeout=0.2)
                    except mp.TimeoutError:
                        entry = None
                    while True:
                        try:
                            tick(q.get_nowait())
                        except queue_mod.Empty:
                            break
                    if entry is not None:
                        done[int(entry["index"])] = entry
                        remaining -= 1
                        save(len(done) == len(plan))
                while True:  # late progress messages
                    try:
                        tick(q.get(timeout=0.05))
                    except queue_mod.Empty:
                        break
    finally:
        if bar is not None:
            bar.close()
    t1 = time.perf_counter()
    save(len(done) == len(plan))
    result = dict(manifest)
    result["rendered"] = n_todo
    result["seconds"] = t1 - t0
    result["startup_seconds"] = (first_tick[0] - t0) if first_tick else 0.0
    return result

