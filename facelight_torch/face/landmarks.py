"""Face landmarks: MediaPipe FaceMesh (legacy ``solutions.face_mesh``, models bundled in the wheel).

468 landmarks per face, returned in pixel coordinates of the input image. FaceMesh sees the image through a
:class:`View`, a scale and shift whose inverse maps its landmarks back exactly:

* **tight crops** (longer side <= ``canvas_max_side`` = 320 px, such as the 168x192 Yale B crops) are enlarged
  1.5x and embedded in a mid-grey canvas (FaceMesh's detector needs context around a face that fills the image);
* **ordinary frames** (640x360, 640x480, portrait 480x640, ...) go to FaceMesh as they are;
* **large frames** (longer side > ``max_side`` = 640 px: 1280x720, 1920x1080, 4K) are tracked on a copy
  downscaled to a longer side of 640 px, so a 1080p frame costs about what a 640x480 one does;
* **crops around a face** (:meth:`View.crop`, used for small or distant faces found by
  :class:`~facelight_torch.face.detector.FaceDetector`): a square around the face, scaled to ``size`` px.

Thresholds default to values that keep the face under harsh side light (``min_detection_confidence=0.2``,
``min_tracking_confidence=0.01``).

Example:
    >>> lm = FaceLandmarker()
    >>> pts = lm.detect(grey_uint8_image)      # (468, 3) float32 (x px, y px, z px-scale) or None
    >>> pts.shape, pts.dtype
    ((468, 3), dtype('float32'))
    >>> lm.close()
"""
from __future__ import annotations

import contextlib
import os
import re
import threading
from dataclasses import dataclass

import numpy as np

__all__ = ["FaceLandmarker", "View", "NUM_LANDMARKS", "FACE_OVAL", "to_bgr", "check_image", "CANVAS_MAX_SIDE",
           "MAX_SIDE", "mediapipe_solution", "facemesh_triangles", "quiet_native_logs", "QuietStart"]

NUM_LANDMARKS = 468
#: FaceMesh's face-oval landmarks (mediapipe ``FACEMESH_FACE_OVAL``), on the silhouette of the face
FACE_OVAL = (10, 21, 54, 58, 67, 93, 103, 109, 127, 132, 136, 148, 149, 150, 152, 162, 172, 176, 234, 251, 284,
             288, 297, 323, 332, 338, 356, 361, 365, 377, 378, 379, 389, 397, 400, 454)
CANVAS_MAX_SIDE = 320  # images whose longer side is at most this are tight crops: embedded in a grey canvas
MAX_SIDE = 640  # frames whose longer side is larger are tracked on a copy downscaled to this
_GREY = 128


#: MediaPipe's native start-up log lines (TFLite's delegate note, absl's pre-init warning, glog-style ``W0000 ...
#: file.cc:N]`` lines of its calculators): written by C++ straight to file descriptor 2, past ``GLOG_minloglevel``
#: and ``TF_CPP_MIN_LOG_LEVEL``, once per graph when it starts and on its first frame
NATIVE_LOG_NOISE = re.compile(r"(INFO: Created TensorFlow Lite |WARNING: All log messages before absl::InitializeLog"
                              r"|[IWE]\d{4} [\d:.]+ +\d+ [\w.]+:\d+\] )")
_native_redirect = threading.Lock()


