"""Windows for the NPU path: the int8 representative dataset (TRAIN split) and the validation feeds.

* ``pick_windows(split, allowed, k, seed)``: a seeded subset of the windows whose split label is
  in ``allowed``; TEST (``hit.data.split.TEST``) is never allowed (``ConfigError``), so the
  representative dataset and the accuracy check can only see train / validation windows.
* ``load_split_inputs(path, allowed, k, ...)``: those windows of one windows file
  (``hit-edge data windows``), featurized with the runtime's featurizer (``hit.train.featurize``),
  as model inputs (``hit.inputs.INPUT_NAMES``) plus the ground truth ``fut (W,F,2)`` metres.
* ``build(out_dir, ...)`` writes, for a static NPU graph of ``NpuShape``:
  ``calib.npz`` (the representative dataset: ``REPRESENTATIVE_SPLIT`` windows of the SUMO training
  scenes and of the US-101 extract, packed into calls by ``quant.npu_feed.pack_windows``, as NPU
  feeds) and ``val-us101.npz`` / ``val-sim.npz`` (every VAL window of the US-101 validation
  period and of the SUMO validation scenes, as feeds, with ``fut`` and the window of each slot).

    python -m quant.npu_data build/npu --checkpoint hit/weights/hit-s-scene-strided-p25.pt
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from hit.data.split import SPLIT_NAMES, TEST, TRAIN, VAL
from hit.errors import ConfigError
from quant.npu_feed import NpuConstants, pack_windows, stack_feeds

#: the split the int8 representative dataset is drawn from (as ``quant.calib_data``)
REPRESENTATIVE_SPLIT = TRAIN
#: the split the integer TFLite is scored on (as ``calibration.profile``)
ACCURACY_SPLIT = VAL
RUNS = Path("runs/train")
CALIB_FILES = (RUNS / "w-sim-train.npz", RUNS / "w-us101.npz")
VAL_FILES = {"us101": RUNS / "w-us101.npz", "sim": RUNS / "w-sim-val.npz"}


def pick_windows(split: np.ndarray, allowed: tuple[int, ...], k: int = 0, seed: int = 0) -> np.ndarray:
    """Sorted indices (int64) of windows whose ``split`` label (W,) int is in ``allowed``; a seeded
    subset of ``k`` of them if 0 < k < their number. ``ConfigError`` if TEST is allowed or none match."""
    allowed = tuple(int(a) for a in allowed)
    if TEST in allowed:
        raise ConfigError("the NPU path never reads the test split (only scripts/model_card.py does)")
    if not allowed or any(a not in (TRAIN, VAL) for a in allowed):
        raise ConfigError(f"allowed splits must be among train ({TRAIN}) and val ({VAL}), got {allowed}")
    idx = np.flatnonzero(np.isin(np.asarray(split), allowed))
    if idx.size == 0:
        raise ConfigError(f"no windows of split(s) {[SPLIT_NAMES[a] for a in allowed]}")
    if 0 < k < idx.size:
        idx = np.sort(np.random.default_rng(seed).choice(idx, k, replace=False))
    return idx.astype(np.int64)


def load_split_inputs(path, allowed: tuple[int, ...], k: int = 0, seed: int = 0, criteria: str = "centrality",
                      threads: int = 2) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """(model inputs ``INPUT_NAMES`` -> (W, ...), fut (W,F,2) float32 metres) of ``pick_windows`` of the file."""
    from hit.data.windows import load_windows
    from hit.inputs import model_inputs_np
    from hit.train import featurize

    w = load_windows(path)
    idx = pick_windows(w.split, allowed, k, seed)
    hist, mask = w.hist[idx], w.hist_mask[idx]
    feats = featurize(hist, mask, threads, progress=False, criteria=criteria)
    return model_inputs_np({"hist": hist, "hist_mask": mask}, feats), np.asarray(w.fut[idx], np.float32)


def _save(path: Path, inputs: dict, consts: NpuConstants, batch: int, agents: int, fut=None) -> dict:
    calls = pack_windows(inputs, batch, agents)
    arrays = stack_feeds(calls, consts)
    if fut is not None:
        arrays["fut"] = fut
    np.savez(path, **arrays)
    return {"file": path.name, "windows": int(len(inputs["hist"])), "calls": len(calls)}


def build(out_dir, checkpoint, batch: int = 32, agents: int = 96, calib_per_file: int = 512,
          seed: int = 0, threads: int = 2) -> dict:
    """Write ``calib.npz``, ``val-us101.npz``, ``val-sim.npz`` into ``out_dir`` (see the module
    docstring); the constants come from ``<out_dir>/hit-npu-b{batch}.json`` (``quant.npu_graph``).
    Returns what was written (windows and calls per file)."""
    from hit.checkpoint import load_checkpoint
    from hit.train import checkpoint_criteria

    out = Path(out_dir)
    consts = NpuConstants.load(out / f"hit-npu-b{batch}.json")
    _, payload = load_checkpoint(checkpoint)
    crit = checkpoint_criteria(payload)
    for p in (*CALIB_FILES, *VAL_FILES.values()):
        if not Path(p).is_file():
            raise ConfigError(f"windows file {p} not found; build it with `PREP_ONLY=1 bash scripts/train_all.sh runs/train`")
    parts = [load_split_inputs(p, (REPRESENTATIVE_SPLIT,), calib_per_file, seed + i, crit, threads)[0]
             for i, p in enumerate(CALIB_FILES)]
    calib = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    order = np.random.default_rng(seed).permutation(len(calib["hist"]))  # mix SUMO and US-101 within calls
    calib = {k: v[order] for k, v in calib.items()}
    report = {"calib": _save(out / "calib.npz", calib, consts, batch, agents)}
    for name, p in VAL_FILES.items():
        inputs, fut = load_split_inputs(p, (ACCURACY_SPLIT,), 0, 0, crit, threads)
        report[name] = _save(out / f"val-{name}.npz", inputs, consts, batch, agents, fut)
    return report


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m quant.npu_data", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out_dir", help="folder of the NPU graph (hit-npu-b32.json) and of the .npz files written")
    p.add_argument("--checkpoint", default="hit/weights/hit-s-scene-strided-p25.pt",
                   help="the checkpoint the graph came from (its featurizer criteria; default %(default)s)")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--agents", type=int, default=96)
    p.add_argument("--calib-per-file", type=int, default=512,
                   help="train-split windows per calibration file (default %(default)s)")
    args = p.parse_args(argv)
    print(build(args.out_dir, args.checkpoint, args.batch, args.agents, args.calib_per_file))
    return 0


if __name__ == "__main__":
    sys.exit(main())
