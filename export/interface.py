"""The exported files' fixed tensor interface (names, order, version), torch-free so that inference reads it
without importing the exporter (:mod:`export.wrapper` documents the tensors)."""
from __future__ import annotations

__all__ = ["ONNX_INTERFACE", "DEFAULT_OPSET", "ESTIMATOR_INPUTS", "ESTIMATOR_OUTPUTS", "SHADING_INPUTS",
           "SHADING_OUTPUTS"]

ONNX_INTERFACE = 1
DEFAULT_OPSET = 17
ESTIMATOR_INPUTS = ("image", "points")
ESTIMATOR_OUTPUTS = ("sh", "direction", "intensity", "confidence", "status", "ambient", "rms")
SHADING_INPUTS = ("transfer", "sh")
SHADING_OUTPUTS = ("rgb",)