@contextlib.contextmanager
def quiet_native_logs(noise: re.Pattern = NATIVE_LOG_NOISE):
    """Hold back native start-up log lines: while inside, file descriptor 2 goes to a temporary file; on leaving,
    every line of it that does not match ``noise`` is written to stderr (nothing else is lost, only delayed).

    One redirect at a time: inside another thread's (or a nested) one this does nothing, and where fd 2 cannot be
    duplicated it does nothing either.

    Example:
        >>> with quiet_native_logs():
        ...     _ = os.write(2, b"W0000 00:00:1.5   42 some_calculator.cc:7] held back\\n")
    """
    if not _native_redirect.acquire(blocking=False):
        yield
        return
    try:
        import sys
        import tempfile

        try:
            sys.stderr.flush()
            saved = os.dup(2)
        except (OSError, ValueError, AttributeError):
            yield
            return
        with tempfile.TemporaryFile() as tmp:
            os.dup2(tmp.fileno(), 2)
            try:
                yield
            finally:
                with contextlib.suppress(OSError, ValueError, AttributeError):
                    sys.stderr.flush()
                os.dup2(saved, 2)
                os.close(saved)
                tmp.seek(0)
                text = tmp.read().decode("utf-8", "replace")
                kept = "".join(x for x in text.splitlines(keepends=True) if not noise.match(x))
                if kept:
                    os.write(2, kept.encode("utf-8"))
    finally:
        _native_redirect.release()


class QuietStart:
    """Calls into a MediaPipe graph, the first one inside :func:`quiet_native_logs` (a graph's first frame logs
    from C++); one per graph.

    Example:
        >>> calls = QuietStart()
        >>> calls(max, 2, 3), calls.started
        (3, True)
    """

    __slots__ = ("started",)

    def __init__(self) -> None:
        self.started = False

    def __call__(self, fn, *args):
        if self.started:
            return fn(*args)
        with quiet_native_logs():
            out = fn(*args)
        self.started = True
        return out


def mediapipe_solution(name: str):
    """The module ``mediapipe.python.solutions.<name>`` (``face_mesh``, ``face_detection``), imported without
    running the ``__init__`` of ``mediapipe`` and of ``mediapipe.python.solutions``.

    Those import the drawing utilities, which import ``matplotlib.pyplot`` (about 1.2 s and 50 MB that the video
    loop never uses). Here the two packages are registered as package modules that have not run their
    ``__init__`` (their ``__path__`` only), and then everything that ``__init__`` would import is imported except
    the two drawing modules (whose own protobuf formats are imported instead) and the Tasks API (0.3-0.6 s; it
    is imported on first use of ``mediapipe.tasks``), and of the solutions face_detection and face_mesh. That the
    others' protobuf types are registered matters: the solutions' graphs read calculator options whose protobuf
    types other solutions' modules register; with face_mesh alone FaceMesh silently misses faces (6 of 128
    Yale-preset renders). So the other solutions' ``*_pb2`` modules are imported, not their code (which
    brings ``urllib``, ``http``, ``ssl``, ``email`` and ``attr``: 4 MB of resident memory). Anything else asked
    of the packages later is imported on first use (module ``__getattr__``: ``mediapipe.<x>`` runs the real package ``__init__`` then,
    ``mediapipe.solutions.<x>`` imports that solution). When ``mediapipe``
    is already imported the ordinary module is used. ``tests/test_landmarks_import.py`` checks the landmarks equal
    those after a plain ``import mediapipe``.

    Example:
        >>> mediapipe_solution("face_mesh").FaceMesh.__name__
        'FaceMesh'
    """
    import importlib
    import importlib.util
    import sys

    if "mediapipe" not in sys.modules:
        spec = importlib.util.find_spec("mediapipe")
        if spec is None:
            raise ImportError("mediapipe is not installed (pip install mediapipe)")
        top = importlib.util.module_from_spec(spec)
        state = {"full": False}

        def _top_getattr(attr: str):
            if attr == "solutions":
                return importlib.import_module("mediapipe.python.solutions")
            if not state["full"]:  # something else of mediapipe: run its real __init__ now
                state["full"] = True
                spec.loader.exec_module(top)
                if attr in top.__dict__:
                    return top.__dict__[attr]
            raise AttributeError(f"module 'mediapipe' has no attribute {attr!r}")

        top.__getattr__ = _top_getattr
        sys.modules["mediapipe"] = top
        importlib.import_module("mediapipe.python")
        sspec = importlib.util.find_spec("mediapipe.python.solutions")
        sol = importlib.util.module_from_spec(sspec)
        sol.__getattr__ = lambda attr: importlib.import_module(f"mediapipe.python.solutions.{attr}")
        sys.modules["mediapipe.python.solutions"] = sol
        sys.modules["mediapipe.python"].solutions = sol
        for mod in _MEDIAPIPE_EAGER:  # what the two __init__ import, minus the drawing modules (matplotlib)
            importlib.import_module(mod)
        # and the names the package __init__ binds: mediapipe.python's (Image, ...) and solutions (tasks: on use)
        top.__dict__.update({k: v for k, v in vars(sys.modules["mediapipe.python"]).items() if not k.startswith("_")})
        top.solutions = sol
    return importlib.import_module(f"mediapipe.python.solutions.{name}")


