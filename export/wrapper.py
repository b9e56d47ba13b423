"""ONNX export wrappers with a fixed tensor interface (like segment-anything's ``SamOnnxModel``).

Estimator graph (``models/default.onnx``):

==============  =========  ==============  ===========================================================
name            dtype      shape           meaning
==============  =========  ==============  ===========================================================
``image``       uint8      [H, W, 3]       BGR image (H, W dynamic); grey images: repeat the channel
``points``      float32    [J, 2]          pixel x, y of the model's J sample positions (NaN = missing)
``sh``          float32    [3, K]          light, rows R, G, B, **head frame** (zeros when unusable)
``direction``   float32    [3]             unit dominant light direction, head frame (zeros when unusable)
``intensity``   float32    [1]             strength of the directional part
``confidence``  float32    [1]             0 .. 1 (0 when unusable)
``status``      int32      [1]             0 usable, 1 too few valid positions, 2 face too dark,
                                           3 numerical failure (extra output)
``ambient``     float32    [1]             ambient (band 0) part of the luminance light (extra output)
``rms``         float32    [1]             residual RMS in median-normalised units (extra output)
==============  =========  ==============  ===========================================================

For solver ``single`` (the bundled models) the graph is written node by node by :mod:`export.fast_graph` from
:class:`~facelight_torch.light.fast_single.FastSingleEstimator` (the frame-independent terms precomputed; ~260-310
nodes run); ``ls`` / ``ridge`` are traced from :class:`~facelight_torch.light.torch_estimator.TorchLightEstimator`.
Frames: the graph takes no head pose; its light is in the head frame (:mod:`facelight_torch.face.head_frame`)
and the caller turns it into the camera frame with the tracked rotation R, ``E_camera = rotate_sh(E_head, R)``
(``facelight_torch.light.sh.rotate_sh_np``), as ``facelight run`` does (parity: ``tests/test_light_frame.py``).

Shading graph (``models/default_shading.onnx``, a separate small file): ``transfer`` float32 [V, K] and ``sh``
float32 [3, K] -> ``rgb`` float32 [V, 3] (``rgb = transfer @ sh^T``; V dynamic).

The estimator's ``metadata_props`` (all strings): ``num_points``, ``sh_degree``, ``facelight_version``,
``format_version`` (the model format, :data:`facelight_torch.light.model.FORMAT_VERSION`), ``onnx_interface``
(this interface's version), ``positions`` (JSON: ``triangles`` (J, 3) landmark indices, ``barycentric``
(J, 3), ``eye_uv`` (J, 2), ``frame``) so any client can compute ``points`` from the 468 FaceMesh landmarks
(``points_j = sum_i barycentric[j, i] * landmarks[triangles[j, i], :2]`` for frame "landmarks"),
``settings`` (JSON), ``gamma``, ``footprint``, ``eye_per_spread``, ``name``, ``solver``, ``outputs``, and, when the
model has one, ``landmark_pull`` (JSON: the light's pull on per-image landmarks,
:meth:`facelight_torch.face.landmark_pull.LandmarkPull.to_json`; the runtime's second pass, outside the graph).

Example:
    >>> from facelight_torch.light.model import FaceLightModel, default_model_path
    >>> m = FaceLightModel.load(default_model_path())
    >>> est_bytes = export_estimator_bytes(m, opset=17)
    >>> shade_bytes = export_shading_bytes(m.degree)
    >>> est_bytes[:2] == shade_bytes[:2] == b"\x08\x08"        # ONNX protobuf, IR version 8
    True
"""
from __future__ import annotations

import io
import json
import warnings
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import Tensor, nn

from facelight_torch import __version__
from facelight_torch.light.shading import sh_shading
from facelight_torch.light.fast_single import FastSingleEstimator
from facelight_torch.light.torch_estimator import TorchLightEstimator

if TYPE_CHECKING:
    from facelight_torch.light.estimator import EstimatorSettings
    from facelight_torch.light.model import FaceLightModel

__all__ = ["EstimatorOnnxModel", "ShadingOnnxModel", "export_estimator_bytes", "export_shading_bytes",
           "export_module", "EXPORT_DTYPE",
           "model_metadata", "ESTIMATOR_INPUTS", "ESTIMATOR_OUTPUTS", "SHADING_INPUTS", "SHADING_OUTPUTS",
           "ONNX_INTERFACE", "DEFAULT_OPSET"]

