"""Where a render worker's CPU goes, per face: per thread of the process and, in the rendering thread, per part
of :meth:`FaceRenderer.render` (the identity's albedo and ambient occlusion, shadow rays, shading, rasterising,
the camera model, FaceMesh, the rest). The process is set up like a pool worker
(:func:`facelight_torch.synth.worker.configure_process`), renders image 0 as a warm-up and then images
``first .. first + count - 1`` of the config.

The parts are timed by wrapping the functions the renderer calls (the rendering thread's CPU time,
``time.thread_time``); nested parts count once, in the innermost. It only reads the renderer's module and
instance names, so it also runs against another checkout: ``PYTHONPATH=OTHER python
facelight_torch/synth/render_profile.py ...``.

Example:
    $ python -m facelight_torch.synth.render_profile --config configs/synthetic.yaml --count 64
"""
from __future__ import annotations

import argparse
import os
import time
from typing import Any, Callable

__all__ = ["profile_render", "main"]

#: (part, where the renderer calls it): an attribute of the renderer module, or of the renderer instance
_PARTS = (
    ("identity: albedo", "module", "sample_albedo"),
    ("identity: ambient occlusion", "module", "ambient_occlusion"),
    ("shadow rays", "module", "ray_visibility"),
    ("shading (incl. subsurface blur)", "module", "shade_vertices"),
    ("rasterise (GL draw + read-back)", "raster", "render"),
    ("camera model (background, noise, JPEG)", "module", "finish_image"),
    ("FaceMesh on the render (this thread)", "landmarker", "detect"),
    ("geometry: face model shape", "fm", "shape"),
    ("geometry: normals", "topo", "normals"),
    ("scene draw", "self", "sample_scene"),
)


def _thread_cpu() -> dict[str, float]:
    """CPU seconds (user + system) of every thread of this process, keyed ``name/tid``."""
    tck = os.sysconf("SC_CLK_TCK")
    out = {}
    for tid in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                st = f.read()
        except OSError:
            continue
        name = st[st.index("(") + 1: st.rindex(")")]
        fields = st.rsplit(")", 1)[1].split()
        out[f"{name}/{tid}"] = (int(fields[11]) + int(fields[12])) / tck
    return out


def profile_render(config: str, first: int = 1, count: int = 64, model_dir: str | None = None) -> dict[str, Any]:
    """Render ``count`` images from ``first`` in a worker-like process and time them.

    Returns:
        ``{"faces", "process_ms", "wall_ms", "threads": {name: ms}, "parts": {part: ms}}``, all per face; the
        rendering thread is ``main``; ``parts`` add up to its CPU time (``rest`` is what no part covers).
    """
    from facelight_torch.synth import worker

    worker.configure_process(True)
    import facelight_torch.synth.renderer as rmod
    from facelight_torch.config import load_config
    from facelight_torch.synth.config import SyntheticConfig

    cfg = load_config(SyntheticConfig, config)
    r = rmod.FaceRenderer(cfg, model_dir)
    r.render(0)
    acc: dict[str, float] = {}
    stack: list[list[float]] = []

    def wrap(part: str, fn: Callable) -> Callable:
        def timed(*a: Any, **k: Any) -> Any:
            t0 = time.thread_time()
            stack.append([0.0])
            try:
                return fn(*a, **k)
            finally:
                inner = stack.pop()[0]
                dt = time.thread_time() - t0
                acc[part] = acc.get(part, 0.0) + dt - inner
                if stack:
                    stack[-1][0] += dt
        return timed

    owners = {"module": rmod, "raster": r.raster, "landmarker": r.landmarker, "fm": r.fm, "topo": r.topo,
              "self": r}
    for part, owner, name in _PARTS:
        obj = owners[owner]
        if obj is not None and hasattr(obj, name):
            setattr(obj, name, wrap(part, getattr(obj, name)))
    th0, c0, w0, h0 = _thread_cpu(), time.process_time(), time.perf_counter(), time.thread_time()
    for i in range(first, first + count):
        r.render(i)
    main_s = time.thread_time() - h0
    cpu, wall, th1 = time.process_time() - c0, time.perf_counter() - w0, _thread_cpu()
    r.close()
    me = f"/{os.getpid()}"
    threads: dict[str, float] = {}
    for k, v in th1.items():
        name = "main" if k.endswith(me) else k.split("/")[0]
        threads[name] = threads.get(name, 0.0) + v - th0.get(k, 0.0)
    parts = {p: acc.get(p, 0.0) for p, _, _ in _PARTS}
    parts["rest"] = main_s - sum(parts.values())
    ms = 1e3 / count
    return {"faces": count, "process_ms": cpu * ms, "wall_ms": wall * ms,
            "threads": {k: v * ms for k, v in sorted(threads.items(), key=lambda kv: -kv[1]) if v > 0},
            "main_ms": main_s * ms, "parts": {k: v * ms for k, v in parts.items()}}


def main(argv: list[str] | None = None) -> int:
    """Command line: print the per-face table."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True)
    p.add_argument("--first", type=int, default=1)
    p.add_argument("--count", type=int, default=64)
    p.add_argument("--model-dir", default=None)
    a = p.parse_args(argv)
    res = profile_render(a.config, a.first, a.count, a.model_dir)
    print(f"{res['faces']} faces: process CPU {res['process_ms']:.1f} ms per face (wall {res['wall_ms']:.1f}, "
          f"load {os.getloadavg()[0]:.1f})")
    print("per thread (ms CPU per face; main = the rendering thread, its sampled and timed CPU may differ):")
    for k, v in res["threads"].items():
        print(f"  {k:40s} {v:6.1f}")
    print(f"rendering thread by part (timed {res['main_ms']:.1f} ms per face):")
    for k, v in sorted(res["parts"].items(), key=lambda kv: -kv[1]):
        print(f"  {k:40s} {v:6.1f}  {100 * v / res['main_ms']:5.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