def facemesh_triangles() -> np.ndarray:
    """FaceMesh's own triangles over its 468 landmarks: (F, 3) int64, F = 852, unoriented.

    mediapipe ships the tessellation as edges (``FACEMESH_TESSELATION``, 1322 undirected); its triangles are the
    3-cycles of that edge graph, except the 2 cycles that enclose no face (all three of their edges also border
    two real triangles). The surface is a disc with three holes (the eyes and the mouth: 88 boundary edges) and
    no folds, unlike a Delaunay triangulation of the landmarks' x, y, which folds where the face turns away
    (the sides, the eye corners). Raises ``ImportError`` without mediapipe.

    Example:
        >>> f = facemesh_triangles()
        >>> f.shape, int(f.max())
        ((852, 3), 467)
    """
    edges = {tuple(sorted(e)) for e in mediapipe_solution("face_mesh_connections").FACEMESH_TESSELATION}
    nbr: dict[int, set[int]] = {}
    for a, b in edges:
        nbr.setdefault(a, set()).add(b)
        nbr.setdefault(b, set()).add(a)
    tris = sorted({tuple(sorted((a, b, c))) for a, b in edges for c in nbr[a] & nbr[b]})
    count: dict[tuple[int, int], int] = {}
    for a, b, c in tris:
        for e in ((a, b), (a, c), (b, c)):
            count[e] = count.get(e, 0) + 1
    keep = [t for t in tris if min(count[(t[0], t[1])], count[(t[0], t[2])], count[(t[1], t[2])]) < 3]
    f = np.asarray(keep, np.int64)
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [0, 2]], f[:, [1, 2]]]), axis=1)
    if np.unique(e, axis=0, return_counts=True)[1].max() > 2:  # pragma: no cover - a changed mediapipe table
        raise ValueError("mediapipe's FACEMESH_TESSELATION does not give a manifold triangulation")
    return f


_MEDIAPIPE_EAGER = tuple(f"mediapipe.python.solutions.{m}" for m in (
    "face_detection", "face_mesh", "face_mesh_connections")) + tuple(f"mediapipe.framework.formats.{m}" for m in (
        "detection_pb2", "landmark_pb2", "location_data_pb2")) + tuple(f"mediapipe.{m}_pb2" for m in (
    # the protobuf types the other solutions' modules (hands, holistic, objectron, pose, selfie_segmentation)
    # register, without those modules (their code, download_utils' urllib / http / ssl / email, attr: 4 MB of
    # resident memory in the video loop, issue 12): the same descriptor pool (tests/test_landmarks_import.py)
    "calculators.image.warp_affine_calculator", "calculators.tensor.tensors_to_floats_calculator",
    "calculators.tensor.tensors_to_segmentation_calculator", "calculators.util.collection_has_min_size_calculator",
    "calculators.util.detection_label_id_to_text_calculator", "calculators.util.landmark_projection_calculator",
    "calculators.util.local_file_contents_calculator", "calculators.util.visibility_smoothing_calculator",
    "framework.tool.switch_container", "modules.holistic_landmark.calculators.roi_tracking_calculator",
    "modules.objectron.calculators.frame_annotation_to_rect_calculator"))


_FACE_MESH_CLASS = None


