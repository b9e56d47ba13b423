"""The front of the pipelined video loop: decode on a thread, track on a second process, frames in shared memory.

Why a process: the tracker (:class:`~facelight_torch.face.tracking.HeadTracker`) releases and re-takes Python's
GIL several times a frame (colour conversion, the MediaPipe graph, PnP), and so does the back of the loop
(estimate, ~30 ctypes GL calls, numpy). On a thread next to a busy back each re-take waited for the other
thread's switch interval: tracking took 20 ms a frame instead of 5 next to a Python thread that keeps the GIL
busy, and the back's pure-Python stages ran at a third of their CPU speed (``facelight run`` stage wall vs
``stage_cpu_ms``). A process has its own GIL. Opt-in (``facelight run --front process``): in interleaved ``facelight demo`` runs
on the shared 2-core machine it was not faster than the thread front (the decode thread it adds shares this
process's GIL with the back), and it costs a second process (~116 MB peak RSS) and 0.2-0.6 s of start-up.

Flow (``queue_size`` bounds what is in flight; every hand-off is in frame order):

* the **decode thread** (this process) reads the source, skips frames of another size than the first (counted by
  the source, as in the sequential loop), copies each frame into a free slot of a shared-memory ring
  (:class:`FrameRing`) and sends the slot number to the tracker process;
* the **tracker process** runs ``HeadTracker.update`` on the slot's pixels (the same frames in the same order as
  the sequential loop, so the same landmarks and poses) and sends back the result;
* the **consumer** (the loop's main thread) gets ``(t, frame, result, decode ms, track ms, decode CPU ms, track
  CPU ms, slot)`` in order; ``frame`` is a view of the slot, which the consumer may change in place and must
  give back with :meth:`ProcessFront.release` when nothing reads it any more (the encoder thread does that after
  encoding it).

An error on the decode thread or in the tracker process is raised on the consumer's side at the same position in
the stream; a tracker process that dies is an error naming its exit code.

Example:
    >>> from facelight_torch.apps.video import open_source
    >>> src = open_source(demo_video)
    >>> with ProcessFront(src.frames, src, (480, 640), 3, focal=640.0) as front:
    ...     for t, frame, res, *_ms, slot in front:
    ...         front.release(slot)                   # frame: (480, 640, 3) uint8, a view of the shared ring
    >>> src.close()
"""
from __future__ import annotations

import os
import threading
import time
from typing import Any, Iterator

import numpy as np

from facelight_torch.errors import FacelightError

__all__ = ["FrameRing", "ProcessFront"]


class FrameRing:
    """``n`` frames (H, W, 3) uint8 in one block of shared memory (``multiprocessing.shared_memory``).

    Args:
        n: number of slots; shape: (H, W, 3); name: attach to an existing block (the tracker process) instead of
            creating one.
    """

    def __init__(self, n: int, shape: tuple[int, int, int], name: str | None = None) -> None:
        from multiprocessing import shared_memory

        self.n, self.shape = int(n), tuple(int(s) for s in shape)
        size = self.n * int(np.prod(self.shape))
        self.owner = name is None
        self.shm = shared_memory.SharedMemory(name=name, create=self.owner, size=size if self.owner else 0)
        if not self.owner:  # the creator unlinks it; an attached process must not (Python < 3.13 would)
            try:
                from multiprocessing import resource_tracker

                resource_tracker.unregister(self.shm._name, "shared_memory")  # noqa: SLF001
            except Exception:  # noqa: BLE001 - only a warning at exit is at stake
                pass
        self.frames = np.ndarray((self.n,) + self.shape, np.uint8, buffer=self.shm.buf)

    @property
    def name(self) -> str:
        return self.shm.name

    def close(self) -> None:
        """Detach (and, for the creator, free) the block. Unmaps the memory: no view of ``frames`` may be used
        afterwards (the video loop closes the encoder, which reads them, first)."""
        self.frames = None
        self.shm.close()
        if self.owner:
            try:
                self.shm.unlink()
            except FileNotFoundError:
                pass


