"""Minimal fp32 ONNX export of a ``hit.model`` checkpoint (placeholder until issue 4's
GRU-unrolled NPU export replaces it).

``export_fp32(checkpoint, out)`` writes an ONNX file with inputs ``hit.model.INPUT_NAMES``
(``hist (B,T,N,6) float32, hist_mask (B,T,N) bool, node_mask (B,N) bool, polar (B,T,N,4),
bie (B,T,N,3), bfe (B,T,N,3), H (B,N,3)``), a dynamic batch axis B and a dynamic node axis N
(T fixed by the checkpoint's config; N may be below the config's ``n_nodes``: the model is
permutation invariant and absent nodes contribute exactly nothing, so the runtime trims a batch
to the nodes present -- as training does), and outputs ``traj (B,9,25,5)`` and
``mode_logp (B,9)``. It is traced
with a batch of ``batch`` >= 2 random windows (a batch of 1 lets the tracer fold the batch
size into reshapes) via ``torch.onnx.export(dynamo=False, opset_version=17)``, and checked
against PyTorch on fresh inputs (``parity``, max abs difference of ``traj`` and
``mode_logp``, at the config's N and at N = 7; ``ModelLoadError`` past ``tol``).

    python -m quant.export_fp32 hit/weights/hit-s.pt hit-s.onnx
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from hit.errors import ConfigError, ModelLoadError
from hit.model import INPUT_NAMES, HiT, load_checkpoint

OUTPUT_NAMES = ("traj", "mode_logp")


class _Exportable(torch.nn.Module):
    """HiT with a tuple output (traj, mode_logp) for the exporter."""

    def __init__(self, model: HiT):
        super().__init__()
        self.model = model

    def forward(self, hist, hist_mask, node_mask, polar, bie, bfe, H):
        out = self.model(hist, hist_mask, node_mask, polar, bie, bfe, H)
        return out.traj, out.mode_logp


def random_inputs(cfg, batch: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Plausible random model inputs (numpy) for tracing and parity checks."""
    T, N = cfg.hist_steps, cfg.n_nodes
    mask = rng.random((batch, T, N)) < 0.6
    mask[:, :, 0] = True
    f = np.float32
    return {"hist": (rng.normal(size=(batch, T, N, 6)) * [5, 20, 1, 10, 0.5, 0.5]).astype(f),
            "hist_mask": mask, "node_mask": mask[:, -1].copy(),
            "polar": (np.abs(rng.normal(size=(batch, T, N, 4))) * [20, 1, 10, 1]).astype(f),
            "bie": np.abs(rng.normal(size=(batch, T, N, 3))).astype(f),
            "bfe": np.abs(rng.normal(size=(batch, T, N, 3))).astype(f),
            "H": np.eye(3, dtype=f)[rng.integers(0, 3, size=(batch, N))]}


def torch_outputs(model: HiT, inputs: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """PyTorch traj (B,9,25,5) and mode_logp (B,9) as float32 numpy."""
    with torch.no_grad():
        out = model(**{k: torch.from_numpy(np.ascontiguousarray(inputs[k])) for k in INPUT_NAMES})
    return out.traj.numpy(), out.mode_logp.numpy()


def export_model(model: HiT, out, batch: int = 4, seed: int = 0, dynamic_nodes: bool = True) -> Path:
    """Export ``model`` (eval mode) to ``out``; see the module docstring."""
    if batch < 2:
        raise ConfigError(f"export batch must be >= 2 (got {batch}): batch 1 gets folded into the graph")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    x = random_inputs(model.cfg, batch, np.random.default_rng(seed))
    args = tuple(torch.from_numpy(x[k]) for k in INPUT_NAMES)
    dyn = {k: {0: "batch"} for k in (*INPUT_NAMES, *OUTPUT_NAMES)}
    if dynamic_nodes:
        for k in ("hist", "hist_mask", "polar", "bie", "bfe"):
            dyn[k][2] = "nodes"
        for k in ("node_mask", "H"):
            dyn[k][1] = "nodes"
    with torch.no_grad():
        torch.onnx.export(_Exportable(model), args, str(out), input_names=list(INPUT_NAMES),
                          output_names=list(OUTPUT_NAMES), dynamic_axes=dyn, opset_version=17,
                          dynamo=False)
    return out


def parity(model: HiT, onnx_path, batch: int = 3, seed: int = 1, n_nodes: int | None = None) -> float:
    """Max abs difference between PyTorch and ONNX Runtime on ``batch`` random windows
    (``n_nodes`` nodes each; default the config's)."""
    import onnxruntime as ort

    cfg = model.cfg if n_nodes is None else replace(model.cfg, n_nodes=n_nodes)
    x = random_inputs(cfg, batch, np.random.default_rng(seed))
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    traj, logp = sess.run(list(OUTPUT_NAMES), {k: x[k] for k in INPUT_NAMES})
    t_traj, t_logp = torch_outputs(model, x)
    return float(max(np.abs(traj - t_traj).max(), np.abs(logp - t_logp).max()))


def export_fp32(checkpoint, out, batch: int = 4, tol: float = 1e-5) -> Path:
    """Load a checkpoint, export it, check parity (``ModelLoadError`` if > ``tol``)."""
    model, _ = load_checkpoint(checkpoint)
    if not isinstance(model, HiT):
        raise ModelLoadError(f"{checkpoint}: only HiT checkpoints are exported, got {type(model).__name__}")
    path = export_model(model, out, batch)
    err = max(parity(model, path), parity(model, path, batch=5, n_nodes=7, seed=2))
    if err > tol:
        raise ModelLoadError(f"{path}: ONNX differs from PyTorch by {err:.2e} > {tol:.0e}")
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m quant.export_fp32", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", help="a hit.model checkpoint (.pt)")
    p.add_argument("out", help="the .onnx file to write")
    p.add_argument("--batch", type=int, default=4, help="trace batch size (>= 2)")
    args = p.parse_args(argv)
    path = export_fp32(args.checkpoint, args.out, args.batch)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
