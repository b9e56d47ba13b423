"""Render pieces of a face data set on Ray actors: a local Ray with the machine's cores, or an existing cluster.

One long-lived actor per CPU (:class:`RayEngine`) keeps its renderer and renders the pieces the driver hands it,
one after another (two queued; :func:`facelight_torch.synth.worker.render_piece`), returning the shard file's bytes (or a part's
arrays) to the driver, which writes them: the output folder only has to exist where ``facelight render-faces``
runs (a local folder or a shared filesystem path). An actor whose process dies is restarted by Ray and its piece
redone (``max_restarts``, ``max_task_retries``); since a shard's bytes depend only on the config, the seed and
its image range, the redone piece gives the same file.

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

__all__ = ["RAY_VERSION", "INSTALL_HINT", "import_ray", "RayEngine", "bench_overhead"]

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


def _render_piece(piece: tuple[int, int, int, bool], cfg_dict: dict, model_dir: str | None) -> dict[str, Any]:
    """Render one piece in this Ray worker process's renderer (made on the first piece, kept after)."""
    from facelight_torch.synth import worker

    t0, t_start = time.perf_counter(), time.time()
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


class _RenderActor:
    """A long-lived Ray worker (one CPU): set up once (one thread per pool, EGL), keeps its renderer (GL
    context, face model, FaceMesh, the identity cache) and renders the pieces the driver hands it one by one."""

    def __init__(self) -> None:
        from facelight_torch.synth import worker

        worker.configure_process(single_thread=True)

    def render(self, piece: tuple[int, int, int, bool], cfg_dict: dict, model_dir: str | None) -> dict[str, Any]:
        return _render_piece(piece, cfg_dict, model_dir)


#: Ray's per-node services that a render does not use, off for a local Ray started here (measured in reports/history.md:
#: with them on, an idle local Ray took ~44 ms CPU per second on this machine, the render workers' share of it
#: included). Environment variables are read by the processes ``ray.init`` starts; set only while it runs.
LOCAL_RAY_ENV = {"RAY_USAGE_STATS_ENABLED": "0", "RAY_enable_metrics_collection": "0", "RAY_enable_timeline": "0",
                 "RAY_event_stats": "0"}
LOCAL_RAY_SYSTEM_CONFIG = {"metrics_report_interval_ms": 3_600_000, "task_events_report_interval_ms": 0,
                           "enable_timeline": False}


