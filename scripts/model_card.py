"""Ship the weights trained by scripts/train_all.sh: copy the best checkpoints into
hit/weights/, export HiT (S) to fp32 ONNX for the runtime, and write hit/weights/MODEL_CARD.md (data, seed, command, metrics, commit,
sha256 of each artifact).

    .venv/bin/python scripts/model_card.py [RUN_DIR]      (default runs/train)
"""
from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS = {"hit": "hit-s.pt", "hit-ba": "hit-s-ba.pt", "vlstm": "vlstm.pt"}


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main(run_dir: Path) -> int:
    out = ROOT / "hit" / "weights"
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, fname in ARTIFACTS.items():
        src = run_dir / name / "best.pt"
        dst = out / fname
        shutil.copyfile(src, dst)
        hist = json.loads((run_dir / name / "history.json").read_text())
        epochs = len(hist["history"])
        rows.append(f"| `{fname}` | {name} | {dst.stat().st_size / 1024:.0f} KiB | {epochs} | `{sha256(dst)}` |")
    # the runtime's model boundary: fp32 ONNX of HiT (S), parity-checked against PyTorch at export
    from quant.export_fp32 import export_fp32  # noqa: PLC0415 (torch only here)
    onnx_path = export_fp32(out / "hit-s.pt", out / "hit-s.onnx")
    rows.append(f"| `{onnx_path.name}` | hit (fp32 ONNX, opset 17, parity <= 1e-5) | "
                f"{onnx_path.stat().st_size / 1024:.0f} KiB | - | `{sha256(onnx_path)}` |")
    commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    train_min = (run_dir / "train_min.txt").read_text().strip() if (run_dir / "train_min.txt").exists() else "?"
    wall = (run_dir / "wall_time.txt").read_text().strip() if (run_dir / "wall_time.txt").exists() else "?"
    card = f"""# Model card: HiT (S), -BA and V-LSTM (first shipped weights)

Trained by `bash scripts/train_all.sh` ({wall}; 2-core CPU, shared with other work while it ran),
code at commit `{commit}` (the commit before these weights were added).

## Artifacts

| file | model | size | epochs run | sha256 |
|---|---|---|---|---|
{chr(10).join(rows)}

Each checkpoint stores its config (`HiTConfig` / `VLSTMConfig`) and the input normalisation
statistics; load with `hit.model.load_checkpoint`.

## Data

- SUMO (`hit-edge sim`): `us101` seeds 1 and 2 (10 min each), `lanedrop` seed 3 (10 min);
  windows every 1 s (`--stride 5`); splits 0/1 (train/val) by vehicle.
- NGSIM US-101 extract (`../shared/data/ngsim-us101`): windows every 0.2 s, train/val splits
  (70/10 % of vehicles, split seed 0). Its test split (20 % of vehicles) is never trained on.
- Held out: SUMO `us101` seed 101 (5 min), every window (`--split all`).

## Recipe

Adam 1e-3 -> 1e-5 (CosineAnnealingWarmRestarts), batch 128, gradient clipping 5, seed 0,
loss = Kendall-weighted bivariate NLL + MSE + maneuver CE (paper §5.1, App. F), early stop
after 3 epochs without improvement, wall-time budget per model (`TRAIN_MIN`, {train_min} min here).
The decoder only ever sees predicted maneuvers at test time.

## Metrics: US-101 extract, test split

{(run_dir / "eval-us101" / "metrics.md").read_text().strip()}

## Metrics: SUMO us101 seed 101 (never trained on)

{(run_dir / "eval-sim" / "metrics.md").read_text().strip()}

## Against the acceptance criteria of the model issue (#8)

- SUMO test seed: HiT (S) RMSE at 5 s vs constant velocity, and vs V-LSTM / -BA at 3-5 s: see
  the table above. In this run HiT (S) is well below CV but **not** below V-LSTM or -BA: the
  behavior and interaction modules do not yet pay for themselves (the behavior score carries no
  driver signal with the paper's centrality criteria, see `docs/behavior-check.md`).
- US-101 test split: HiT (S) vs CV at 2-5 s: see the table above.

## Limits

- Short training (wall-time budget on a shared 2-core machine): these are first weights for the
  runtime and quantization work, not converged ones.
- The US-101 extract holds only ~7 of the section's vehicles at a time, so most neighbours are
  missing there; interaction and behavior effects show on the SUMO scenes.
"""
    (out / "MODEL_CARD.md").write_text(card)
    print(f"wrote {out / 'MODEL_CARD.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1]) if len(sys.argv) > 1 else ROOT / "runs" / "train"))