def _single_thread_face_mesh():
    """mediapipe's ``FaceMesh`` whose graph runs on one executor thread instead of one per core.

    The graph is a chain (image -> ROI -> tensor -> landmark model -> landmarks): with two threads its
    calculators only hand each frame from one thread to the other. One thread: the same landmarks bit for bit,
    about 0.15 ms less CPU per frame (2.56 -> 2.42 ms, 300 frames of the demo recording in tracking mode;
    issue 12). The TFLite model itself already runs on one XNNPACK thread (mediapipe's default on Linux).
    """
    global _FACE_MESH_CLASS
    if _FACE_MESH_CLASS is None:
        base = mediapipe_solution("face_mesh").FaceMesh
        from mediapipe.framework import thread_pool_executor_pb2

        from mediapipe.python import packet_creator
        from mediapipe.python._framework_bindings import _packet_getter, image_frame

        srgb = image_frame.ImageFormat.SRGB

        class _FaceMesh(base):
            def _modify_calculator_options(self, config, calculator_params) -> None:
                super()._modify_calculator_options(config, calculator_params)
                ex = next((e for e in config.executor if not e.name), None) or config.executor.add()
                ex.type = "ThreadPoolExecutor"
                opts = ex.options.Extensions[thread_pool_executor_pb2.ThreadPoolExecutorOptions.ext]
                opts.num_threads = 1

            def __init__(self, *args, **kwargs) -> None:
                super().__init__(*args, **kwargs)
                self._stream = next(iter(self._input_stream_type_info))  # "image"

            def first_face(self, rgb: np.ndarray) -> bytes | None:
                """The first face's serialised ``NormalizedLandmarkList`` for one RGB (H, W, 3) uint8 picture,
                or None: what ``process(rgb).multi_face_landmarks[0]`` holds, without ``process``'s per-call
                namedtuple class, protobuf parse and pixel copy (a read-only C-contiguous picture is shared with
                the graph, which is idle again before this returns)."""
                self._graph_outputs.clear()
                self._simulated_timestamp += 33333  # process()'s simulated 30 fps clock
                pkt = packet_creator.create_image(
                    rgb, image_format=srgb, copy=bool(rgb.flags.writeable or not rgb.flags.c_contiguous)
                ).at(self._simulated_timestamp)
                self._graph.add_packet_to_input_stream(stream=self._stream, packet=pkt)
                self._graph.wait_until_idle()
                del pkt  # a shared picture is let go here, on this thread, not on the graph's
                out = self._graph_outputs.get("multi_face_landmarks")
                if out is None or out.is_empty() or _packet_getter._get_proto_vector_size(out) == 0:
                    return None
                return _packet_getter._get_serialized_proto_list(out)[0]

        _FACE_MESH_CLASS = _FaceMesh
    return _FACE_MESH_CLASS


def to_bgr(image: np.ndarray) -> np.ndarray:
    """A uint8 image as (H, W, 3) BGR: grey (H, W) or (H, W, 1) is replicated, BGRA drops alpha.

    Example:
        >>> to_bgr(np.zeros((4, 5), np.uint8)).shape
        (4, 5, 3)
    """
    if not isinstance(image, np.ndarray):
        raise TypeError(f"image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise TypeError(f"image must be uint8, got {image.dtype}")
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    if image.ndim == 3 and image.shape[2] == 1:
        return np.repeat(image, 3, axis=2)
    if image.ndim == 3 and image.shape[2] == 3:
        return image
    if image.ndim == 3 and image.shape[2] == 4:
        return np.ascontiguousarray(image[:, :, :3])
    raise ValueError(f"image must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {image.shape}")


def check_image(image: np.ndarray) -> None:
    """Raise ``TypeError`` / ``ValueError`` unless ``image`` is a uint8 (H, W), (H, W, 1), (H, W, 3) or (H, W, 4)
    array of at least 16 x 16 pixels."""
    if not isinstance(image, np.ndarray):
        raise TypeError(f"image must be a numpy array, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise TypeError(f"image must be uint8, got {image.dtype}")
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (1, 3, 4))):
        raise ValueError(f"image must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {image.shape}")
    if image.shape[0] < 16 or image.shape[1] < 16:
        raise ValueError(f"image too small for face detection: {image.shape[:2]}")