from .interface import (DEFAULT_OPSET, ESTIMATOR_INPUTS, ESTIMATOR_OUTPUTS, ONNX_INTERFACE,  # noqa: E402
                        SHADING_INPUTS, SHADING_OUTPUTS)


class EstimatorOnnxModel(nn.Module):
    """Fixed-interface wrapper: ``forward(image uint8 (H, W, 3), points float32 (J, 2)) -> 7 tensors``
    in the order of :data:`ESTIMATOR_OUTPUTS` (see the module docstring). Not checked: it is what the ONNX
    export traces (the exported graph's inputs have fixed ranks and dtypes; onnxruntime names a mismatch).

    Example (``model`` a FaceLightModel with solver ``ls``, which is traced through this wrapper):
        >>> w = EstimatorOnnxModel(export_module(model.with_settings(solver="ls", polish=False)))
        >>> out = w(torch.from_numpy(frame), torch.from_numpy(model.points(landmarks)).float())
        >>> len(out) == len(ESTIMATOR_OUTPUTS), out[0].shape == (3, (model.degree + 1) ** 2), out[4].dtype
        (True, True, torch.int32)
    """

    def __init__(self, estimator: nn.Module) -> None:
        super().__init__()
        self.estimator = estimator

    def forward(self, image: Tensor, points: Tensor) -> tuple[Tensor, ...]:
        """image uint8 (H, W, 3) BGR, points float32 (J, 2) -> the outputs of :data:`ESTIMATOR_OUTPUTS`."""
        o = self.estimator(image, points)
        return tuple(o[k].to(torch.float32) if o[k].is_floating_point() else o[k] for k in ESTIMATOR_OUTPUTS)


#: dtype of the exported solve: float64 normal equations keep ONNX and PyTorch within 1e-4 even for RTF
#: matrices with condition numbers in the hundreds (float32 drifted to 6e-4 on the synthetic-only model);
#: the interface stays float32
EXPORT_DTYPE = torch.float64


def broad_auto(settings: "EstimatorSettings") -> bool:
    """True for solver ``auto`` with the broad rule as the ONNX graph writes it (not robust, the single light's
    direction reported): the single light's graph plus the broad step (:func:`export.fast_graph.single_graph`).

    Example:
        >>> from facelight_torch.light.estimator import EstimatorSettings
        >>> broad_auto(EstimatorSettings(solver="auto")), broad_auto(EstimatorSettings(solver="single"))
        (True, False)
    """
    s = settings
    return (s.solver == "auto" and s.choice_rule == "broad" and not s.robust
            and s.choice_broad_direction == "single")


def export_module(model: "FaceLightModel") -> nn.Module:
    """The torch estimator exactly as it is exported (the reference the export check compares against).

    Solver ``single`` (the bundled models): :class:`~facelight_torch.light.fast_single.FastSingleEstimator`, the
    short per-frame graph with the frame-independent terms precomputed; ``ls`` / ``ridge``:
    :class:`~facelight_torch.light.torch_estimator.TorchLightEstimator`.

    Example (``model`` a FaceLightModel):
        >>> type(export_module(model.with_settings(solver="single", polish=False))).__name__
        'FastSingleEstimator'
        >>> type(export_module(model.with_settings(solver="ridge", polish=False))).__name__
        'TorchLightEstimator'
    """
    if model.settings.solver == "single" and not model.settings.robust:
        return FastSingleEstimator.from_model(model, EXPORT_DTYPE).eval()
    if broad_auto(model.settings):  # the single light of auto; the broad step is written by export.fast_graph
        return FastSingleEstimator.from_model(model.with_settings(solver="single", polish=False), EXPORT_DTYPE).eval()
    return TorchLightEstimator.from_model(model, EXPORT_DTYPE).eval()


class ShadingOnnxModel(nn.Module):
    """``forward(transfer (V, K), sh (3, K)) -> rgb (V, 3)`` (see :func:`facelight_torch.light.shading.sh_shading`,
    which checks the shapes).

    Example:
        >>> ShadingOnnxModel()(torch.eye(4), torch.arange(12.0).reshape(3, 4))[1]      # vertex 1 = column 1
        tensor([1., 5., 9.])
    """

    def forward(self, transfer: Tensor, sh: Tensor) -> Tensor:
        """transfer (V, K), sh (3, K) -> rgb (V, 3)."""
        return sh_shading(transfer, sh)