def _tracker_main(conn_in, conn_out, ring_name: str, n: int, shape: tuple, focal: float | None) -> None:
    """The tracker process: ``("frame", slot, t, decode ms, decode CPU ms)`` in -> ``("frame", slot, t, result,
    decode ms, track ms, decode CPU ms, track CPU ms)`` out; ``("end",)`` -> ``("end", CPU ms of the process
    since ready, peak RSS MB)``; anything else (an error of the decode thread) is passed on."""
    os.environ.setdefault("GLOG_minloglevel", "2")
    try:
        from facelight_torch.face.tracking import HeadTracker, tracker_template

        ring = FrameRing(n, shape, name=ring_name)
        tracker = HeadTracker(focal=focal, template=tracker_template())
    except BaseException as e:  # noqa: BLE001 - reported on the consumer's side
        conn_out.send(("error", _picklable(e)))
        return
    t0 = os.times()
    conn_out.send(("ready",))
    try:
        while True:
            msg = conn_in.recv()
            if msg[0] != "frame":
                if msg[0] == "end":
                    import resource

                    t1 = os.times()
                    msg = ("end", 1e3 * (t1.user + t1.system - t0.user - t0.system),
                           resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
                conn_out.send(msg)
                if msg[0] in ("end", "error"):
                    return
                continue
            _, slot, t, ms_decode, cpu_decode = msg
            a, ca = time.perf_counter(), time.thread_time_ns()
            res = tracker.update(ring.frames[slot])
            b, cb = time.perf_counter(), time.thread_time_ns()
            conn_out.send(("frame", slot, t, res, ms_decode, 1e3 * (b - a), cpu_decode, 1e-6 * (cb - ca)))
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        return
    except BaseException as e:  # noqa: BLE001 - reported on the consumer's side
        try:
            conn_out.send(("error", _picklable(e)))
        except (BrokenPipeError, OSError):
            pass
    finally:
        tracker.close()
        ring.close()


def _picklable(e: BaseException) -> BaseException:
    import pickle

    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:  # noqa: BLE001
        return FacelightError(f"{type(e).__name__}: {e}")


class ProcessFront:
    """Decode (a thread) + track (a process) ahead of the consumer; see the module doc.

    Args:
        frames: iterator of (t seconds, BGR uint8 (H, W, 3)), the source's frames from the first.
        src: the :class:`~facelight_torch.apps.video.FrameSource` (``skip`` is called for frames of another
            size).
        size: (H, W) of the first frame; max_frames: stop after this many frames (None: all).
        focal: the tracker's focal length (None: ``max(W, H)``).
        queue_size: frames decoded ahead of the tracker's result; slots_extra: further slots for frames the
            consumer still holds (being rendered, waiting for the encoder).

    Attributes:
        child_cpu_ms, child_peak_rss_mb: the tracker process's CPU time (user + system) over the stream, ms, and
            its peak resident memory, MB (after the end).
        wait_ms: the consumer's time blocked waiting for results, ms.
    """

    def __init__(self, frames: Iterator, src: Any, size: tuple[int, int], max_frames: int | None,
                 focal: float | None = None, queue_size: int = 2, slots_extra: int = 7) -> None:
        import queue

        self._frames, self._src, self._size, self._max = frames, src, tuple(size), max_frames
        self.ring = FrameRing(max(1, int(queue_size)) + int(slots_extra), (size[0], size[1], 3))
        self._free: queue.Queue = queue.Queue()
        for i in range(self.ring.n):
            self._free.put(i)
        self._in_flight = threading.Semaphore(max(1, int(queue_size)))
        self._focal = focal
        self._proc = None
        self._to_child = self._from_child = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._decode, name="facelight-decode", daemon=True)
        self.child_cpu_ms = self.child_peak_rss_mb = 0.0
        self.wait_ms = 0.0
        self._started = False

    # -- life cycle
    def launch(self) -> "ProcessFront":
        """Start the tracker process (returns at once: its start-up, ~1 s of imports and the MediaPipe graph,
        runs while the caller loads the model and the renderer). Idempotent.

        The process is ``python -m facelight_torch.apps.front`` (a fresh interpreter: no GL, MediaPipe or codec
        threads forked, and unlike ``multiprocessing``'s spawn it does not re-run the caller's main script), the
        messages go over two pipes (``multiprocessing.connection``, pickled)."""
        if self._proc is not None:
            return self
        import subprocess
        import sys
        from multiprocessing.connection import Connection

        r_in, w_in = os.pipe()  # parent -> child
        r_out, w_out = os.pipe()  # child -> parent
        cmd = [sys.executable, "-m", "facelight_torch.apps.front", str(r_in), str(w_out), self.ring.name,
               str(self.ring.n), *map(str, self.ring.shape), "none" if self._focal is None else repr(float(self._focal))]
        try:
            self._proc = subprocess.Popen(cmd, pass_fds=(r_in, w_out), close_fds=True)
        except OSError:
            os.close(w_in)
            os.close(r_out)
            raise
        finally:
            os.close(r_in)
            os.close(w_out)
        self._to_child, self._from_child = Connection(w_in, readable=False), Connection(r_out, writable=False)
        return self

    def start(self) -> "ProcessFront":
        """:meth:`launch` if not yet, wait until the tracker process is ready, start the decode thread."""
        self.launch()
        msg = self._recv()
        if msg[0] == "error":
            raise msg[1]
        if msg[0] != "ready":
            raise FacelightError(f"tracker process: unexpected first message {msg[0]!r}")
        self._thread.start()
        self._started = True
        return self

    def __enter__(self) -> "ProcessFront":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Stop the decode thread and the tracker process, free the shared memory. Idempotent."""
        self._stop.set()
        if self._started:
            self._thread.join()
            self._started = False
        for c in (self._to_child, self._from_child):
            if c is not None:
                try:
                    c.close()
                except OSError:
                    pass
        if self._proc is not None:
            import subprocess

            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.terminate()
                self._proc.wait(timeout=5)
            self._proc = None
        if self.ring is not None:
            self.ring.close()
            self.ring = None

    # -- the decode thread
    def _take_slot(self) -> int | None:
        import queue

        while not self._stop.is_set():
            try:
                return self._free.get(timeout=0.1)
            except queue.Empty:
                continue
        return None

    def _decode(self) -> None:
        from facelight_torch.apps.video import _name_thread

        _name_thread("facelight-decode")
        n = 0
        try:
            while self._max is None or n < self._max:
                a, ca = time.perf_counter(), time.thread_time_ns()
                try:
                    t, frame = next(self._frames)
                except StopIteration:
                    break
                if frame.shape[:2] != self._size:
                    H, W = self._size
                    self._src.skip(f"{self._src.name} frame at t={t:.3f} s", f"{frame.shape[1]}x{frame.shape[0]}, "
                                   f"the first {W}x{H} (frames of another size are skipped)")
                    continue
                slot = self._take_slot()
                if slot is None:
                    return
                np.copyto(self.ring.frames[slot], frame)
                ms, cpu = 1e3 * (time.perf_counter() - a), 1e-6 * (time.thread_time_ns() - ca)
                while not self._in_flight.acquire(timeout=0.1):  # at most queue_size frames ahead of the consumer
                    if self._stop.is_set():
                        return
                self._to_child.send(("frame", slot, float(t), ms, cpu))
                n += 1
            self._to_child.send(("end",))
        except (BrokenPipeError, OSError, EOFError):
            return  # the consumer closed the stream
        except BaseException as e:  # noqa: BLE001 - re-raised on the consumer's side, in stream order
            try:
                self._to_child.send(("error", _picklable(e)))
            except (BrokenPipeError, OSError):
                pass

    # -- the consumer
    def _recv(self):
        try:
            return self._from_child.recv()
        except (EOFError, OSError):
            code = self._proc.wait(timeout=5) if self._proc is not None else None
            raise FacelightError(f"the tracker process ended unexpectedly (exit code {code})") from None

    def __iter__(self):
        while True:
            a = time.perf_counter()
            msg = self._recv()
            self.wait_ms += 1e3 * (time.perf_counter() - a)
            if msg[0] == "end":
                self.child_cpu_ms, self.child_peak_rss_mb = float(msg[1]), float(msg[2])
                return
            if msg[0] == "error":
                raise msg[1]
            _, slot, t, res, ms_decode, ms_track, cpu_decode, cpu_track = msg
            self._in_flight.release()
            yield t, self.ring.frames[slot], res, ms_decode, ms_track, cpu_decode, cpu_track, slot

    def release(self, slot: int) -> None:
        """Give a frame's slot back (thread-safe; the encoder thread calls it after encoding the frame)."""
        self._free.put(slot)


if __name__ == "__main__":  # the tracker process (ProcessFront.start)
    import sys
    from multiprocessing.connection import Connection

    _a = sys.argv[1:]
    _tracker_main(Connection(int(_a[0]), writable=False), Connection(int(_a[1]), readable=False), _a[2], int(_a[3]),
                  (int(_a[4]), int(_a[5]), int(_a[6])), None if _a[7] == "none" else float(_a[7]))
