"""``hit-edge``: one entry point, one thin subcommand per job.

Each subcommand lives in its own module, which exposes

* ``add_arguments(parser: argparse.ArgumentParser) -> None``
* ``run(args: argparse.Namespace) -> int`` (the exit code)

Modules are imported only when their subcommand is chosen, so ``hit-edge run``
never imports torch and a missing optional extra fails only for the command
that needs it, with one line naming the extra to install (``EXTRA_OF``).
"""
from __future__ import annotations

import argparse
import importlib
import sys

from hit import paths
from hit.errors import HitEdgeError

#: top-level module of an optional dependency -> the extra of ``pyproject.toml`` that installs it
EXTRA_OF: dict[str, str] = {
    "torch": "train", "onnx": "train", "onnxscript": "train", "onnx_ir": "train",
    "sumo": "sim", "sumolib": "sim", "traci": "sim",
    "matplotlib": "plots",
    "cryptography": "security",
    "networkx": "test", "hypothesis": "test", "atheris": "test", "pytest": "test",
    "rosbags": "ros2", "mcap": "ros2", "foxglove": "ros2",
}

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("hit.sim.cli", "generate SUMO highway scenes (fixed or randomized layouts) with labelled drivers"),
    "data": ("hit.data.cli", "inspect datasets: `hit-edge data stats PATH...`"),
    "demo": ("edge.demo.cli", "the main job: US-101 replay -> runtime -> subscriber over loopback Zenoh, summary + PNG"),
    "demo-offline": ("hit.demo", "offline: SUMO scene + US-101 windows, CV/CA vs the shipped HiT (S) RMSE table"),
    "train": ("hit.train", "train HiT (S), its -BA ablation or V-LSTM on windows files, or fine-tune a checkpoint (--init)"),
    "eval": ("hit.eval", "RMSE 1-5 s, ADE/FDE, minADE/minFDE and miss rate over 3 and 9 modes, NLL, mode calibration (ECE, Brier) of checkpoints and CV/CA"),
    "calibrate": ("calibration.featurizer_calib", "fit featurizer constants: `hit-edge calibrate featurizer --data W.npz --out calib-vN.json`"),
    "behavior": ("calibration.behavior_check", "does the aggressiveness score mean anything? AUC / Spearman vs SUMO driver labels"),
    "run": ("edge.cli", "the streaming runtime: `hit-edge run --source zenoh|can|replay:PATH --sink zenoh|stdout|file:PATH`"),
    "supervise": ("edge.supervise", "restart a crashed runtime with bounded exponential backoff: `hit-edge supervise [--max-restarts N] -- run ...`"),
    "bag": ("transports.ros2.bag_cli", "rosbag2 bags of Autoware objects: `hit-edge bag convert RECORDING OUT_BAG` (TrackedObjects), `hit-edge bag info BAG`"),
    "certs": ("transports.certs", "a private CA + router and client certificates for TLS / mTLS Zenoh links: `hit-edge certs --out DIR --client perception --client hit-edge`"),
    "budget": ("edge.budget.cli", "CPU budget harness: the runtime under 2-core NPU-class limits, deadline verdict + report"),
    "soak": ("reliability.soak", "accelerated soak through the full loop: `hit-edge soak --frames 36000 --objects 64`; no crash, every frame answered, RSS growth"),
    "faults": ("reliability.faults", "inject faults for real (router restart, CAN pty loss, broken model file, failing model calls, runtime crash under the supervisor, clock steps, stalled subscriber, disk full); writes docs/reliability/faults.json"),
    "reliability-table": ("reliability.table", "regenerate docs/reliability.md from the fuzz / fault / soak JSON results in docs/reliability/"),
    "fuzz": ("reliability.fuzz", "fuzz the wire and ARS408 CAN decoders: `hit-edge fuzz --decoder wire-binary|wire-json|ars408 --inputs 100000`"),
    "prune": ("quant.prune", "structured pruning of GRU units and attention heads + short fine-tune: `hit-edge prune CKPT --ratio 0.25 --out P.pt`"),
    "profile": ("calibration.profile", "accuracy/latency trade-off of fp32, int8 (static x calibration, dynamic) and pruned variants -> docs/quant-profile.md"),
}


def _top_parser() -> argparse.ArgumentParser:
    lines = [f"  {name:<10} {help_}" for name, (_, help_) in COMMANDS.items()]
    return argparse.ArgumentParser(
        prog="hit-edge",
        description="hit-edge: quantized edge runtime for HiT (S) trajectory prediction.",
        epilog="commands:\n" + "\n".join(lines) + "\n\n`hit-edge COMMAND --help` explains each.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        usage="hit-edge COMMAND [options]",
    )


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    top = _top_parser()
    if not argv or argv[0] in ("-h", "--help"):
        top.print_help()
        return 0 if argv else 2
    name = argv[0]
    if name not in COMMANDS:
        top.error(f"unknown command {name!r}; choose from {', '.join(COMMANDS)}")
    paths.use_user_numba_cache()
    module_name, help_ = COMMANDS[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        return _missing_extra(name, exc)
    parser = argparse.ArgumentParser(
        prog=f"hit-edge {name}", description=(module.__doc__ or help_).strip(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except HitEdgeError as exc:
        print(f"hit-edge {name}: error: {exc}", file=sys.stderr)
        return 1
    except ModuleNotFoundError as exc:
        return _missing_extra(name, exc)


def _missing_extra(command: str, exc: ModuleNotFoundError) -> int:
    """One line naming the extra that installs the missing module (exit code 1); a module no
    extra provides is a real bug and is raised."""
    top = (exc.name or "").split(".")[0]
    extra = EXTRA_OF.get(top)
    if extra is None:
        raise exc
    print(f"hit-edge {command}: needs {top!r}, from the [{extra}] extra: "
          f"pip install 'hit-edge[{extra}]'", file=sys.stderr)
    return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
