"""Render pieces of a face data set as Ray tasks: a local Ray with the machine's cores, or an existing cluster.

Each task (one CPU) renders one piece (:func:`facelight_torch.synth.worker.render_piece`) in a Ray worker
process that keeps its renderer between tasks, and returns the shard file's bytes (or a part's arrays) to the
driver, which writes them: the output folder only has to exist where ``facelight render-faces`` runs (a local
folder or a shared filesystem path). A task whose worker dies is retried by Ray (``max_retries``); since a shard's
bytes depend only on the config, the seed and its image range, the retry gives the same file.

Ray is an optional dependency: ``pip install "facelight[cluster]"``.

Use (``tests/test_render_ray.py`` runs it; starting Ray takes 10-20 s, so it is not a doctest)::

    eng = RayEngine(None, num_cpus=2)                     # local Ray, 2 CPUs
    for piece, res in eng.run(cfg_dict, None, [(0, 0, 4, True)]): ...
    eng.close()

Example:
    >>> INSTALL_HINT
    'pip install "facelight[cluster]"  (or: pip install "ray==2.60.0")'
"""
from __future__ import annotations

import os
import time
from typing import Any, Callable, Iterator

from facelight_torch.errors import FacelightError

__all__ = ["RAY_VERSION", "INSTALL_HINT", "import_ray", "RayEngine", "bench_overhead", "compare_engines"]

#: the Ray release the ``cluster`` extra pins (the driver and every node need the same one)
RAY_VERSION = "2.60.0"
INSTALL_HINT = f'pip install "facelight[cluster]"  (or: pip install "ray=={RAY_VERSION}")'
#: test hook: a folder; a file ``kill_<shard>`` in it makes the worker rendering that shard exit after its first
#: image (the file is removed first, so Ray's retry succeeds)
KILL_DIR_ENV = "FACELIGHT_TEST_KILL_DIR"


def import_ray() -> Any:
    """The ``ray`` module, or a FacelightError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise FacelightError(f"--ray needs Ray, which is not installed here: {INSTALL_HINT}") from None
    return ray


def _task(cfg_dict: dict, model_dir: str | None, piece: tuple[int, int, int, bool]) -> dict[str, Any]:
    """The Ray task: render one piece in this worker process's renderer."""
    from facelight_torch.synth import worker

    t0, t_start = time.perf_counter(), time.time()
    worker.configure_process(single_thread=True)
    r = worker.process_renderer(cfg_dict, model_dir)
    s, first, count, whole = piece
    progress = None
    kill_dir = os.environ.get(KILL_DIR_ENV)
    if kill_dir:
        marker = os.path.join(kill_dir, f"kill_{s}")

        def progress(n: int) -> None:
            if os.path.exists(marker):
                os.remove(marker)
                os._exit(1)  # a worker crash mid-shard

    res = worker.render_piece(r, first, count, whole, progress=progress)
    res["task_seconds"] = round(time.perf_counter() - t0, 3)
    res.update(pid=os.getpid(), t_start=t_start, t_end=time.time())
    return res


