"""Light: spherical harmonics, radiance transfer (RTF) layer, SH shading, the estimators (numpy, compiled, torch/ONNX), temporal filtering, model files."""
