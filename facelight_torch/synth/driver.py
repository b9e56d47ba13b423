"""The render-faces driver: plans the shards of a data set, resumes a partial one, runs them on an engine and
keeps ``manifest.json`` current.

Engines: in-process (one worker), a pool of worker processes each with its own EGL renderer
(``workers > 1``), or Ray actors, one per CPU (:mod:`facelight_torch.synth.ray_engine`, a local Ray or a cluster). The unit of
work is a *piece*: a whole shard, whose worker returns the finished file's bytes, or, when there are fewer than two
shards per worker to do (a short run, or the tail of one), a part of a shard whose images the driver joins and
writes, so every core has work. A shard's bytes depend only on the config, the seed and its image range, never
on the engine, the worker count or the pieces.

Resume: shards already listed in the manifest whose file exists with the recorded sha256 and count are kept;
every other shard is (re-)rendered; the manifest is rewritten (atomically) after every finished shard.

Measured (2 shared CPU cores, Mesa llvmpipe): ``--workers 2`` on 512 grey faces: 24 faces/s including 3 s
start-up, 29 faces/s steady, when the 512 faces were two shards. Before pieces, ``--limit 256`` (one shard of the
Yale preset) ran on one worker whatever ``--workers`` said (13.6 faces/s, user CPU = wall time).
"""
from __future__ import annotations

import contextlib
import math
import os
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterator

import numpy as np

from facelight_torch.atomic import atomic_path, ensure_writable_dir, write_json
from facelight_torch.config import ConfigError, to_dict
from facelight_torch.errors import FacelightError
from facelight_torch.synth import worker
from facelight_torch.synth.config import SyntheticConfig
from facelight_torch.synth.renderer import FaceRenderer
from facelight_torch.synth.shards import (
    diff_keys,
    manifest_base,
    plan_shards,
    read_manifest,
    sha256_file,
    shard_name,
    write_npz_deterministic,
)

__all__ = ["render_dataset", "plan_pieces"]

#: a piece of work: (shard index, first image, count, whole shard)
Piece = tuple[int, int, int, bool]


def plan_pieces(todo: list[tuple[int, int, int]], slots: int, images_per_identity: int = 1) -> list[Piece]:
    """Split the shards to do into pieces so that ``slots`` parallel workers all have work.

    With at least two shards per slot every shard is one piece; otherwise each shard is cut into
    ``ceil(2 * slots / len(todo))`` parts (at multiples of ``images_per_identity`` where the parts are that long,
    so a worker renders an identity's images together and computes its albedo and occlusion once).

    Example:
        >>> plan_pieces([(0, 0, 8)], slots=2, images_per_identity=2)
        [(0, 0, 2, False), (0, 2, 2, False), (0, 4, 2, False), (0, 6, 2, False)]
    """
    if slots <= 1 or len(todo) >= 2 * slots:
        return [(s, f, c, True) for s, f, c in todo]
    parts = math.ceil(2 * slots / len(todo))
    out: list[Piece] = []
    for s, f, c in todo:
        step = max(1, math.ceil(c / parts))
        if step >= images_per_identity:
            step = math.ceil(step / images_per_identity) * images_per_identity
        if step >= c:
            out.append((s, f, c, True))
            continue
        out += [(s, a, min(step, f + c - a), False) for a in range(f, f + c, step)]
    return out


