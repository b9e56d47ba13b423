"""The lean MediaPipe import of ``landmarks.mediapipe_solution`` (no matplotlib) gives FaceMesh the same
landmarks as a plain ``import mediapipe``: the reference is MediaPipe's own package import, in a fresh interpreter
each (with face_mesh alone registered, FaceMesh silently missed some of these Yale-preset renders), and the
same protobuf modules registered without the other solutions' code."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

CODE = """import sys
import numpy as np
if sys.argv[1] == "plain":
    import mediapipe  # noqa: F401 - the reference: MediaPipe's own package __init__
from facelight_torch.face.landmarks import FaceLandmarker
images = np.load(sys.argv[2])["images"]
lm = FaceLandmarker(static_image_mode=True)
out = np.full((len(images), 468, 2), np.nan, np.float32)
for i, im in enumerate(images):
    p = lm.detect(im)
    if p is not None:
        out[i] = p[:, :2]
np.save(sys.argv[3], out)
pb2 = lambda: {m for m in sys.modules if m.startswith("mediapipe") and m.endswith("_pb2")}
before, code = pb2(), ("urllib.request" in sys.modules, "attr" in sys.modules)
import importlib
for name in ("face_detection", "face_mesh", "hands", "holistic", "objectron", "pose", "selfie_segmentation"):
    importlib.import_module("mediapipe.python.solutions." + name)
print(" ".join(sorted(pb2() - before)) or "-")  # protobuf modules the solutions' code registers beyond those
print(*code)
print("matplotlib" in sys.modules)
"""


def test_lean_mediapipe_import_gives_the_plain_imports_landmarks(sfm_dir, tmp_path) -> None:
    from dataclasses import replace

    from facelight_torch.config import load_config
    from facelight_torch.paths import REPO_DIR
    from facelight_torch.synth.config import SyntheticConfig
    from facelight_torch.synth.renderer import FaceRenderer

    cfg = load_config(SyntheticConfig, REPO_DIR / "configs" / "synthetic.yaml")
    cfg = replace(cfg, detect_landmarks=False)
    with FaceRenderer(cfg, sfm_dir) as r:
        images = np.stack([r.render(i)["image"] for i in (0, 1, 4, 10)])
    np.savez(tmp_path / "images.npz", images=images)
    env = dict(os.environ, GLOG_minloglevel="2")
    got = {}
    for mode in ("plain", "lean"):
        res = subprocess.run([sys.executable, "-c", CODE, mode, str(tmp_path / "images.npz"),
                              str(tmp_path / f"{mode}.npy")], capture_output=True, text=True, env=env, timeout=300)
        assert res.returncode == 0, res.stderr[-2000:]
        got[mode] = (np.load(tmp_path / f"{mode}.npy"), *res.stdout.strip().splitlines()[-3:])
    assert got["lean"][3] == "False" and got["plain"][3] == "True"  # the lean import leaves matplotlib out
    # every protobuf module of the solutions registered before FaceMesh ran (the other solutions' *_pb2), without
    # those solutions' code (urllib, attr)
    assert got["lean"][1] == "-" and got["plain"][1] == "-"
    assert got["lean"][2] == "False False" and got["plain"][2] == "True True"
    assert np.isfinite(got["plain"][0]).all()  # every render has a face
    assert np.array_equal(got["lean"][0], got["plain"][0])


LOG_CODE = """import os, sys
import numpy as np
img = np.full((480, 640, 3), 90, np.uint8)
if sys.argv[1] == "plain":  # the reference: MediaPipe's own FaceMesh and FaceDetection, as MediaPipe runs them
    import mediapipe as mp
    with mp.solutions.face_mesh.FaceMesh(static_image_mode=False) as m:
        m.process(img)
    with mp.solutions.face_detection.FaceDetection(model_selection=1) as d:
        d.process(img)
else:
    from facelight_torch.face.detector import FaceDetector
    from facelight_torch.face.landmarks import FaceLandmarker, quiet_native_logs
    with FaceLandmarker(static_image_mode=False) as lm:
        lm.detect(img)
    with FaceDetector() as det:
        det.detect(img)
    with quiet_native_logs():
        os.write(2, b"a line of our own\\n")
"""


def test_mediapipe_start_up_logs_held_back() -> None:
    """MediaPipe's C++ start-up lines (TFLite's delegate note, absl's pre-init warning, its calculators' ``W0000``
    lines), which plain MediaPipe prints, do not reach stderr through facelight's FaceLandmarker and FaceDetector;
    a line of another kind written meanwhile still does."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [os.getcwd(), os.environ.get("PYTHONPATH")]))}
    plain = subprocess.run([sys.executable, "-c", LOG_CODE, "plain"], capture_output=True, text=True, env=env,
                           timeout=300)
    ours = subprocess.run([sys.executable, "-c", LOG_CODE, "ours"], capture_output=True, text=True, env=env,
                          timeout=300)
    assert plain.returncode == 0 and ours.returncode == 0, plain.stderr + ours.stderr
    for noise in ("XNNPACK delegate", "absl::InitializeLog", "inference_feedback_manager.cc"):
        assert noise in plain.stderr, (noise, plain.stderr)  # else the check below would prove nothing
        assert noise not in ours.stderr, ours.stderr
    assert "a line of our own" in ours.stderr
