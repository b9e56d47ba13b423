"""Names the package's docstring examples use (``pytest --doctest-modules``, see ``scripts/test``).

Every example runs on bundled data: the default model, the first frame of the bundled demo recording, face
landmarks from the bundled FaceMesh template placed frontally in that frame, and the frame's true light.
Examples that need the Surrey Face Model or Yale B (``fm``, ``yale_root``) skip where ``/work/shared`` lacks them.
"""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


@pytest.fixture(scope="session")
def _doctest_data(tmp_path_factory):
    import cv2
    import torch

    from facelight_torch.camera import Camera
    from facelight_torch.config import shared_dir
    from facelight_torch.light.model import FaceLightModel, default_model_path
    from facelight_torch.paths import DATA_DIR, DEMO_DIR

    model = FaceLightModel.load(default_model_path())
    cap = cv2.VideoCapture(str(DEMO_DIR / "demo.mp4"))
    ok, frame = cap.read()
    cap.release()
    assert ok, "the bundled demo recording cannot be read"
    template = np.load(DATA_DIR / "facemesh_template.npz")["points"].astype(np.float64)
    landmarks = Camera.for_frame(640, 480).project(template + [0.0, 0.0, -540.0])  # (468, 2) frontal face
    with open(DEMO_DIR / "ground_truth.jsonl") as fh:
        first = json.loads(fh.readline())
    sh = np.asarray(first["sh"], np.float64)  # (3, 9) the frame's true light, camera frame
    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    ns = {"np": np, "torch": torch, "model": model, "T": model.T, "J": model.num_points, "frame": frame,
          "frame_bgr": frame, "bgr_uint8": frame, "grey_uint8_image": grey, "grey_or_bgr_uint8": frame,
          "landmarks": landmarks, "sh": sh, "sh_rgb": sh, "sh_3x9": sh,
          "direction": np.asarray(first["light_direction"]), "tmp": tmp_path_factory.mktemp("doctest"),
          "demo_video": DEMO_DIR / "demo.mp4", "shared": shared_dir()}
    return ns


@pytest.fixture(autouse=True)
def _doctest_names(request, doctest_namespace):
    """Fill the namespace only for doctests (ordinary tests do not pay for loading the data)."""
    if request.node.__class__.__name__ != "DoctestItem":
        return
    doctest_namespace.update(request.getfixturevalue("_doctest_data"))
    text = "".join(e.source for e in request.node.dtest.examples)
    from facelight_torch.config import shared_dir

    sfm = shared_dir() / "facemodels" / "sfm"
    needs_sfm = ("fm.", "fm)", "FaceRenderer(", "render_mean_face(", "get_asset(", "load_asset(", "shared /")
    if any(k in text for k in needs_sfm) and not (sfm / "sfm_shape_3448.bin").is_file():
        pytest.skip(f"Surrey Face Model not found at {sfm}")
    if "fm." in text or "fm)" in text:
        from facelight_torch.synth.facemodel import FaceModel

        doctest_namespace["fm"] = FaceModel.load()
    if "yale_root" in text:
        root = shared_dir() / "data" / "CroppedYale"
        if not root.is_dir():
            pytest.skip(f"Cropped Yale B not found at {root}")
        doctest_namespace["yale_root"] = root
