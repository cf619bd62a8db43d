"""export: ONNX/TorchScript detector bundles, the detector runtime and threshold calibration."""
