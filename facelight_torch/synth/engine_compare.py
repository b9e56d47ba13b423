"""The throughput of render-faces' engines on one machine: interleaved A/B runs of a pool of worker processes and
a local Ray on the same render (:func:`compare_engines`), with the CPU of every process involved and the
per-shard scheduling overhead (the gap between the end of one piece and the start of the next on a worker).

Example:
    $ python -m facelight_torch.synth.engine_compare --config configs/synthetic.yaml --limit 512 --shard-size 32
"""
from __future__ import annotations

import os
import time
from typing import Any

from facelight_torch.synth.ray_engine import import_ray

__all__ = ["compare_engines"]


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
    render CPU per face (and of it their rendering threads'), the steady-state rate (each worker's pieces after its
    first, so without the start-up of workers and renderers: what a long render runs at), and the workers' idle time per piece (``slots x (wall - Ray start-up) - render time``,
    over the pieces: start-up of the renderers, scheduling, moving the result, the driver's writes, the tail) and
    the per-shard scheduling overhead: the median gap between the end of one piece and the start of the next on
    the same worker. ``shard_size`` overrides the config's (more, smaller shards: more gaps). Says whether all runs
    wrote the same shard files (``same_bytes``).

    Example:
        $ python -m facelight_torch.synth.engine_compare --config configs/synthetic.yaml --limit 512 --shard-size 32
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
                by_worker: dict[Any, list[tuple[float, float, int]]] = {}
                for pid, a, b, k in res["timeline"]:
                    by_worker.setdefault(pid, []).append((a, b, k))
                gaps = [nxt[0] - cur[1] for w in by_worker.values() for cur, nxt in zip(sorted(w), sorted(w)[1:])]
                # steady state: every worker's pieces after its first (renderer made, caches warm), their images
                # over their span from the end of the first piece; summed over the workers
                later = [(sorted(w)[0][1], sorted(w)[-1][1], sum(k for *_, k in sorted(w)[1:]))
                         for w in by_worker.values() if len(w) > 1]
                steady = sum(k / (b - a) for a, b, k in later if b > a) if later else float("nan")
                rows.append({"round": r, "engine": mode, "faces": n, "wall_s": wall,
                             "ray_start_s": res["engine_seconds"], "faces_per_s": n / run,
                             "steady_faces_per_s": steady,
                             "cpu_ms_per_face": 1e3 * cpu_all / n,
                             "render_cpu_ms_per_face": 1e3 * res["cpu_seconds"] / n,
                             "thread_cpu_ms_per_face": 1e3 * res.get("thread_cpu_seconds", 0.0) / n,
                             "pieces": res["pieces"], "idle_s_per_piece": idle / max(res["pieces"], 1),
                             "gap_ms": 1e3 * float(np.median(gaps)) if gaps else float("nan"),
                             "load": (load0 + os.getloadavg()[0]) / 2, "sha": [s["sha256"] for s in res["shards"]]})
                row = rows[-1]
                print(f"round {r} {mode:7s}: {n} faces, wall {wall:6.1f} s (Ray start-up {row['ray_start_s']:4.1f} s), "
                      f"{row['faces_per_s']:5.2f} faces/s without it ({row['steady_faces_per_s']:5.2f} steady), "
                      f"CPU {row['cpu_ms_per_face']:4.0f} ms/face all "
                      f"processes ({row['render_cpu_ms_per_face']:4.0f} rendering, {row['thread_cpu_ms_per_face']:4.0f} in the rendering "
                      f"threads), {row['pieces']} pieces, idle "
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

    ap = argparse.ArgumentParser(prog="python -m facelight_torch.synth.engine_compare",
                                 description="interleaved process-pool vs Ray renders of the same faces")
    ap.add_argument("--config", required=True, help="render-faces config")
    ap.add_argument("--cpus", type=int, default=2, help="worker processes / CPUs of the local Ray")
    ap.add_argument("--limit", type=int, default=512, help="faces per run")
    ap.add_argument("--rounds", type=int, default=3, help="A/B rounds (the order alternates)")
    ap.add_argument("--shard-size", type=int, default=None, help="override the config's shard_size")
    a = ap.parse_args()
    rows = compare_engines(a.config, a.limit, a.rounds, a.cpus, shard_size=a.shard_size)
    med = {m: {k: float(np.median([x[k] for x in rows if x["engine"] == m]))
               for k in ("faces_per_s", "steady_faces_per_s", "cpu_ms_per_face", "render_cpu_ms_per_face", "idle_s_per_piece", "wall_s",
                         "gap_ms", "load")}
           for m in ("process", "ray")}
    p, q = med["process"], med["ray"]
    print(f"median of {a.rounds}: steady state (each worker's pieces after its first) process "
          f"{p['steady_faces_per_s']:.2f} faces/s, ray {q['steady_faces_per_s']:.2f} "
          f"({100 * (q['steady_faces_per_s'] / p['steady_faces_per_s'] - 1):+.1f} %)")
    print(f"median of {a.rounds}: process {p['faces_per_s']:.2f} faces/s, {p['cpu_ms_per_face']:.0f} ms CPU/face, "
          f"idle {p['idle_s_per_piece']:.2f} s/piece, gap {p['gap_ms']:.0f} ms; ray {q['faces_per_s']:.2f} faces/s "
          f"({100 * (q['faces_per_s'] / p['faces_per_s'] - 1):+.1f} %), {q['cpu_ms_per_face']:.0f} ms CPU/face "
          f"({100 * (q['cpu_ms_per_face'] / p['cpu_ms_per_face'] - 1):+.1f} %), idle {q['idle_s_per_piece']:.2f} "
          f"s/piece, gap {q['gap_ms']:.0f} ms; wall incl. Ray start-up {q['wall_s']:.1f} s vs {p['wall_s']:.1f} s; "
          f"load {p['load']:.1f}; same shard bytes: {rows[0]['same_bytes']}")
