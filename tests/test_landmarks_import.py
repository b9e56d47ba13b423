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