class RayEngine:
    """Connects to (or starts) Ray and runs pieces as tasks of one CPU each.

    Args:
        address: a running cluster (``"auto"``, ``"10.0.0.1:6379"``); None starts a local
            Ray for this run (stopped by :meth:`close`).
        num_cpus: CPUs of the local Ray (None: all cores); ignored with ``address``.
        max_retries: retries of a task whose worker died.

    Attributes:
        slots: CPUs of the cluster (how many tasks run at once).
    """

    def __init__(self, address: str | None = None, num_cpus: int | None = None, max_retries: int = 3) -> None:
        ray = import_ray()
        self._ray = ray
        self.max_retries = int(max_retries)
        self._own = False
        if not ray.is_initialized():
            kw: dict[str, Any] = {"include_dashboard": False, "logging_level": "ERROR", "log_to_driver": False,
                                  "configure_logging": True}
            try:
                if address:
                    ray.init(address=address, **kw)
                else:
                    ray.init(num_cpus=int(num_cpus or os.cpu_count() or 1), **kw)
            except Exception as e:
                where = f"the Ray cluster at {address}" if address else "a local Ray"
                raise FacelightError(f"cannot start or reach {where}: {type(e).__name__}: {e}") from None
            self._own = True
        self.slots = max(1, int(ray.cluster_resources().get("CPU", 1)))

    def run(self, cfg_dict: dict, model_dir: str | None, pieces: list[tuple[int, int, int, bool]],
            tick: Callable[[int], None] | None = None) -> Iterator[tuple[tuple[int, int, int, bool], dict[str, Any]]]:
        """Submit every piece; yield ``(piece, result)`` as they finish (any order); ``tick(count)`` per piece."""
        ray = self._ray
        remote = ray.remote(num_cpus=1, max_retries=self.max_retries)(_task)
        pending = {remote.remote(cfg_dict, model_dir, p): p for p in pieces}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                piece = pending.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as e:
                    for other in pending:
                        ray.cancel(other, force=True)
                    raise FacelightError(f"shard {piece[0]} (images {piece[1]}..{piece[1] + piece[2] - 1}) failed "
                                         f"on Ray: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}") from None
                if tick is not None:
                    tick(piece[2])
                yield piece, res

    def close(self) -> None:
        """Stop the local Ray this engine started (a cluster it connected to is only disconnected)."""
        if self._own and self._ray.is_initialized():
            self._ray.shutdown()
        self._own = False


def _noop(payload_bytes: int) -> bytes:
    return b"\0" * payload_bytes


def bench_overhead(num_cpus: int | None = None, tasks: int = 200, payload_mb: float = 10.0) -> dict[str, float]:
    """Ray's own cost per task on this machine, without rendering: start-up of a local Ray, the round trip of an
    empty one-CPU task (submitted ``tasks`` at a time, as the driver does), and of one returning ``payload_mb`` MB
    (about a compressed 256-image shard).

    Example:
        $ python -m facelight_torch.synth.ray_engine --bench
    """
    ray = import_ray()
    t0 = time.perf_counter()
    eng = RayEngine(None, num_cpus=num_cpus)
    t1 = time.perf_counter()
    try:
        f = ray.remote(num_cpus=1)(_noop)
        ray.get([f.remote(0) for _ in range(2 * eng.slots)])  # workers started
        t2 = time.perf_counter()
        ray.get([f.remote(0) for _ in range(tasks)])
        t3 = time.perf_counter()
        n = max(4, eng.slots * 2)
        size = int(payload_mb * 1e6)
        t4 = time.perf_counter()
        for ref in [f.remote(size) for _ in range(n)]:
            ray.get(ref)
        t5 = time.perf_counter()
    finally:
        eng.close()
    return {"slots": eng.slots, "init_s": t1 - t0, "noop_ms_per_task": 1e3 * (t3 - t2) / tasks,
            "payload_mb": payload_mb, "payload_ms_per_task": 1e3 * (t5 - t4) / n, "shutdown_s": time.perf_counter() - t5}


