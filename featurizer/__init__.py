"""featurizer: numba fixed-budget behavior-aware features (paper §4.2, App. D). numpy in, numpy out; no torch."""
