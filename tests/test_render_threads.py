"""A render's bytes do not depend on the BLAS / OpenMP thread count of the process or on how warm it is.

The engines differ in exactly these: a Ray worker starts with ``OMP_NUM_THREADS=1``, a pool worker inherits the
driver's environment (numpy's OpenBLAS is loaded before any worker code runs), a cluster node has its own core
count, and a worker's first render is a cold one (the renderer, FaceMesh and the face model are created then).
Two fresh interpreters render the same faces of the default config (FaceMesh on): one with one thread per pool
(llvmpipe rasterising in the calling thread, as a render worker does) rendering image 0 first (cold), one with two
threads rendering it last (warm); every array must be byte-equal.
Seed 0's image 0 is one where numpy's two-thread and one-thread OpenBLAS gave ``landmarks_proj`` one float32 step
apart (1.5e-5 px) before the renderer pinned its thread pools.
"""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

_SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    from facelight_torch.synth.config import SyntheticConfig
    from facelight_torch.synth.renderer import FaceRenderer

    model_dir, out, order = sys.argv[1], sys.argv[2], [int(i) for i in sys.argv[3].split(",")]
    arrays = {}
    with FaceRenderer(SyntheticConfig(seed=0), model_dir) as r:
        for i in order:
            for k, v in r.render(i).items():
                arrays[f"{i}/{k}"] = np.asarray(v)
    np.savez(out, **arrays)
""")

_POOLS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _start(model_dir, out, order: str, threads: int) -> subprocess.Popen:
    # llvmpipe too: a render worker rasterises in its own thread (LP_NUM_THREADS=0), in-process renders use threads
    env = dict(os.environ, PYOPENGL_PLATFORM="egl", LP_NUM_THREADS=str(threads - 1), **{k: str(threads) for k in _POOLS})
    return subprocess.Popen([sys.executable, "-c", _SCRIPT, str(model_dir), str(out), order], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _result(proc: subprocess.Popen, out) -> dict[str, np.ndarray]:
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err[-2000:]
    with np.load(out) as z:
        return {k: z[k] for k in z.files}


def test_render_bytes_do_not_depend_on_thread_count_or_warmth(sfm_dir, tmp_path):
    if len(os.sched_getaffinity(0)) < 2:
        pytest.skip("one core: OpenBLAS caps its threads at the core count, so 1 and 2 threads cannot be told apart")
    p1 = _start(sfm_dir, tmp_path / "one.npz", "0,1", threads=1)   # image 0 cold, one thread per pool
    p2 = _start(sfm_dir, tmp_path / "two.npz", "1,0", threads=2)   # image 0 warm, two threads per pool
    one, two = _result(p1, tmp_path / "one.npz"), _result(p2, tmp_path / "two.npz")
    assert sorted(one) == sorted(two)
    assert np.isfinite(one["0/landmarks_proj"]).all() and np.isfinite(one["0/landmarks"]).all()  # FaceMesh ran
    differ = [k for k in one if one[k].dtype != two[k].dtype or one[k].tobytes() != two[k].tobytes()]
    detail = {k: float(np.nanmax(np.abs(one[k].astype(np.float64) - two[k].astype(np.float64)))) for k in differ}
    assert not differ, f"arrays differ between 1 and 2 threads / cold and warm (max abs difference): {detail}"


def test_single_thread_pools_pin_every_loaded_pool_and_restore_it():
    from threadpoolctl import threadpool_info

    from facelight_torch.synth.renderer import _single_thread_pools

    def pools() -> list[tuple[str, int]]:  # threadpoolctl's own fresh scan, not the renderer's cached one
        return sorted((i["filepath"], i["num_threads"]) for i in threadpool_info())

    before = pools()
    assert before, "no BLAS/OpenMP pool loaded: nothing to check"
    for _ in range(2):  # the second time from the cached scan
        with _single_thread_pools():
            assert all(n == 1 for _, n in pools()), pools()
        assert pools() == before
