"""onnxruntime inference of an exported facelight model (no torch needed at run time).

:class:`OnnxLightModel` has the interface of :class:`facelight_torch.light.model.FaceLightModel` that the rest of
facelight uses (``estimate_image``, ``points``, ``num_points``, ``degree``, ``meta``), so ``facelight evaluate
yale --model models/default.onnx`` works unchanged. Loading checks the file and its metadata and raises
:class:`~facelight_torch.errors.ModelFileError` naming the file when it is corrupted, truncated or mismatched.

Benchmark (not a test): ``python -m export.runtime --bench [--model models/default.onnx]``
prints one estimate's median microseconds (sampling included, one thread) in onnxruntime, torch and numpy;
``--floors`` prints what any graph or compiled call costs here (a 1-node graph, each added node, a numba call);
``--profile`` onnxruntime's own per-node profile of the bench input; ``--input studio`` times frame 0 of the real
studio clip (every position valid: the graph's all-valid branch) instead of the demo frame (66 clipped positions).
``--cold`` adds cold rows (each call right after :func:`evict_caches`, as in the video loop) to ``--bench`` and
a hot / cold node-by-node comparison to ``--profile``.
``--views MANIFEST`` times the loop's light path with a view set at three head poses (its near member alone,
blended, its far member alone). ``--compare A.onnx B.onnx ...`` times onnxruntime alone for several files on the
same input, interleaved round by round (hot, and cold with ``--cold``; node count and file size beside): the A/B
form for a graph change, as the machine's timings swing between runs.

Example:
    >>> from facelight_torch.paths import MODELS_DIR
    >>> m = OnnxLightModel.load(MODELS_DIR / "default.onnx", threads=1)
    >>> r = m.estimate_image(grey_or_bgr_uint8, landmarks)     # facelight_torch.light.core.Estimate
    >>> r.sh.shape, r.direction.shape
    ((3, 25), (3,))
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from facelight_torch.errors import InputError, ModelFileError, read_bytes
from facelight_torch.light.core import NO_FACE, STATUS_OK, Estimate, status_reason, with_directionless_prior

if TYPE_CHECKING:
    import onnxruntime as ort

    from facelight_torch.face.positions import SamplePositions

__all__ = ["OnnxLightModel", "OPTIMIZATION_LEVELS", "benchmark", "compare", "evict_caches", "floors", "profile",
           "view_set_bench",
           "main"]

OPTIMIZATION_LEVELS = ("disable", "basic", "extended", "all")
_REQUIRED_META = ("num_points", "sh_degree", "facelight_version", "format_version", "onnx_interface", "positions",
                  "settings", "gamma", "footprint", "eye_per_spread")


def _session(data: bytes | str, path: Path, threads: int, optimization: str):
    import onnxruntime as ort

    if optimization not in OPTIMIZATION_LEVELS:
        raise ValueError(f"optimization must be one of {OPTIMIZATION_LEVELS}, got {optimization!r}")
    if not (isinstance(threads, int) and threads >= 0):
        raise ValueError(f"threads must be an int >= 0 (0 = onnxruntime's default), got {threads!r}")
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = {
        "disable": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
        "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
        "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
        "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL,
    }[optimization]
    so.log_severity_level = 3
    try:
        return ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types for bad graphs
        msg = str(e).strip().splitlines()[0][:300] if str(e).strip() else type(e).__name__
        raise ModelFileError(f"{path}: not a valid ONNX model (corrupted or truncated: {msg})") from None


class OnnxLightModel:
    """An exported estimator in onnxruntime (see :mod:`export.wrapper` for the interface).

    Attributes:
        path: the file. meta: its metadata (strings parsed: ints, floats, JSON) incl. "name".
        positions: the :class:`~facelight_torch.face.positions.SamplePositions` stored in the metadata.
        session: the onnxruntime session.

    Example (``frame`` a uint8 BGR (H, W, 3) frame, ``landmarks`` its (468, 2) FaceMesh landmarks):
        >>> from facelight_torch.paths import MODELS_DIR
        >>> m = OnnxLightModel.load(MODELS_DIR / "default.onnx")
        >>> pts = m.points(landmarks)                                   # (J, 2) float32
        >>> pts.shape == (m.num_points, 2), {"sh", "direction", "status"} <= set(m.run(frame, pts))
        (True, True)
        >>> m.one_pass().use_pull                                       # no landmark pull's second pass
        False
        >>> e = m.estimate_image(frame, landmarks); e.usable, e.sh.shape == (3, (m.degree + 1) ** 2)
        (True, True)
        >>> m.run(frame, pts[:10])
        Traceback (most recent call last):
        ...
        facelight_torch.errors.InputError: points must be (J, 2)..., got (10, 2)
    """

    def __init__(self, session: "ort.InferenceSession", meta: dict[str, Any], positions: "SamplePositions",
                 path: Path) -> None:
        self.session = session
        self.meta = meta
        self.positions = positions
        self.path = path
        self._outputs = [o.name for o in session.get_outputs()]
        self._io = None  # IO binding to preallocated outputs, made on the first run
        self.pull = None  # the light's pull on per-image landmarks (metadata landmark_pull), removed in a second pass

    def _bind(self) -> None:
        """Bind every output to a preallocated array and ``points`` to a preallocated (J, 2) buffer (the per-frame
        run then allocates no output memory and re-binds only a new image array)."""
        K = (self.degree + 1) ** 2
        shapes = {"sh": (3, K), "direction": (3,), "sh_single": (3, K)}
        types = {"tensor(float)": np.float32, "tensor(int32)": np.int32, "tensor(double)": np.float64}
        io = self.session.io_binding()
        self._out = {}
        for o in self.session.get_outputs():
            arr = np.zeros(shapes.get(o.name, (1,)), types[o.type])
            io.bind_output(o.name, "cpu", 0, arr.dtype, list(arr.shape), arr.ctypes.data)
            self._out[o.name] = arr
        from facelight_torch.face.positions import PointsBuffer

        self._pts = np.zeros((self.num_points, 2), np.float32)
        io.bind_cpu_input("points", self._pts)  # onnxruntime reads the bound arrays' memory at run time
        # the per-frame points from landmarks, written straight into the bound buffer (this model object's own)
        self._points_into = PointsBuffer(self.positions, self._pts)
        self._image = None  # the C-contiguous image array bound last (kept alive here)
        self._io = io

    # ---------------------------------------------------------------- loading
    @staticmethod
    def load(path: str | Path, threads: int = 1, optimization: str = "all") -> "OnnxLightModel":
        """Open a ``.onnx`` estimator; raises :class:`ModelFileError` naming the file on any problem.

        Args:
            path: the file.
            threads: onnxruntime intra-op threads (1 = single-threaded, the real-time setting; 0 = default).
            optimization: graph optimisation level, one of :data:`OPTIMIZATION_LEVELS`.

        Example:
            >>> OnnxLightModel.load("/no/such/model.onnx")
            Traceback (most recent call last):
            ...
            facelight_torch.errors.ModelFileError: /no/such/model.onnx: model file not found
        """
        from facelight_torch.light.core import FORMAT_VERSION  # not light.model: no numpy estimator here
        from facelight_torch.face.positions import SamplePositions

        from .interface import ESTIMATOR_INPUTS, ESTIMATOR_OUTPUTS, ONNX_INTERFACE

        p = Path(path)
        read_bytes(p, "model file", ModelFileError)  # missing / unreadable / empty: the clear error
        # from the path, not the bytes: onnxruntime keeps a session's model bytes alive (6 MB for the default)
        sess = _session(str(p), p, threads, optimization)
        raw = dict(sess.get_modelmeta().custom_metadata_map)
        missing = [k for k in _REQUIRED_META if k not in raw]
        if missing:
            raise ModelFileError(f"{p}: not a facelight ONNX estimator (metadata lacks {', '.join(missing)})")
        try:
            fv = int(raw["format_version"])
            iv = int(raw["onnx_interface"])
            J = int(raw["num_points"])
            L = int(raw["sh_degree"])
            meta: dict[str, Any] = dict(raw)
            meta.update(num_points=J, sh_degree=L, format_version=fv, onnx_interface=iv,
                        gamma=float(raw["gamma"]), footprint=float(raw["footprint"]),
                        eye_per_spread=float(raw["eye_per_spread"]), settings=json.loads(raw["settings"]))
            pos = json.loads(raw["positions"])
        except (ValueError, TypeError, json.JSONDecodeError) as e:
            raise ModelFileError(f"{p}: corrupted metadata ({e})") from None
        if fv != FORMAT_VERSION:
            raise ModelFileError(f"{p}: model format version {fv}, this facelight reads version {FORMAT_VERSION}; "
                                 "re-export the model")
        if iv != ONNX_INTERFACE:
            raise ModelFileError(f"{p}: ONNX interface version {iv}, this facelight reads {ONNX_INTERFACE}; "
                                 "re-export the model")
        try:
            positions = SamplePositions(np.asarray(pos["triangles"]), np.asarray(pos["barycentric"]),
                                        np.asarray(pos["eye_uv"]), pos["frame"])
        except (KeyError, ValueError, TypeError) as e:
            raise ModelFileError(f"{p}: inconsistent sample positions in the metadata ({e})") from None
        if len(positions) != J:
            raise ModelFileError(f"{p}: mismatched model: metadata says num_points={J}, positions hold "
                                 f"{len(positions)}")
        ins = {i.name: i for i in sess.get_inputs()}
        outs = {o.name: o for o in sess.get_outputs()}
        if tuple(ins) != ESTIMATOR_INPUTS or any(n not in outs for n in ESTIMATOR_OUTPUTS):
            raise ModelFileError(f"{p}: wrong interface: inputs {list(ins)}, outputs {list(outs)} (expected "
                                 f"{list(ESTIMATOR_INPUTS)} -> {list(ESTIMATOR_OUTPUTS)})")
        if ins["image"].type != "tensor(uint8)" or ins["points"].type != "tensor(float)":
            raise ModelFileError(f"{p}: wrong input types {ins['image'].type}, {ins['points'].type}")
        pshape = ins["points"].shape
        if len(pshape) != 2 or pshape[0] != J or pshape[1] != 2:
            raise ModelFileError(f"{p}: mismatched model: points input is {pshape}, metadata says J={J}")
        sshape = outs["sh"].shape
        K = (L + 1) ** 2
        if len(sshape) != 2 or sshape[1] != K:
            raise ModelFileError(f"{p}: mismatched model: sh output is {sshape}, metadata says degree {L} (K={K})")
        meta.setdefault("name", p.stem)
        model = OnnxLightModel(sess, meta, positions, p)
        if "landmark_pull" in raw:  # absent (files exported before it, or a model without one): one pass
            from facelight_torch.face.landmark_pull import LandmarkPull

            model.pull = LandmarkPull.from_json(raw["landmark_pull"], str(p))
            meta.pop("landmark_pull")
        return model

    # ---------------------------------------------------------------- properties
    @property
    def num_points(self) -> int:
        """J, the number of sample positions (the ``points`` input's rows)."""
        return int(self.meta["num_points"])

    @property
    def degree(self) -> int:
        """L, the SH degree of the ``sh`` output ((3, K), K = (L + 1) ** 2)."""
        return int(self.meta["sh_degree"])

    # ---------------------------------------------------------------- per frame
    def points(self, landmarks: np.ndarray) -> np.ndarray:
        """Pixel positions (J, 2) float32 of the samples for one face's landmarks (468, >=2) (example: the class
        docstring)."""
        return self.positions.points(landmarks).astype(np.float32)

    def run(self, image: np.ndarray, points: np.ndarray, copy: bool = True) -> dict[str, np.ndarray]:
        """Raw graph outputs for a uint8 (H, W, 3) BGR image (or (H, W) grey) and (J, 2) points.

        ``copy=False`` returns the preallocated output arrays themselves (overwritten by the next call). The image is
        re-bound only when it is another array than the last call's (the same array changed in place is read as
        it is at this call: onnxruntime reads bound memory when it runs). Example: the class docstring.
        """
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8:
            raise TypeError(f"image must be a uint8 numpy array, got {getattr(image, 'dtype', type(image).__name__)}")
        if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
            g = image.reshape(image.shape[0], image.shape[1], 1)
            image = np.repeat(g, 3, axis=2)
        if image.ndim != 3 or image.shape[2] != 3:
            raise InputError(f"image must be (H, W) or (H, W, 3), got {image.shape}")
        if np.shape(points) != (self.num_points, 2):
            raise InputError(f"points must be (J, 2) = ({self.num_points}, 2), got {np.shape(points)}")
        if self._io is None:
            self._bind()
        np.copyto(self._pts, points, casting="same_kind")
        out = self._run_bound(image)
        return {k: v.copy() for k, v in out.items()} if copy else out

    def _run_bound(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """One graph run on ``image`` (a checked uint8 (H, W, 3) array) and the points already in the bound
        buffer; the preallocated outputs."""
        io = self._io
        if image is not self._image:
            if image.flags.c_contiguous:
                io.bind_cpu_input("image", image)
                self._image = image
            else:  # a contiguous copy is bound for this call only
                io.bind_cpu_input("image", np.ascontiguousarray(image))
                self._image = None
        self.session.run_with_iobinding(io)
        return self._out

    def _model_name(self, o: dict) -> str:
        """``Estimate.model`` of a run: an ``auto`` graph's ``choice`` output names the light it took (the numpy
        estimator's names: ``single`` or the broad model), else the file's solver."""
        if "choice" not in o:
            return str(self.meta.get("solver", ""))
        if not o["choice"].item():
            return "single"
        return str(self.meta["settings"].get("choice_broad_model", "lobes"))

    @property
    def use_pull(self) -> bool:
        """Whether :meth:`estimate_image` removes the landmark pull (the file has one and its settings'
        ``landmark_pull`` is on). Example: the class docstring."""
        return self.pull is not None and bool(self.meta["settings"].get("landmark_pull", True))

    def one_pass(self) -> "OnnxLightModel":
        """This model (the same session) with one-pass :meth:`estimate_image` (no landmark pull); example: the class
        docstring."""
        return OnnxLightModel(self.session, self.meta, self.positions, self.path)

    #: :meth:`estimate_image` takes ``prepare_image`` (the video loop's LightPath re-encodes around the points)
    prepares_image = True

    def estimate_image(self, image: np.ndarray, landmarks: np.ndarray | None,
                       visible: np.ndarray | None = None,
                       prepare_image: Callable[[np.ndarray], np.ndarray] | None = None) -> Estimate:
        """Light from one uint8 image (grey or BGR) and its landmarks (None = no face -> unusable), in the head
        frame; ``visible`` (J,) bool drops the other positions (their points are passed as NaN = missing).

        For a grey image ``sh`` is (1, K) (like the numpy model), else (3, K) rows R, G, B. With a landmark pull
        (:attr:`use_pull`), a second pass as :meth:`facelight_torch.light.model.FaceLightModel.estimate_image`.

        ``prepare_image`` (one pass only): called as ``prepare_image(points)`` with this frame's (J, 2) float32
        points (NaN = missing) once they are known, before the graph runs; it returns the image the graph reads
        instead of ``image`` (same shape; e.g. ``image`` re-encoded only around the points). Example: the class
        docstring.
        """
        if not self.use_pull:  # one pass (the video loop's call)
            return self._estimate_once(image, landmarks, visible, prepare_image)
        if prepare_image is not None:
            raise InputError("prepare_image needs a one-pass model (one_pass()): a second pass has other points")
        from facelight_torch.face.landmark_pull import estimate_without_pull

        return estimate_without_pull(self._estimate_once, self.pull, image, landmarks, visible)

    def _write_points(self, landmarks: np.ndarray) -> bool:
        """This frame's points into the bound input buffer; False (nothing written) when a landmark's x or y is not
        finite. :class:`~facelight_torch.face.positions.PointsBuffer` (:meth:`points`' numbers bit for bit, without
        its temporaries), or :meth:`points` itself where an instance or subclass replaces it."""
        if "points" not in self.__dict__ and type(self).points is OnnxLightModel.points:
            return self._points_into(landmarks)
        if not np.isfinite(np.asarray(landmarks, np.float64)[:, :2]).all():
            return False
        np.copyto(self._pts, self.points(landmarks), casting="same_kind")
        return True

    def _estimate_once(self, image: np.ndarray, landmarks: np.ndarray | None,
                       visible: np.ndarray | None, prepare_image=None) -> Estimate:
        """One pass of :meth:`estimate_image` (one graph run)."""
        C = 1 if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1) else 3
        if landmarks is None:
            return Estimate.unusable(C, (self.degree + 1) ** 2, NO_FACE)
        if self._io is None:
            self._bind()
        if not self._write_points(landmarks):  # a landmark's x or y is not finite
            return Estimate.unusable(C, (self.degree + 1) ** 2, NO_FACE)
        if visible is not None:
            keep = np.asarray(visible, bool)
            if keep.shape != (self.num_points,):
                raise InputError(f"visible must be ({self.num_points},) bool, got {keep.shape}")
            self._pts[~keep] = np.nan
        if prepare_image is not None:
            image = prepare_image(self._pts)
        if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3):
            o = self.run(image, self._pts, copy=False)  # grey or bad input: run's conversion and errors
        else:
            o = self._run_bound(image)
        status = o["status"].item()
        K = (self.degree + 1) ** 2
        sh = o["sh"].astype(np.float64)
        if C == 1:
            sh = sh[1:2]  # the three rows are equal for a grey image; keep the luminance-like row
        if status != STATUS_OK:
            return Estimate.unusable(C, K, status_reason(status))
        # (the one-element outputs as Python floats by ``item()``: float32 values exactly, as ``float(a[0])``)
        est = Estimate(sh, o["direction"].astype(np.float64), o["intensity"].item(), o["ambient"].item(),
                       o["confidence"].item(), True, "", self._model_name(o), o["rms"].item(), None)
        if "sh_single" in o and o["choice"].item():  # auto took its broad light: the single light beside it
            s1 = o["sh_single"].astype(np.float64)
            est.single = Estimate(s1[1:2] if C == 1 else s1, est.direction.copy(), est.intensity, est.ambient,
                                  o["confidence_single"].item(), True, "", "single", float("nan"), None)
        # the model's direction for nearly all-ambient estimates (as the numpy estimator reports it)
        return with_directionless_prior(est, self.meta["settings"].get("directionless_direction"))