def _to_rgb(image: np.ndarray) -> np.ndarray:
    """uint8 grey / BGR / BGRA -> contiguous (H, W, 3) RGB (one cv2 pass)."""
    import cv2

    if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
        return cv2.cvtColor(image.reshape(image.shape[:2]), cv2.COLOR_GRAY2RGB)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(to_bgr(image), cv2.COLOR_BGR2RGB)


@dataclass(frozen=True)
class View:
    """What FaceMesh is shown: a ``width`` x ``height`` picture whose pixel-edge coordinates (X, Y) map to the
    image's as ``x = x0 + X / sx``, ``y = y0 + Y / sy`` (a scale and a shift; outside the image is mid-grey).

    ``kind`` is "frame" (the image itself, possibly downscaled), "canvas" (a tight crop enlarged into a grey
    canvas) or "crop" (a square around a face).

    Example:
        >>> v = View.for_image(1080, 1920)                  # 1080p -> a 640x360 copy
        >>> (v.width, v.height, round(v.sx, 4))
        (640, 360, 0.3333)
        >>> v.to_image(np.array([[320.0, 180.0, 0.0]]))[0, :2].tolist()
        [960.0, 540.0]
    """

    kind: str
    x0: float
    y0: float
    sx: float
    sy: float
    width: int
    height: int

    @staticmethod
    def for_image(height: int, width: int, canvas_max_side: int = CANVAS_MAX_SIDE, max_side: int = MAX_SIDE,
                  min_canvas: int = 480) -> "View":
        """The default view of an ``height`` x ``width`` image (see the module doc)."""
        h, w = int(height), int(width)
        if h < 16 or w < 16:
            raise ValueError(f"image too small for face detection: {(h, w)}")
        if max(h, w) <= canvas_max_side:
            scale = 1.5
            hh, ww = int(round(h * scale)), int(round(w * scale))
            ch = max(min_canvas, hh + 2 * (hh // 2))
            cw = max(int(min_canvas * 4 / 3), ww + 2 * (ww // 2))
            oy, ox = (ch - hh) // 2, (cw - ww) // 2
            sx, sy = ww / w, hh / h
            return View("canvas", -ox / sx, -oy / sy, sx, sy, cw, ch)
        if max(h, w) > max_side:
            s = max_side / max(h, w)
            ww, hh = max(16, int(round(w * s))), max(16, int(round(h * s)))
            return View("frame", 0.0, 0.0, ww / w, hh / h, ww, hh)
        return View("frame", 0.0, 0.0, 1.0, 1.0, w, h)

    @staticmethod
    def crop(cx: float, cy: float, side: float, size: int = 320) -> "View":
        """A square of ``side`` image pixels centred at (cx, cy) (pixel-edge coordinates), shown at ``size`` px."""
        if not (side > 0 and np.isfinite(side) and np.isfinite(cx) and np.isfinite(cy)):
            raise ValueError(f"crop needs a finite centre and a positive side, got ({cx}, {cy}, {side})")
        s = size / side
        return View("crop", cx - side / 2.0, cy - side / 2.0, s, s, int(size), int(size))

    def render(self, image: np.ndarray) -> np.ndarray:
        """The view's picture of ``image`` (uint8 grey/BGR/BGRA) as contiguous RGB (height, width, 3)."""
        import cv2

        h, w = image.shape[:2]
        if self.kind == "frame":
            if (self.width, self.height) == (w, h):
                return _to_rgb(image)
            # downscale first (fewer pixels to convert). Bilinear down to 1/3 (1080p: 2 ms, against 6-12 ms for
            # INTER_AREA; FaceMesh itself samples a full frame bilinearly), area averaging below (4K)
            interp = cv2.INTER_LINEAR if self.sx >= 0.33 else cv2.INTER_AREA
            return _to_rgb(cv2.resize(image, (self.width, self.height), interpolation=interp))
        if self.kind == "canvas":
            ww, hh = int(round(w * self.sx)), int(round(h * self.sy))
            ox, oy = int(round(-self.x0 * self.sx)), int(round(-self.y0 * self.sy))
            canvas = np.full((self.height, self.width, 3), _GREY, np.uint8)
            canvas[oy:oy + hh, ox:ox + ww] = _to_rgb(cv2.resize(image, (ww, hh), interpolation=cv2.INTER_LINEAR))
            return canvas
        # crop: warpAffine works in pixel-centre coordinates: X_c = s (x_c + 0.5 - x0) - 0.5
        M = np.array([[self.sx, 0.0, self.sx * (0.5 - self.x0) - 0.5],
                      [0.0, self.sy, self.sy * (0.5 - self.y0) - 0.5]])
        interp = cv2.INTER_LINEAR if self.sx >= 0.5 else cv2.INTER_AREA
        src = image if image.ndim == 2 or image.shape[2] != 4 else image[:, :, :3]
        out = cv2.warpAffine(src, M, (self.width, self.height), flags=interp, borderMode=cv2.BORDER_CONSTANT,
                             borderValue=(_GREY, _GREY, _GREY))
        return _to_rgb(out)

    def to_image(self, pts: np.ndarray) -> np.ndarray:
        """View landmarks (N, 3) (x, y in view pixels, z in view x-pixels) -> image pixels, in place; returns them."""
        pts[:, 0] = self.x0 + pts[:, 0] / self.sx
        pts[:, 1] = self.y0 + pts[:, 1] / self.sy
        pts[:, 2] = pts[:, 2] / self.sx
        return pts


# one landmark of FaceMesh's serialised NormalizedLandmarkList: field 1 (tag 0x0A, 15 bytes) holding x, y, z as
# fixed32 fields 1-3 (tags 0x0D, 0x15, 0x1D), 17 bytes; the header bytes and where the three floats start
_RECORD_HEADER = np.array([0x0A, 15, 0x0D, 0x15, 0x1D], np.uint8)
_RECORD_HEADER_AT = [0, 1, 2, 7, 12]
_RECORD = np.dtype({"names": ["x", "y", "z"], "formats": ["<f4"] * 3, "offsets": [3, 8, 13], "itemsize": 17})


def _landmark_array(raw: bytes) -> np.ndarray:
    """(468, 3) float32 normalised x, y, z of a serialised ``NormalizedLandmarkList`` (468 landmarks).

    Read with numpy when every landmark is the plain 17-byte record (x, y, z set, no visibility / presence),
    which is what FaceMesh writes; otherwise parsed by protobuf and read field by field.

    Example:
        >>> from mediapipe.framework.formats import landmark_pb2
        >>> m = landmark_pb2.NormalizedLandmarkList()
        >>> for i in range(NUM_LANDMARKS):
        ...     _ = m.landmark.add(x=i / 1000, y=0.5, z=-0.25)
        >>> a = _landmark_array(m.SerializeToString())
        >>> a.shape, a.dtype, a[3].tolist()
        ((468, 3), dtype('float32'), [0.003000000026077032, 0.5, -0.25])
    """
    if len(raw) == 17 * NUM_LANDMARKS:
        b = np.frombuffer(raw, np.uint8).reshape(NUM_LANDMARKS, 17)
        if np.array_equal(b[:, _RECORD_HEADER_AT], np.broadcast_to(_RECORD_HEADER, (NUM_LANDMARKS, 5))):
            r = np.frombuffer(raw, _RECORD)
            out = np.empty((NUM_LANDMARKS, 3), np.float32)
            out[:, 0], out[:, 1], out[:, 2] = r["x"], r["y"], r["z"]
            return out
    from mediapipe.framework.formats import landmark_pb2

    m = landmark_pb2.NormalizedLandmarkList()
    m.ParseFromString(raw)
    return np.array([(p.x, p.y, p.z) for p in m.landmark], dtype=np.float32)


class FaceLandmarker:
    """MediaPipe FaceMesh wrapper that returns pixel landmarks or ``None`` when no face is found.

    In video mode (``static_image_mode=False``) FaceMesh tracks its own region of interest from frame to
    frame, so one instance must keep seeing one kind of view (the caller passes the same ``view`` policy every
    frame; :class:`~facelight_torch.face.finder.FaceFinder` keeps one instance for frames and one for crops).

    Args:
        static_image_mode: True for unrelated stills, False to track through a video.
        min_detection_confidence: face detector threshold (0.2 keeps side-lit faces).
        min_tracking_confidence: landmark tracking threshold in video mode.
        canvas_max_side: images whose longer side is at most this are tight crops, shown in a grey canvas.
        max_side: frames whose longer side is larger are shown downscaled to this.
    """

    def __init__(
        self,
        static_image_mode: bool = True,
        min_detection_confidence: float = 0.2,
        min_tracking_confidence: float = 0.01,
        canvas_max_side: int = CANVAS_MAX_SIDE,
        max_side: int = MAX_SIDE,
    ) -> None:
        os.environ.setdefault("GLOG_minloglevel", "2")
        os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
        with quiet_native_logs():  # the graph's start-up lines (its first frame's in detect)
            self._mesh = _single_thread_face_mesh()(  # imported lazily and lean: mediapipe_solution
                static_image_mode=static_image_mode,
                max_num_faces=1,
                refine_landmarks=False,
                min_detection_confidence=min_detection_confidence,
                min_tracking_confidence=min_tracking_confidence,
            )
            self._mesh._graph.wait_until_idle()  # its calculators open (and log) on the graph's threads
        self._calls = QuietStart()  # the graph's first frame logs from C++
        self.static_image_mode = bool(static_image_mode)
        self.canvas_max_side = int(canvas_max_side)
        self.max_side = int(max_side)
        self._views: dict[tuple[int, int], View] = {}

    def close(self) -> None:
        """Release MediaPipe's graph."""
        if self._mesh is not None:
            self._mesh.close()
            self._mesh = None

    def reset(self) -> None:
        """Forget the face tracked in video mode (the next frame runs FaceMesh's detector)."""
        if self._mesh is not None:
            self._mesh.reset()

    def __enter__(self) -> "FaceLandmarker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def view_for(self, image: np.ndarray) -> View:
        """The default :class:`View` of ``image`` (H, W) or (H, W, 3) uint8 (canvas, as is, or downscaled)."""
        h, w = image.shape[:2]
        v = self._views.get((h, w))
        if v is None:
            v = self._views[h, w] = View.for_image(h, w, self.canvas_max_side, self.max_side)
        return v

    def detect(self, image: np.ndarray, view: View | None = None, picture: np.ndarray | None = None
               ) -> np.ndarray | None:
        """Landmarks of the most prominent face.

        Args:
            image: uint8 (H, W) grey or (H, W, 3) BGR.
            view: how FaceMesh sees the image (default :meth:`view_for`).
            picture: the view's RGB picture if the caller already has it (e.g. tone-mapped); else rendered.

        Returns:
            (468, 3) float32: x, y in pixels of ``image`` and z (relative depth, same scale as x, towards the
            camera negative as in MediaPipe), or ``None`` when no face is found.
        """
        if self._mesh is None:
            raise RuntimeError("FaceLandmarker is closed")
        check_image(image)
        v = self.view_for(image) if view is None else view
        if picture is None:
            rgb = v.render(image)
            rgb.flags.writeable = False  # ours: shared with FaceMesh's graph, not copied
        else:
            rgb = picture  # shared when the caller made it read-only, else copied
        raw = self._calls(self._mesh.first_face, rgb)
        if raw is None:
            return None
        pts = _landmark_array(raw)
        pts[:, 0] *= v.width
        pts[:, 1] *= v.height
        pts[:, 2] *= v.width
        v.to_image(pts)
        if not np.all(np.isfinite(pts)):
            return None
        return pts
