"""quant: structured pruning, ONNX export and int8 quantization."""