# -------------------------------------------------------------------- benchmark
def _demo_input(video: str | Path | None = None, what: str = "demo recording frame 0"):
    """Frame 0 of the bundled demo recording (640 x 480 BGR; 66 of its positions are clipped highlights, so the
    graph's metric is downdated) or of ``video``, and its FaceMesh landmarks (the tracked head pose is kept in
    ``_DEMO_POSE`` for the loop's light path)."""
    import av

    from facelight_torch.face.tracking import HeadTracker
    from facelight_torch.synth.recording import demo_video_path

    with av.open(str(video or demo_video_path(None))) as c:
        frame = next(c.decode(video=0)).to_ndarray(format="bgr24")
    tracker = HeadTracker()
    try:
        res = tracker.update(frame)
    finally:
        tracker.close()
    _DEMO_POSE[0] = np.asarray(res.rotation, np.float64)
    return frame, res.landmarks, f"{what}, {frame.shape[1]}x{frame.shape[0]} BGR"


_DEMO_POSE = [np.eye(3)]  # the head pose of the last _demo_input frame
EVICT_MB = 64  # --cold: MB written between two timed calls
_EVICT: list[np.ndarray] = []


def evict_caches() -> None:
    """Write :data:`EVICT_MB` MB (an add over a float64 buffer): what the video loop's other work does to the
    caches between two frames' light paths (FaceMesh's TFLite graph, llvmpipe's rasteriser and libx264 run in
    between; a core's L2 here is 4 MB, so 64 MB leaves none of the light path's code or data in L1 / L2 and
    its pages out of the TLB). The benchmark's cold rows time each call right after it."""
    if not _EVICT:
        _EVICT.append(np.ones((EVICT_MB << 20) // 8))
    _EVICT[0] += 1.0


def _bench_inputs(model_npz, landmarks_from_yale: bool = True, source: str = "demo"):
    """The demo frame (``source="demo"``), or a Yale B image with its landmarks if available, else a synthetic
    shaded image and points."""
    if source == "demo":
        return _demo_input()
    if source == "studio":  # a real frame whose positions are all valid (the graph's all-valid branch)
        from facelight_torch.config import shared_dir

        clip = shared_dir() / "data" / "video" / "studio_talking_head.mp4"
        if not clip.is_file():
            raise ModelFileError(f"{clip}: the studio clip is not there (set FACELIGHT_SHARED)")
        return _demo_input(clip, "studio clip frame 0")
    try:
        from facelight_torch.config import shared_dir
        from facelight_torch.yale import detect_landmarks, load_yale, subject_landmarks

        root = shared_dir() / "data" / "CroppedYale"
        if landmarks_from_yale and root.is_dir():
            ds = load_yale(root, ["yaleB01"])
            lm = subject_landmarks(ds, detect_landmarks(ds, progress=False))
            i = next(i for i, im in enumerate(ds.images) if im.azimuth == 20 and im.elevation == 10)
            return np.repeat(ds.images[i].image[:, :, None], 3, 2), lm[i], "Yale B yaleB01 A+020 E+10"
    except Exception:  # noqa: BLE001 - the benchmark falls back to synthetic input
        pass
    rng = np.random.default_rng(0)
    H, W = 192, 168
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.clip(60 + 120 * (xx / W) + 20 * rng.standard_normal((H, W)), 0, 255).astype(np.uint8)
    return np.repeat(img[:, :, None], 3, 2), None, "synthetic 192x168"


def benchmark(onnx_path: str | Path, npz_path: str | Path | None = None, repeats: int = 500,
              source: str = "demo", rounds: int = 5, cold: int = 0) -> dict[str, float]:
    """Median microseconds of one estimate (sampling included) in onnxruntime (1 thread), torch and numpy:
    the median over ``rounds`` interleaved rounds of each one's median over ``repeats`` calls (wall clock;
    ``*_cpu_us``: the calling thread's CPU time, less sensitive to other jobs). ``numpy_us`` is one pass (the
    model's landmark pull off: the video loop's call); ``numpy_kernel_us``: its compiled call alone (``numpy_us``
    less it is the Python side around it). With a model that has a landmark pull, also ``pull_remove_us`` (the
    video loop's per-frame removal of the previous light's pull) and ``numpy_two_pass_us`` (``estimate_image``
    with the pull's second pass, as ``facelight evaluate yale --landmarks image``). ``loop_onnx_us`` /
    ``loop_numpy_us``: the video loop's whole per-frame light path (:class:`facelight_torch.apps.video.LightPath`:
    the previous light's pull removed, points, one estimate, the gate, head -> camera frame, the filter, camera ->
    head frame) with each model (``loop_onnx_lut_us``: the ONNX one with a camera gamma 2.2 table, the frame
    re-encoded where the estimator reads it, as ``facelight run`` does for the studio clip), and its parts
    ``rotation_us`` (the (9, 9) matrix and the two products) and ``filter_us``. ``cold`` > 0: also
    ``*_cold_us`` / ``*_cold_cpu_us``, the median of ``cold`` calls per round each right after
    :func:`evict_caches` (the loop's caches; the hot figures time a call right after the same call)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    import torch

    from facelight_torch.light.model import FaceLightModel, default_model_path
    from facelight_torch.face.sampling import footprint_radius, sample_image
    from facelight_torch.light.torch_estimator import TorchLightEstimator

    torch.set_num_threads(1)
    om = OnnxLightModel.load(onnx_path, threads=1)
    nm_file = FaceLightModel.load(npz_path or default_model_path())
    nm = nm_file.one_pass()  # one estimate per frame (the loop's); the pull's two passes are timed on their own
    img, lm, what = _bench_inputs(nm, source=source)
    if lm is None:
        rng = np.random.default_rng(1)
        pts = (rng.random((om.num_points, 2)) * [120, 140] + 20).astype(np.float32)
    else:
        pts = om.points(lm)
    est = TorchLightEstimator.from_model(nm).eval()
    ti, tp = torch.from_numpy(img), torch.from_numpy(pts)
    pts64 = pts.astype(np.float64)

    def numpy_once():  # the numpy per-frame path: compiled sampling and solve
        return nm.estimate_image(img, lm) if lm is not None else nm.estimator.estimate(
            sample_image(img, pts64, footprint_radius(pts64, nm.footprint, nm.eye_per_spread))[:, ::-1])

    fns = {"onnxruntime_us": lambda: om.run(img, pts),  # the loop's call: IO binding, 1 thread
           "torch_us": lambda: est(ti, tp), "numpy_us": numpy_once}
    if lm is not None:  # the previous numpy path for comparison: compiled sampling, then the compiled solve
        fns["numpy_two_call_us"] = lambda: nm.estimator.estimate(nm._sample_fast(img, lm)[:, ::-1])
        fused = nm._fused_for(nm.estimator, img, lm)
        if fused is not None:  # the numpy path's compiled call alone (the rest of numpy_us is the Python side)
            fns["numpy_kernel_us"] = lambda: fused.run(img, lm, None)
        if nm_file.use_pull:
            d_head = np.array([0.3, 0.2, 0.93])
            fns["pull_remove_us"] = lambda: nm_file.pull.remove(lm, d_head)
            fns["numpy_two_pass_us"] = lambda: nm_file.estimate_image(img, lm)
        fns.update(_loop_light_fns(om, nm_file, img, lm, _DEMO_POSE[0] if source != "yale" else np.eye(3)))
    runs: dict[str, list[tuple[float, float]]] = {k: [] for k in fns}
    cold_runs: dict[str, list[tuple[float, float]]] = {k: [] for k in fns if k != "torch_us"}
    with torch.inference_mode():
        for _ in range(max(1, rounds)):
            for k, fn in fns.items():
                runs[k].append(_time_cpu(fn, repeats))
                if cold > 0 and k in cold_runs:
                    cold_runs[k].append(_time_cpu(fn, cold, evict_caches))
    res = {k: float(np.median([w for w, _ in v])) for k, v in runs.items()}
    res.update({k.replace("_us", "_cpu_us"): float(np.median([c for _, c in v])) for k, v in runs.items()})
    for k, v in cold_runs.items():
        if v:
            res[k.replace("_us", "_cold_us")] = float(np.median([w for w, _ in v]))
            res[k.replace("_us", "_cold_cpu_us")] = float(np.median([c for _, c in v]))
    res["input"] = what  # type: ignore[assignment]
    res["num_points"] = om.num_points
    return res


def compare(onnx_paths: list[str | Path], source: str = "demo", repeats: int = 300, rounds: int = 7,
            cold: int = 100) -> dict[str, dict[str, float]]:
    """onnxruntime alone for several ``.onnx`` estimators on the same bench input, interleaved round by round (the
    machine's timings swing: an A/B comparison must alternate): per file the node count, the median over
    ``rounds`` of each round's median wall and CPU microseconds, hot and (``cold`` > 0) cold."""
    import onnx

    from facelight_torch.light.model import FaceLightModel, default_model_path

    models = [OnnxLightModel.load(p, threads=1) for p in onnx_paths]
    img, lm, _ = _bench_inputs(FaceLightModel.load(default_model_path()), source=source)
    pts = models[0].points(lm)
    runs: dict[int, dict[str, list[float]]] = {i: {"hot": [], "hot_cpu": [], "cold": [], "cold_cpu": []}
                                               for i in range(len(models))}
    for _ in range(max(1, rounds)):
        for i, m in enumerate(models):
            w, c = _time_cpu(lambda m=m: m.run(img, pts, copy=False), repeats)
            runs[i]["hot"].append(w)
            runs[i]["hot_cpu"].append(c)
            if cold > 0:
                w, c = _time_cpu(lambda m=m: m.run(img, pts, copy=False), cold, evict_caches)
                runs[i]["cold"].append(w)
                runs[i]["cold_cpu"].append(c)
    out = {}
    for i, p in enumerate(onnx_paths):
        r = {k: float(np.median(v)) for k, v in runs[i].items() if v}
        r["nodes"] = len(onnx.load(str(p)).graph.node)
        r["bytes"] = Path(p).stat().st_size
        out[str(p)] = r
    return out


def view_set_bench(manifest: str | Path, source: str = "demo", repeats: int = 300, rounds: int = 5,
                   cold: int = 0) -> dict[str, tuple[float, float]]:
    """The video loop's per-frame light path (:class:`facelight_torch.apps.video.LightPath`, as
    :func:`benchmark`'s ``loop_onnx_us``) with a view set (``manifest``, :mod:`facelight_torch.light.view_set`)
    at three head poses: the near member alone, the two blended, the far member alone (yaw 0, the middle of the
    range, 3 deg past it). Returns {pose: (median wall us, median CPU us)}, and ``*_cold`` rows when ``cold``."""
    from facelight_torch.apps.video import LightPath
    from facelight_torch.camera import rotation_from_euler
    from facelight_torch.light.core import load_model

    vs = load_model(manifest)
    if not getattr(vs, "view_dependent", False):
        raise ModelFileError(f"{manifest}: not a view set (a .json manifest of light/view_set.py)")
    img, lm, what = _bench_inputs(None, source=source)
    if lm is None:
        raise ModelFileError(f"--views needs a face with landmarks; the {source} input gave {what}")
    v = vs.views
    poses = {"near alone": 0.0, "blended": 0.5 * (v.full_deg + v.zero_deg), "far alone": v.zero_deg + 3.0}
    fns = {}
    for name, yaw in poses.items():
        R = rotation_from_euler(yaw, 0.0)
        pull = vs.pull if vs.use_pull else None
        lp = LightPath(vs.one_pass() if pull is not None else vs, pull)
        lp.prev_dir = R @ np.array([0.3, 0.2, 0.93]) / np.linalg.norm([0.3, 0.2, 0.93])
        clock = [0.0]

        def step(lp=lp, clock=clock, R=R):
            clock[0] += 1.0 / 30.0
            return lp.filter(lp.estimate(img, lm, R, clock[0]), R, clock[0])

        fns[name] = step
    runs: dict[str, list[tuple[float, float]]] = {k: [] for k in fns}
    runs.update({k + "_cold": [] for k in fns} if cold > 0 else {})
    for _ in range(max(1, rounds)):
        for k, fn in fns.items():
            runs[k].append(_time_cpu(fn, repeats))
            if cold > 0:
                runs[k + "_cold"].append(_time_cpu(fn, cold, evict_caches))
    return {k: (float(np.median([w for w, _ in v_])), float(np.median([c for _, c in v_]))) for k, v_ in runs.items()}


def _loop_light_fns(onnx_model, npz_model, img: np.ndarray, lm: np.ndarray, R: np.ndarray) -> dict:
    """The video loop's per-frame light path (:class:`facelight_torch.apps.video.LightPath`, pull mode
    "previous" with a fixed previous light) with the ONNX and the numpy model, and two of its parts."""
    from facelight_torch.apps.video import LightPath, gamma_lut, model_gamma

    d_cam = R @ np.array([0.3, 0.2, 0.93]) / np.linalg.norm([0.3, 0.2, 0.93])
    out = {}
    # loop_onnx_lut_us: with the gamma table of a camera gamma 2.2 (facelight run's default --gamma, with the
    # linear shipped model: the studio clip's run): the frame re-encoded where the estimator reads it
    lut = gamma_lut(2.2, model_gamma(onnx_model))
    for key, m, table in (("loop_onnx_us", onnx_model, None), ("loop_numpy_us", npz_model, None),
                          ("loop_onnx_lut_us", onnx_model, lut)):
        if key == "loop_onnx_lut_us" and table is None:
            continue
        pull = m.pull if m.use_pull else None
        lp = LightPath(m.one_pass() if pull is not None else m, pull, lut=table)
        lp.prev_dir = d_cam
        clock = [0.0]

        def step(lp=lp, clock=clock):
            clock[0] += 1.0 / 30.0
            est = lp.estimate(img, lm, R, clock[0])
            return lp.filter(est, R, clock[0])

        out[key] = step
    lp = LightPath(onnx_model.one_pass())
    est = lp.model.estimate_image(img, lm)
    sh9 = est.sh[:, :9].copy()
    rot = lp._rot

    def rotation():
        D = rot(R)
        return sh9 @ D, sh9 @ D.T

    clock = [0.0]

    def filt():
        clock[0] += 1.0 / 30.0
        return lp.filt.update(sh9, 0.8, clock[0])

    out["rotation_us"], out["filter_us"] = rotation, filt
    return out


def _time_cpu(fn, repeats: int, before=None) -> tuple[float, float]:
    """(median wall us, median CPU us of the calling thread) of ``fn()`` over ``repeats`` calls (``before()``, if
    given, runs untimed before each: e.g. :func:`evict_caches`)."""
    for _ in range(50 if before is None else 5):
        fn()
    w, c = [], []
    for _ in range(repeats):
        if before is not None:
            before()
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        fn()
        c.append(time.thread_time_ns() - c0)
        w.append(time.perf_counter_ns() - t0)
    return float(np.median(w)) / 1e3, float(np.median(c)) / 1e3


def floors(repeats: int = 3000) -> dict[str, tuple[float, float]]:
    """What the per-frame call costs before any work, on this machine: (wall us, CPU us) medians.

    onnxruntime (1 thread, ``ORT_ENABLE_ALL``) with the estimator's inputs (a 640x480x3 uint8 image, (800, 2)
    points): a 2-node graph (ReduceSum, Identity) by ``session.run`` and by ``run_with_iobinding`` (output bound to a preallocated
    array; inputs re-bound per call as the video loop does, and bound once); chains of 120 cheap nodes (scalar
    Adds; Muls on (2, 800)) give the cost per added node. numba: a compiled call with the fused kernel's 11
    arguments doing nothing; an empty Python call.
    """
    import onnx
    import onnxruntime as ort
    from numba import njit
    from onnx import TensorProto as TP
    from onnx import helper as h

    img = np.random.default_rng(0).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    pts = (np.random.default_rng(1).random((800, 2)) * 300).astype(np.float32)
    feeds = {"image": img, "points": pts}

    def session(n_nodes: int, vector: bool):
        first = h.make_node("Transpose", ["points"], ["x0"], perm=[1, 0]) if vector else \
            h.make_node("ReduceSum", ["points"], ["x0"], keepdims=0)
        nodes = [first] + [h.make_node("Mul" if vector else "Add", [f"x{i}", "one"], [f"x{i + 1}"])
                           for i in range(n_nodes)]
        nodes.append(h.make_node("ReduceSum", [f"x{n_nodes}"], ["y"], keepdims=0) if vector else
                     h.make_node("Identity", [f"x{n_nodes}"], ["y"]))
        init = [onnx.numpy_helper.from_array(np.array(1.0001 if vector else 1.0, np.float32), "one")]
        g = h.make_graph(nodes, "floor", [h.make_tensor_value_info("image", TP.UINT8, ["H", "W", 3]),
                                          h.make_tensor_value_info("points", TP.FLOAT, [800, 2])],
                         [h.make_tensor_value_info("y", TP.FLOAT, [])], initializer=init if n_nodes else [])
        m = h.make_model(g, opset_imports=[h.make_opsetid("", 17)])
        m.ir_version = 8
        so = ort.SessionOptions()
        so.intra_op_num_threads = so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        return ort.InferenceSession(m.SerializeToString(), so, providers=["CPUExecutionProvider"])

    out: dict[str, tuple[float, float]] = {}
    y = np.zeros((), np.float32)
    for n, vec in ((0, False), (120, False), (120, True)):
        s = session(n, vec)
        io = s.io_binding()
        io.bind_output("y", "cpu", 0, np.float32, [], y.ctypes.data)

        def rebind(s=s, io=io):
            io.bind_cpu_input("image", img)
            io.bind_cpu_input("points", pts)
            s.run_with_iobinding(io)

        key = "2 nodes" if n == 0 else f"{n + 2} nodes ({'(2, 800) Mul' if vec else 'scalar Add'} chain)"
        out[f"onnxruntime session.run, {key}"] = _time_cpu(lambda s=s: s.run(["y"], feeds), repeats)
        out[f"onnxruntime run_with_iobinding (inputs re-bound), {key}"] = _time_cpu(rebind, repeats)
        if n == 0:
            rebind()
            out[f"onnxruntime run_with_iobinding (bound once), {key}"] = _time_cpu(
                lambda s=s, io=io: s.run_with_iobinding(io), repeats)

    @njit(nogil=True)
    def nothing(a, b, c, d, e, f, g, h_, i, j, k):  # noqa: ARG001 - the fused kernel's argument count
        return 0

    arrs = (img, pts, np.ones(800, np.bool_), False, np.zeros(10), np.zeros(10, np.int64), np.zeros(4, np.int64),
            np.zeros(10), np.zeros(10, np.uint8), np.zeros(10, np.uint64), 0)
    out["numba call with 11 arguments, no work"] = _time_cpu(lambda: nothing(*arrs), repeats)
    out["empty Python call"] = _time_cpu(lambda: None, repeats)
    return out


def profile(onnx_path: str | Path, runs: int = 1000, source: str = "demo", cold: bool = False) -> dict[str, Any]:
    """onnxruntime's own per-node profile (``SessionOptions.enable_profiling``, one thread) of ``runs`` estimates
    on the bench input: per op type the node count and the sum of the nodes' median kernel microseconds, and the
    nodes by median. The profiler's bookkeeping between kernels inflates small nodes (a whole run takes several
    times its unprofiled time): read it for where the time goes, ``--bench`` for how much. ``cold``: each run
    right after :func:`evict_caches` (``"median"`` holds every node's median, for a hot / cold comparison)."""
    import tempfile

    import onnxruntime as ort

    from facelight_torch.light.model import FaceLightModel, default_model_path

    om = OnnxLightModel.load(onnx_path, threads=1)
    img, lm, what = _bench_inputs(FaceLightModel.load(default_model_path()), source=source)
    pts = om.points(lm) if lm is not None else (np.random.default_rng(1).random((om.num_points, 2)) * [120, 140]
                                                  + 20).astype(np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        so = ort.SessionOptions()
        so.intra_op_num_threads = so.inter_op_num_threads = 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        so.enable_profiling = True
        so.profile_file_prefix = str(Path(tmp) / "facelight")
        sess = ort.InferenceSession(str(onnx_path), so, providers=["CPUExecutionProvider"])
        feeds = {"image": np.ascontiguousarray(img), "points": pts}
        for _ in range(runs):
            if cold:
                evict_caches()
            sess.run(None, feeds)
        events = json.loads(Path(sess.end_profiling()).read_text())
    skip = min(runs // 5, 200)  # the first runs allocate
    per: dict[str, list[float]] = {}
    ops: dict[str, str] = {}
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            per.setdefault(e["name"][:-12], []).append(e["dur"])
            ops[e["name"][:-12]] = e["args"].get("op_name", "?")
    med = {k: float(np.median(v[skip:] if len(v) > skip else v)) for k, v in per.items()}
    by_op: dict[str, list[float]] = {}
    for k, v in med.items():
        by_op.setdefault(ops[k], []).append(v)
    runs_us = [e["dur"] for e in events if e.get("cat") == "Session" and e["name"] == "model_run"][skip:]
    return {"input": what, "nodes": len(med), "run_us": float(np.median(runs_us)) if runs_us else float("nan"),
            "by_op": sorted(((o, len(v), float(sum(v))) for o, v in by_op.items()), key=lambda r: -r[2]),
            "top": sorted(((k, ops[k], v) for k, v in med.items()), key=lambda r: -r[2]), "median": med, "ops": ops}


def main(argv: list[str] | None = None) -> int:
    """``python -m export.runtime --bench | --floors | --profile | --compare A.onnx B.onnx ...`` (the module
    docstring): prints the figures; returns the exit status."""
    ap = argparse.ArgumentParser(prog="python -m export.runtime", description=__doc__.splitlines()[0])
    ap.add_argument("--bench", action="store_true", help="print median microseconds per estimate")
    ap.add_argument("--floors", action="store_true", help="print the cost of an empty graph, of each added node "
                    "and of a compiled call (what bounds --bench)")
    ap.add_argument("--profile", action="store_true", help="print onnxruntime's per-node profile (op types, top "
                    "nodes) of the bench input")
    ap.add_argument("--model", default="models/default.onnx")
    ap.add_argument("--npz", default=None, help="the .npz model for the torch/numpy timings (default: bundled)")
    ap.add_argument("--repeats", type=int, default=500)
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds (the median of their medians)")
    ap.add_argument("--cold", type=int, nargs="?", const=100, default=0, metavar="N",
                    help=f"also time N calls per round (default 100) each right after writing {EVICT_MB} MB "
                    "(evict_caches: the video loop's caches, where FaceMesh, llvmpipe and x264 run between two "
                    "frames), printed beside the hot figures")
    ap.add_argument("--input", choices=("demo", "studio", "yale"), default="demo",
                    help="the bundled demo frame (640x480, clipped highlights: missing positions), frame 0 of the "
                    "real studio clip (every position valid) or a Yale B image")
    ap.add_argument("--views", default=None, metavar="MANIFEST",
                    help="the video loop's light path with a view set (e.g. models/default_views.onnx.json) at "
                    "three head poses: the near member alone, blended, the far member alone")
    ap.add_argument("--compare", nargs="+", default=None, metavar="ONNX",
                    help="onnxruntime alone for these estimators, interleaved (hot, and cold with --cold)")
    a = ap.parse_args(argv)
    if a.views:
        try:
            r = view_set_bench(a.views, a.input, a.repeats, a.rounds, a.cold)
        except ModelFileError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        print(f"the video loop's light path per frame with the view set {a.views}, input {a.input}, 1 thread; "
              f"median of {a.rounds} interleaved rounds:")
        for k, (w, c) in r.items():
            print(f"  {k:16s} {w:8.1f} us ({c:.1f} us CPU)")
        print(f"  (machine load average {os.getloadavg()[0]:.2f}; the machine is shared, timings vary)")
        return 0
    if a.compare:
        r = compare(a.compare, a.input, a.repeats, a.rounds, a.cold)
        print(f"onnxruntime, one estimate, 1 thread, IO binding, input {a.input}; median of {a.rounds} interleaved "
              f"rounds x {a.repeats} hot" + (f" / {a.cold} cold calls" if a.cold else "") + ":")
        for p, v in r.items():
            cold = (f"; cold {v['cold']:7.1f} us ({v['cold_cpu']:.1f} CPU)" if "cold" in v else "")
            print(f"  {p:44s} {v['nodes']:4d} nodes {v['bytes'] / 2**20:5.2f} MiB: hot {v['hot']:6.1f} us "
                  f"({v['hot_cpu']:.1f} CPU){cold}")
        print(f"  (machine load average {os.getloadavg()[0]:.2f}; the machine is shared, timings vary)")
        return 0
    if a.floors:
        for k, (w, c) in floors().items():
            print(f"  {k:80s} {w:7.1f} us wall, {c:7.1f} us CPU")
        print(f"  (machine load average {os.getloadavg()[0]:.2f}; medians of 3000 calls)")
        return 0
    if a.profile and a.cold:  # where a cold run's extra time goes: node by node, hot against cold
        hot, cold = profile(a.model, 400, a.input), profile(a.model, 400, a.input, cold=True)
        inc = {k: cold["median"][k] - v for k, v in hot["median"].items() if k in cold["median"]}
        tot = sum(inc.values())
        print(f"onnxruntime profile of {a.model}, hot against cold (each run after writing {EVICT_MB} MB): run "
              f"{hot['run_us']:.0f} -> {cold['run_us']:.0f} us; node medians summed "
              f"{sum(hot['median'].values()):.0f} -> {sum(cold['median'].values()):.0f} us (+{tot:.0f}), "
              f"{sum(v >= 1 for v in inc.values())} of {len(inc)} nodes +1 us or more")
        big = sorted(inc.items(), key=lambda kv: -kv[1])
        print(f"  the 10 largest increases hold {sum(v for _, v in big[:10]):.0f} us of the +{tot:.0f}:")
        for k, v in big[:10]:
            print(f"  {k:40s} {hot['ops'][k]:16s} {hot['median'][k]:7.1f} -> {cold['median'][k]:7.1f} us")
        print(f"  (machine load average {os.getloadavg()[0]:.2f}; profiling inflates small nodes)")
        return 0
    if a.profile:
        r = profile(a.model, source=a.input)
        print(f"onnxruntime profile of {a.model}, input {r['input']}: {r['nodes']} nodes after optimisation, "
              f"{r['run_us']:.0f} us per profiled run (profiling inflates small nodes)")
        print("  op type              nodes  sum of node medians us")
        for o, n, t in r["by_op"][:15]:
            print(f"  {o:20s} {n:5d} {t:10.1f}")
        print("  top nodes (median us):")
        for k, o, t in r["top"][:12]:
            print(f"  {k:40s} {o:16s} {t:8.1f}")
        print(f"  (machine load average {os.getloadavg()[0]:.2f})")
        return 0
    if not a.bench:
        ap.print_help()
        return 2
    try:
        r = benchmark(a.model, a.npz, a.repeats, a.input, a.rounds, a.cold)
    except ModelFileError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    print(f"one estimate, J={r['num_points']}, sampling included, 1 thread, input {r['input']}:")
    print(f"  onnxruntime {r['onnxruntime_us']:8.1f} us ({r['onnxruntime_cpu_us']:.1f} us CPU; median of {a.rounds} "
          f"rounds x {a.repeats})")
    print(f"  torch       {r['torch_us']:8.1f} us ({r['torch_cpu_us']:.1f} us CPU)")
    print(f"  numpy       {r['numpy_us']:8.1f} us ({r['numpy_cpu_us']:.1f} us CPU; one compiled call)")
    if "numpy_kernel_us" in r:
        print(f"    of which the compiled call {r['numpy_kernel_us']:8.1f} us ({r['numpy_kernel_cpu_us']:.1f} us CPU), "
              f"the Python side about {r['numpy_us'] - r['numpy_kernel_us']:.1f} us")
    if "numpy_two_pass_us" in r:
        print(f"  landmark pull: removal {r['pull_remove_us']:8.1f} us ({r['pull_remove_cpu_us']:.1f} us CPU; the video "
              f"loop's, per frame); numpy with the second pass {r['numpy_two_pass_us']:8.1f} us "
              f"({r['numpy_two_pass_cpu_us']:.1f} us CPU; facelight evaluate yale --landmarks image)")
    if "numpy_two_call_us" in r:
        print(f"  numpy, two calls (sampling, then solve: the previous path) {r['numpy_two_call_us']:8.1f} us "
              f"({r['numpy_two_call_cpu_us']:.1f} us CPU)")
    if "loop_onnx_us" in r:
        print("  the video loop's light path per frame (apps.video.LightPath: pull removal, points, estimate, gate, "
              "head -> camera, filter, camera -> head):")
        for k, name in (("loop_onnx_us", "with the .onnx model"), ("loop_numpy_us", "with the .npz model"),
                        ("loop_onnx_lut_us", ".onnx and a gamma table (camera 2.2: the studio run)"),
                        ("rotation_us", "of it the rotation (9 x 9 matrix, two products)"),
                        ("filter_us", "of it the filter update")):
            if k in r:
                print(f"    {name:48s} {r[k]:8.1f} us ({r[k.replace('_us', '_cpu_us')]:.1f} us CPU)")
    if a.cold:
        print(f"cold (each call right after writing {EVICT_MB} MB, as the video loop's caches are; median of "
              f"{a.rounds} rounds x {a.cold}), CPU us hot -> cold:")
        for k in r:
            if k.endswith("_cold_cpu_us"):
                hot = k.replace("_cold_cpu_us", "_cpu_us")
                print(f"  {hot.replace('_cpu_us', ''):24s} {r[hot]:8.1f} -> {r[k]:8.1f} us CPU "
                      f"({r[k] / max(r[hot], 1e-9):.1f}x)")
    print(f"  (machine load average {load:.2f}; the machine is shared, timings vary)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
