"""Compatibility shim: the fp32 export now lives in ``quant.export``.

``export_fp32(checkpoint, out)`` keeps its old meaning, the *legacy* graph with ONNX ``GRU``
ops (what ``hit/weights/hit-s.onnx`` is); pass ``unroll=True`` for the NPU-friendly graph
(every GRU unrolled into MatMul/Gemm + Sigmoid/Tanh/Mul/Add, see ``quant.export``).
``random_inputs``, ``torch_outputs``, ``parity`` and ``export_model`` are re-exported.

    python -m quant.export_fp32 hit/weights/hit-s.pt hit-s.onnx      (= python -m quant.export ... --keep-gru)
"""
from __future__ import annotations

import sys
from pathlib import Path

from quant.export import (OUTPUT_NAMES, export_checkpoint, export_model, parity,  # noqa: F401 (re-exports)
                          parity_errors, random_inputs, torch_outputs)


def export_fp32(checkpoint, out, batch: int = 4, tol: float = 1e-5, unroll: bool = False) -> Path:
    """Load a checkpoint, export it (GRU ops unless ``unroll``), check parity (``ModelLoadError`` past ``tol``)."""
    return export_checkpoint(checkpoint, out, batch, tol, unroll=unroll)


def main(argv: list[str] | None = None) -> int:
    from quant.export import main as export_main

    argv = list(sys.argv[1:] if argv is None else argv)
    return export_main(argv if "--keep-gru" in argv or "-h" in argv or "--help" in argv else [*argv, "--keep-gru"])


if __name__ == "__main__":
    sys.exit(main())
