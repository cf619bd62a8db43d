"""Bundle building (torch): trained mixture -> fused ONNX and TorchScript graphs, parity, bundle."""