class RayEngine:
    """Connects to (or starts) Ray and runs pieces on long-lived render actors, one per CPU.

    Each actor (``num_cpus=1``) keeps its renderer between pieces; the driver keeps two pieces queued on every
    actor and gives it the next when it returns one, so an actor starts its next piece without waiting for the
    driver (the gap between pieces was 90-120 ms with one in flight, load 17-21), and a slow or restarted actor
    holds back at most one piece that another could have taken.
    An actor whose process dies is restarted by Ray (``max_restarts``) and the piece it was rendering is redone
    (``max_task_retries``); a piece's bytes depend only on the config, the seed and its image range, so the redone
    piece is the same.

    Args:
        address: a running cluster (``"auto"``, ``"10.0.0.1:6379"``); None starts a local
            Ray for this run (stopped by :meth:`close`), without the dashboard, usage stats, metrics and task
            events (:data:`LOCAL_RAY_ENV`, :data:`LOCAL_RAY_SYSTEM_CONFIG`) and without forwarding the workers'
            output (failures still reach the driver as exceptions).
        num_cpus: CPUs of the local Ray (None: all cores); ignored with ``address``.
        max_retries: restarts of a dead actor, and retries of the piece it was rendering.

    Attributes:
        slots: CPUs of the cluster (how many actors render at once).
    """

    def __init__(self, address: str | None = None, num_cpus: int | None = None, max_retries: int = 3) -> None:
        ray = import_ray()
        self._ray = ray
        self.max_retries = int(max_retries)
        self._own = False
        self._actors: list[Any] = []
        if not ray.is_initialized():
            kw: dict[str, Any] = {"include_dashboard": False, "logging_level": "ERROR", "log_to_driver": False,
                                  "configure_logging": True}
            saved = {k: os.environ.get(k) for k in LOCAL_RAY_ENV}
            try:
                if address:
                    ray.init(address=address, **kw)
                else:
                    os.environ.update({k: v for k, v in LOCAL_RAY_ENV.items() if k not in os.environ})
                    ray.init(num_cpus=int(num_cpus or os.cpu_count() or 1), _system_config=LOCAL_RAY_SYSTEM_CONFIG,
                             **kw)
            except Exception as e:
                where = f"the Ray cluster at {address}" if address else "a local Ray"
                hint = ""
                if address and not os.environ.get("RAY_AUTH_MODE"):
                    hint = ("; a cluster from `ray start --head` uses token authentication by default: copy the head's "
                            "~/.ray/auth_token to this machine and set RAY_AUTH_MODE=token")
                raise FacelightError(f"cannot start or reach {where}: {type(e).__name__}: {e}{hint}") from None
            finally:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v
            self._own = True
        self.slots = max(1, int(ray.cluster_resources().get("CPU", 1)))

    def run(self, cfg_dict: dict, model_dir: str | None, pieces: list[tuple[int, int, int, bool]],
            tick: Callable[[int], None] | None = None) -> Iterator[tuple[tuple[int, int, int, bool], dict[str, Any]]]:
        """Render every piece on ``min(slots, len(pieces))`` actors; yield ``(piece, result)`` as they finish (any
        order); ``tick(count)`` per finished piece."""
        ray = self._ray
        if not pieces:
            return
        cls = ray.remote(num_cpus=1, max_restarts=self.max_retries, max_task_retries=self.max_retries)(_RenderActor)
        self._actors = [cls.remote() for _ in range(min(self.slots, len(pieces)))]
        cfg_ref = ray.put(cfg_dict)
        queue = list(reversed(pieces))
        pending: dict[Any, tuple[Any, tuple[int, int, int, bool]]] = {}

        def feed(actor: Any) -> None:
            if queue:
                p = queue.pop()
                pending[actor.render.remote(p, cfg_ref, model_dir)] = (actor, p)

        try:
            for _ in range(2):
                for a in self._actors:
                    feed(a)
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    actor, piece = pending.pop(ref)
                    try:
                        res = ray.get(ref)
                    except Exception as e:
                        raise FacelightError(f"shard {piece[0]} (images {piece[1]}..{piece[1] + piece[2] - 1}) failed "
                                             f"on Ray: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}") from None
                    feed(actor)
                    if tick is not None:
                        tick(piece[2])
                    yield piece, res
        finally:
            self._release()

    def _release(self) -> None:
        for a in self._actors:
            try:
                self._ray.kill(a)
            except Exception:  # already dead or Ray gone
                pass
        self._actors = []

    def close(self) -> None:
        """Stop the local Ray this engine started (a cluster it connected to is only disconnected)."""
        self._release()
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


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(prog="python -m facelight_torch.synth.ray_engine",
                                 description="Ray's per-task overhead for render-faces --ray (no rendering); the "
                                             "A/B against the process pool: python -m facelight_torch.synth.engine_compare")
    ap.add_argument("--bench", action="store_true", required=True)
    ap.add_argument("--cpus", type=int, default=None)
    ap.add_argument("--tasks", type=int, default=200)
    a = ap.parse_args()
    r = bench_overhead(a.cpus, a.tasks)
    print(f"local Ray with {r['slots']} CPUs: start-up {r['init_s']:.1f} s, empty task {r['noop_ms_per_task']:.2f} ms "
          f"per task ({a.tasks} queued), task returning {r['payload_mb']:.0f} MB {r['payload_ms_per_task']:.1f} ms, "
          f"shutdown {r['shutdown_s']:.1f} s")