class _TreeCPU:
    """CPU seconds (user + system) of this process and all its descendants (pool workers, Ray's daemons and
    workers), sampled from /proc every ``interval`` s in a thread; a process's last sample counts after it ends."""

    def __init__(self, interval: float = 0.25) -> None:
        import threading

        self._tck = os.sysconf("SC_CLK_TCK")
        self._seen: dict[int, float] = {}
        self._stop = threading.Event()
        self._base = self._sample()
        self._thread = threading.Thread(target=self._loop, args=(interval,), daemon=True)
        self._thread.start()

    def _sample(self) -> float:
        kids: dict[int, list[tuple[int, float]]] = {}
        for name in os.listdir("/proc"):
            if not name.isdigit():
                continue
            try:
                with open(f"/proc/{name}/stat") as f:
                    st = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            kids.setdefault(int(st[1]), []).append((int(name), (int(st[11]) + int(st[12])) / self._tck))
        me = os.getpid()
        stack = [me]
        with open(f"/proc/{me}/stat") as f:
            st = f.read().rsplit(")", 1)[1].split()
        self._seen[me] = (int(st[11]) + int(st[12])) / self._tck
        while stack:
            for pid, c in kids.get(stack.pop(), []):
                self._seen[pid] = max(c, self._seen.get(pid, 0.0))
                stack.append(pid)
        return sum(self._seen.values())

    def _loop(self, interval: float) -> None:
        while not self._stop.wait(interval):
            self._sample()

    def stop(self) -> float:
        """CPU seconds since construction."""
        self._stop.set()
        self._thread.join()
        return self._sample() - self._base


def compare_engines(config: str, limit: int, rounds: int = 3, cpus: int = 2, out_root: str | None = None,
                    shard_size: int | None = None) -> list[dict[str, Any]]:
    """Interleaved A/B runs of the same render: a pool of ``cpus`` worker processes, then a local Ray with
    ``cpus`` CPUs (the order alternates each round), each into a fresh folder; per run: wall time, Ray's start-up,
    faces/s without it, the CPU of every process involved (driver, workers, Ray's daemons) per face, the workers'
    render CPU per face, and the workers' idle time per piece (``slots x (wall - Ray start-up) - render time``,
    over the pieces: start-up of the renderers, scheduling, moving the result, the driver's writes, the tail) and
    the per-shard scheduling overhead: the median gap between the end of one piece and the start of the next on
    the same worker. ``shard_size`` overrides the config's (more, smaller shards: more gaps). Checks that both engines wrote the same shard files.

    Example:
        $ python -m facelight_torch.synth.ray_engine --compare configs/synthetic.yaml --limit 512 --shard-size 32
    """
    import shutil
    import tempfile

    import numpy as np

    from facelight_torch.config import load_config
    from facelight_torch.synth.config import SyntheticConfig
    from facelight_torch.synth.driver import render_dataset

    import_ray()
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    cfg = load_config(SyntheticConfig, config)
    if shard_size:
        cfg.shard_size = int(shard_size)
    root = tempfile.mkdtemp(prefix="facelight-compare-", dir=out_root)
    rows: list[dict[str, Any]] = []
    try:
        for r in range(rounds):
            for mode in (("process", "ray") if r % 2 == 0 else ("ray", "process")):
                out = os.path.join(root, f"{mode}{r}")
                load0 = os.getloadavg()[0]
                meter = _TreeCPU()
                t0 = time.perf_counter()
                res = render_dataset(cfg, out, workers=cpus, limit=limit, progress=False, ray=(mode == "ray"))
                wall = time.perf_counter() - t0
                cpu_all = meter.stop()
                n = res["rendered"]
                run = wall - res["engine_seconds"]
                idle = res["slots"] * run - res["busy_seconds"]
                by_worker: dict[Any, list[tuple[float, float]]] = {}
                for pid, a, b in res["timeline"]:
                    by_worker.setdefault(pid, []).append((a, b))
                gaps = [nxt[0] - cur[1] for w in by_worker.values() for cur, nxt in zip(sorted(w), sorted(w)[1:])]
                rows.append({"gap_ms": 1e3 * float(np.median(gaps)) if gaps else float("nan"), "round": r, "engine": mode, "faces": n, "wall_s": wall, "ray_start_s": res["engine_seconds"],
                             "faces_per_s": n / run, "cpu_ms_per_face": 1e3 * cpu_all / n,
                             "render_cpu_ms_per_face": 1e3 * res["cpu_seconds"] / n, "pieces": res["pieces"],
                             "idle_s_per_piece": idle / max(res["pieces"], 1),
                             "load": (load0 + os.getloadavg()[0]) / 2,
                             "sha": [s["sha256"] for s in res["shards"]]})
                row = rows[-1]
                print(f"round {r} {mode:7s}: {n} faces, wall {wall:6.1f} s (Ray start-up {row['ray_start_s']:4.1f} s), "
                      f"{row['faces_per_s']:5.2f} faces/s without it, CPU {row['cpu_ms_per_face']:4.0f} ms/face all "
                      f"processes ({row['render_cpu_ms_per_face']:4.0f} rendering), {row['pieces']} pieces, idle "
                      f"{row['idle_s_per_piece']:.2f} s/piece, gap between a worker's pieces {row['gap_ms']:.0f} ms "
                      f"(median), load {row['load']:.1f}", flush=True)
                shutil.rmtree(out, ignore_errors=True)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    ref = rows[0]["sha"]
    differ = sorted({k for x in rows for k, (a, b) in enumerate(zip(x["sha"], ref)) if a != b})
    for x in rows:
        x["same_bytes"] = not differ
    if differ:
        print(f"warning: the runs wrote different bytes for shards {differ}", flush=True)
    return rows


