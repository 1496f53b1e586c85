"""calibration: featurizer constants, int8 calibration and accuracy/latency trade-off profiles."""