def model_metadata(model: "FaceLightModel") -> dict[str, str]:
    """The estimator file's ``metadata_props`` for a :class:`~facelight_torch.light.model.FaceLightModel`.

    Example (``model`` a FaceLightModel):
        >>> md = model_metadata(model)
        >>> int(md["num_points"]) == model.num_points, json.loads(md["positions"])["frame"]
        (True, 'landmarks')
    """
    from dataclasses import asdict

    from facelight_torch.light.model import FORMAT_VERSION

    pos = model.positions
    positions = {
        "frame": pos.frame,
        "triangles": pos.triangles.astype(int).tolist(),
        "barycentric": [[float(np.float32(v)) for v in row] for row in pos.barycentric],
        "eye_uv": [[float(np.float32(v)) for v in row] for row in pos.eye_uv],
    }
    return {
        "num_points": str(model.num_points),
        "sh_degree": str(model.degree),
        "facelight_version": __version__,
        "format_version": str(FORMAT_VERSION),
        "onnx_interface": str(ONNX_INTERFACE),
        "name": str(model.meta.get("name", "model")),
        "solver": model.settings.solver,
        "settings": json.dumps(asdict(model.settings)),
        "gamma": repr(float(model.gamma)),
        "footprint": repr(float(model.footprint)),
        "eye_per_spread": repr(float(model.eye_per_spread)),
        "positions": json.dumps(positions, separators=(",", ":")),
        "inputs": "image uint8 [H, W, 3] BGR; points float32 [J, 2] pixel x, y",
        "outputs": ", ".join(ESTIMATOR_OUTPUTS),
        **({"landmark_pull": model.pull.to_json()} if getattr(model, "pull", None) is not None else {}),
    }


def _to_onnx_bytes(module: nn.Module, args: tuple, input_names, output_names, dynamic_axes, opset: int) -> bytes:
    buf = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(module, args, buf, dynamo=False, input_names=list(input_names),
                          output_names=list(output_names), dynamic_axes=dynamic_axes, opset_version=opset,
                          do_constant_folding=True)
    return buf.getvalue()


def export_estimator_bytes(model: "FaceLightModel", opset: int = DEFAULT_OPSET) -> bytes:
    """The estimator ONNX graph of a FaceLightModel, with metadata, as bytes (checked by ``onnx.checker``;
    example: the module docstring)."""
    import onnx

    est = export_module(model)
    if isinstance(est, FastSingleEstimator):  # written node by node (export.fast_graph), not traced
        from .fast_graph import single_graph

        proto = single_graph(est, opset, model.estimator if broad_auto(model.settings) else None)
    else:
        wrapper = EstimatorOnnxModel(est).eval()
        J = model.num_points
        image = torch.zeros(64, 48, 3, dtype=torch.uint8)
        points = torch.rand(J, 2) * torch.tensor([47.0, 63.0])
        with torch.no_grad():
            raw = _to_onnx_bytes(wrapper, (image, points), ESTIMATOR_INPUTS, ESTIMATOR_OUTPUTS,
                                 {"image": {0: "H", 1: "W"}}, opset)
        proto = onnx.load_from_string(raw)
    proto.producer_name = "facelight"
    proto.producer_version = __version__
    proto.doc_string = "facelight light estimator: image uint8 [H,W,3] BGR + points [J,2] -> sh [3,K] etc."
    del proto.metadata_props[:]
    for k, v in model_metadata(model).items():
        e = proto.metadata_props.add()
        e.key, e.value = k, v
    onnx.checker.check_model(proto)
    return proto.SerializeToString()


def export_shading_bytes(degree: int, opset: int = DEFAULT_OPSET) -> bytes:
    """The shading ONNX graph ``(transfer [V, K], sh [3, K]) -> rgb [V, 3]`` as bytes (example: the module
    docstring)."""
    import onnx

    K = (degree + 1) ** 2
    with torch.no_grad():
        raw = _to_onnx_bytes(ShadingOnnxModel().eval(), (torch.zeros(7, K), torch.zeros(3, K)), SHADING_INPUTS,
                             SHADING_OUTPUTS, {"transfer": {0: "V"}, "rgb": {0: "V"}}, opset)
    proto = onnx.load_from_string(raw)
    proto.producer_name = "facelight"
    proto.producer_version = __version__
    for k, v in {"sh_degree": str(degree), "facelight_version": __version__, "graph": "shading",
                 "onnx_interface": str(ONNX_INTERFACE)}.items():
        e = proto.metadata_props.add()
        e.key, e.value = k, v
    onnx.checker.check_model(proto)
    return proto.SerializeToString()