if __name__ == "__main__":
    import argparse

    import numpy as np

    ap = argparse.ArgumentParser(prog="python -m facelight_torch.synth.ray_engine",
                                 description="Ray's per-task overhead (--bench, no rendering) or interleaved "
                                             "process-pool vs Ray renders (--compare CONFIG)")
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--bench", action="store_true")
    g.add_argument("--compare", metavar="CONFIG", help="render-faces config for the A/B runs")
    ap.add_argument("--cpus", type=int, default=None, help="CPUs (default: all; --compare: 2)")
    ap.add_argument("--tasks", type=int, default=200)
    ap.add_argument("--limit", type=int, default=512, help="--compare: faces per run")
    ap.add_argument("--rounds", type=int, default=3, help="--compare: A/B rounds")
    ap.add_argument("--shard-size", type=int, default=None, help="--compare: override the config's shard_size")
    a = ap.parse_args()
    if a.compare:
        rows = compare_engines(a.compare, a.limit, a.rounds, a.cpus or 2, shard_size=a.shard_size)
        med = {m: {k: float(np.median([x[k] for x in rows if x["engine"] == m]))
                   for k in ("faces_per_s", "cpu_ms_per_face", "render_cpu_ms_per_face", "idle_s_per_piece", "wall_s",
                           "gap_ms", "load")}
               for m in ("process", "ray")}
        p, q = med["process"], med["ray"]
        print(f"median of {a.rounds}: process {p['faces_per_s']:.2f} faces/s, {p['cpu_ms_per_face']:.0f} ms CPU/face, "
              f"idle {p['idle_s_per_piece']:.2f} s/piece, gap {p['gap_ms']:.0f} ms; ray {q['faces_per_s']:.2f} faces/s "
              f"({100 * (q['faces_per_s'] / p['faces_per_s'] - 1):+.1f} %), {q['cpu_ms_per_face']:.0f} ms CPU/face "
              f"({100 * (q['cpu_ms_per_face'] / p['cpu_ms_per_face'] - 1):+.1f} %), idle {q['idle_s_per_piece']:.2f} "
              f"s/piece, gap {q['gap_ms']:.0f} ms; wall incl. Ray start-up {q['wall_s']:.1f} s vs {p['wall_s']:.1f} s; "
              f"load {p['load']:.1f}; same shard bytes: {rows[0]['same_bytes']}")
    else:
        r = bench_overhead(a.cpus, a.tasks)
        print(f"local Ray with {r['slots']} CPUs: start-up {r['init_s']:.1f} s, empty task {r['noop_ms_per_task']:.2f} ms "
              f"per task ({a.tasks} queued), task returning {r['payload_mb']:.0f} MB {r['payload_ms_per_task']:.1f} ms, "
              f"shutdown {r['shutdown_s']:.1f} s")