class _ShardWriter:
    """Stores finished pieces: writes a whole shard's bytes, or joins a shard's parts once all have arrived."""

    def __init__(self, out: Path, pieces: list[Piece], compress: bool) -> None:
        self.out, self.compress = out, compress
        self.expected: dict[int, int] = {}
        self.span: dict[int, tuple[int, int]] = {}
        for s, f, c, _ in pieces:
            self.expected[s] = self.expected.get(s, 0) + 1
            lo, n = self.span.get(s, (f, 0))
            self.span[s] = (min(lo, f), n + c)
        self.parts: dict[int, dict[int, dict]] = {}

    def add(self, piece: Piece, result: dict[str, Any]) -> dict[str, Any] | None:
        """Returns the shard's manifest entry when ``piece`` completes it, else None."""
        s, f, c, whole = piece
        target = self.out / shard_name(s)
        spooled = result.pop("file", None)  # a pool worker's temporary file in this folder (worker.render_piece)
        if whole:
            if spooled is not None:
                os.replace(spooled, target)
            else:
                with atomic_path(target) as tmp:
                    tmp.write_bytes(result["npz"])
                    tmp.chmod(0o644)
            return {"file": target.name, "index": s, "first": f, "count": c, "sha256": result["sha256"],
                    "seconds": result["seconds"]}
        if spooled is not None:
            with np.load(spooled) as z:
                result["arrays"] = {k: z[k] for k in z.files}
            Path(spooled).unlink()
        got = self.parts.setdefault(s, {})
        got[f] = result
        if len(got) < self.expected[s]:
            return None
        del self.parts[s]
        order = [got[k] for k in sorted(got)]
        arrays = {k: np.concatenate([r["arrays"][k] for r in order]) for k in order[0]["arrays"]}
        with atomic_path(target) as tmp:
            write_npz_deterministic(tmp, arrays, self.compress)
            tmp.chmod(0o644)
        first, count = self.span[s]
        return {"file": target.name, "index": s, "first": first, "count": count, "sha256": sha256_file(target),
                "seconds": round(sum(r["seconds"] for r in order), 3)}


def _timed_pool_task(piece: Piece) -> tuple[Piece, dict[str, Any]]:
    """:func:`worker.pool_task` plus the worker's pid and the piece's start and end (epoch seconds)."""
    t0 = time.time()
    piece, res = worker.pool_task(piece)
    res.update(pid=os.getpid(), t_start=t0, t_end=time.time())
    return piece, res


def _run_pool(cfg: SyntheticConfig, model_dir: str | None, pieces: list[Piece], workers: int,
              tick: Callable[[int], None], spool_dir: Path) -> Iterator[tuple[Piece, dict[str, Any]]]:
    """Pieces on a pool of spawned worker processes (one EGL renderer each); per-image progress via a queue; the
    workers hand over their results as temporary files in ``spool_dir`` (the data set's folder), not through the
    result pipe, which made a worker wait for the driver to read a piece (the gap between a worker's pieces was
    165-337 ms with 128-face pieces on the nearly idle machine)."""
    import multiprocessing as mp
    import queue as queue_mod

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    args = (to_dict(cfg), model_dir, q, True, str(spool_dir))

    ticks = [0]

    def drain(timeout: float | None = None) -> None:
        while True:
            try:
                n = q.get(timeout=timeout) if timeout else q.get_nowait()
            except queue_mod.Empty:
                return
            ticks[0] += n
            tick(n)

    with ctx.Pool(min(workers, len(pieces)), initializer=worker.pool_init, initargs=args) as pool:
        pending = pool.imap_unordered(_timed_pool_task, pieces)
        for _ in range(len(pieces)):
            while True:
                try:
                    item = pending.next(timeout=0.2)
                    break
                except mp.TimeoutError:
                    drain()
            drain()
            yield item
        # the workers' last progress messages may still be in the queue's pipe: wait for exactly those (one per
        # image), not for a fixed time
        expected, t_end = sum(c for _, _, c, _ in pieces), time.perf_counter() + 5.0
        while ticks[0] < expected and time.perf_counter() < t_end:
            try:
                n = q.get(timeout=0.05)
            except queue_mod.Empty:
                continue
            ticks[0] += n
            tick(n)


