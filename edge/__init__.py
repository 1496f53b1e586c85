"""edge: the streaming runtime (track buffers, loop, ONNX Runtime predictor, diagnostics, budget harness). No torch."""