def render_dataset(cfg: SyntheticConfig, out_dir: str | os.PathLike, workers: int = 1, limit: int | None = None,
                   model_dir: str | os.PathLike | None = None, progress: bool = True, ray: bool = False,
                   ray_address: str | None = None) -> dict[str, Any]:
    """Render (or resume) a dataset into ``out_dir``; returns the final manifest plus timing fields.

    Args:
        cfg: the data set's config.
        out_dir: output folder (created; resumed when it holds a partial render of the same config).
        workers: worker processes (``ray=False``); with ``ray`` and no ``ray_address``, the CPUs of the local Ray
            (``None``/0: all of the machine's cores).
        limit: render only the first ``limit`` images.
        model_dir: SFM folder (default ``shared_dir()/facemodels/sfm``; on a Ray cluster a path every node sees).
        progress: tqdm progress bar on stderr.
        ray: run the pieces on Ray actors, one per CPU (needs ``pip install "facelight[cluster]"``).
        ray_address: an existing Ray cluster (``ray.init(address=...)``, e.g. ``auto`` or ``HEAD_IP:6379``);
            None starts a local Ray.

    Shards already listed in ``manifest.json`` whose file exists with the recorded sha256 and count are kept;
    every other shard is (re-)rendered. A manifest written by a different config or seed is an error naming
    the differing keys. Stale temporary files of an interrupted run are removed. Besides the manifest's fields
    the result holds ``rendered`` (images), ``seconds`` (wall), ``startup_seconds`` (to the first progress tick),
    ``engine``, ``slots`` (parallel workers), ``pieces``, ``cpu_seconds`` (the workers' CPU time rendering; ``thread_cpu_seconds``: of it their rendering threads'),
    ``engine_seconds`` (starting or reaching Ray), ``timeline`` (worker pid, start and end of every piece, its image count) and ``busy_seconds`` (the pieces' render time in the workers, so
    ``slots x (seconds - engine_seconds) - busy_seconds`` is the workers' idle time: start-up, scheduling, transfer).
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
    mdir = None if model_dir is None else str(model_dir)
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

    engine, slots, pieces = ("ray" if ray else "process" if workers > 1 else "in-process"), max(1, workers), []
    ray_engine = None
    cpu = busy = engine_s = thread_cpu = 0.0
    timeline: list[tuple[Any, float, float, int]] = []
    try:
        if todo and ray:
            from facelight_torch.synth.ray_engine import RayEngine

            ray_engine = RayEngine(ray_address, num_cpus=workers or None)
            slots = ray_engine.slots
            engine_s = time.perf_counter() - t0
        if todo and (ray or workers > 1):
            pieces = plan_pieces(todo, slots, cfg.images_per_identity)
            writer = _ShardWriter(out, pieces, cfg.compress)
            if ray_engine is not None:
                results = ray_engine.run(to_dict(cfg), mdir, pieces, tick)
            else:
                results = _run_pool(cfg, mdir, pieces, workers, tick, out)
            for piece, res in results:
                cpu += res.get("cpu_seconds", 0.0)
                thread_cpu += res.get("thread_cpu_seconds", 0.0)
                busy += res.get("seconds", 0.0)
                if "t_start" in res:
                    timeline.append((res.get("pid"), res["t_start"], res["t_end"], piece[2]))
                entry = writer.add(piece, res)
                if entry is not None:
                    done[int(entry["index"])] = entry
                    save(len(done) == len(plan))
        elif todo:
            pieces = [(s, f, c, True) for s, f, c in todo]
            c0 = time.process_time()
            with FaceRenderer(cfg, model_dir) as r:
                for task in todo:
                    done[task[0]] = worker.render_shard(r, *task, out, progress=tick)
                    save(len(done) == len(plan))
            cpu = time.process_time() - c0
    finally:
        if ray_engine is not None:
            ray_engine.close()
        if bar is not None:
            bar.close()
    t1 = time.perf_counter()
    save(len(done) == len(plan))
    result = dict(manifest)
    result["rendered"] = n_todo
    result["seconds"] = t1 - t0
    result["startup_seconds"] = (first_tick[0] - t0) if first_tick else 0.0
    result["engine"], result["slots"], result["pieces"] = engine, slots, len(pieces)
    result["cpu_seconds"] = cpu  # CPU time of the render workers (in-process: incl. renderer set-up)
    result["thread_cpu_seconds"] = thread_cpu  # of it, the workers' rendering threads (pool and Ray)
    result["engine_seconds"] = engine_s  # starting (or connecting to) Ray
    result["busy_seconds"] = busy  # the pieces' render wall time in the workers (pool and Ray)
    result["timeline"] = timeline  # (worker pid, start, end, images) per piece (pool and Ray; epoch seconds)
    return result
