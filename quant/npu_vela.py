"""Parse what Vela (ethos-u-vela) prints and writes: operator placement, fallback reasons, memory, time.

* ``parse_fallbacks(log)``: Vela's "Warning (supported operators)" blocks -> ``Fallback`` (TFLite
  operator type, its output tensor, Vela's reason text): the TFLite operators left on the CPU.
* ``parse_network_summary(log)``: the "Network summary" block -> accelerator / system config /
  memory mode, clock [MHz], SRAM and DRAM used [KiB], CPU operator count and share [%] as Vela
  states them, MACs per call.
* ``parse_summary_csv(path)``: Vela's ``<net>_summary_<system>.csv`` -> inference time [ms] per
  call, NPU / total cycles, SRAM / DRAM used [KiB].
* ``parse_per_layer_csv(path)``: ``<net>_per-layer.csv`` -> ``placement``: operators (Vela's
  lowered operators, one row each) and MACs on the NPU and on the CPU.
* ``vela_report(dir)``: all of the above for one Vela output folder (``quant.npu_compile.run_vela``):
  ``vela.log`` + the two CSVs; a failed compile gives ``{"ok": False, "error": <the log's last lines>}``.
"""
from __future__ import annotations

import csv
import re
from dataclasses import dataclass
from pathlib import Path

_WARN = re.compile(r"^Warning \(supported operators\) operator: (?P<op>\S+), ofm: '(?P<ofm>[^']*)'\s*$")


@dataclass(frozen=True)
class Fallback:
    """One TFLite operator Vela placed on the CPU: ``op`` type (e.g. "DIV"), ``ofm`` its output tensor,
    ``reason`` Vela's text (the "Reason:" line and any lines under it, joined by "; ")."""

    op: str
    ofm: str
    reason: str


def parse_fallbacks(log: str) -> list[Fallback]:
    """Every "Warning (supported operators)" block of a Vela log, in order."""
    lines = log.splitlines()
    out = []
    i = 0
    while i < len(lines):
        m = _WARN.match(lines[i].strip())
        if not m:
            i += 1
            continue
        reason = []
        i += 1
        while i < len(lines) and lines[i].strip() and not _WARN.match(lines[i].strip()):
            reason.append(lines[i].strip().removeprefix("Reason: "))
            i += 1
        out.append(Fallback(m["op"], m["ofm"], "; ".join(reason)))
    return out


_SUMMARY_KEYS = {
    "Accelerator configuration": ("accelerator", str),
    "System configuration": ("system_config", str),
    "Memory mode": ("memory_mode", str),
}


def _number(text: str) -> float:
    return float(text.replace(",", ""))


def parse_network_summary(log: str) -> dict:
    """The "Network summary" block of a Vela log (see the module docstring); {} if there is none."""
    start = log.find("Network summary for")
    if start < 0:
        return {}
    block = log[start:]
    out: dict = {"network": block.splitlines()[0].removeprefix("Network summary for").strip()}
    for line in block.splitlines()[1:]:
        s = line.strip()
        for key, (name, _) in _SUMMARY_KEYS.items():
            if s.startswith(key):
                out[name] = s[len(key):].strip()
        if m := re.match(r"Accelerator clock\s+([\d.]+)\s*MHz", s):
            out["clock_mhz"] = _number(m[1])
        elif m := re.match(r"Total SRAM used\s+([\d.,]+)\s*KiB", s):
            out["sram_kib"] = _number(m[1])
        elif m := re.match(r"Total DRAM used\s+([\d.,]+)\s*KiB", s):
            out["dram_kib"] = _number(m[1])
        elif m := re.match(r"CPU operators = (\d+) \(([\d.]+)%\)", s):
            out["cpu_operators"], out["cpu_operators_pct"] = int(m[1]), float(m[2])
        elif m := re.match(r"NPU operators = (\d+) \(([\d.]+)%\)", s):
            out["npu_operators"], out["npu_operators_pct"] = int(m[1]), float(m[2])
        elif m := re.match(r"Neural network macs\s+([\d,]+)\s*MACs/batch", s):
            out["macs"] = int(_number(m[1]))
    return out


def parse_summary_csv(path) -> dict:
    """Vela's summary CSV (one row) -> {"inference_ms", "inferences_per_s", "cycles_npu", "cycles_total",
    "sram_kib", "dram_kib", "nn_macs", "core_clock_hz"}."""
    with open(path, newline="") as f:
        row = next(csv.DictReader(f))
    return {"inference_ms": float(row["inference_time"]) * 1e3, "inferences_per_s": float(row["inferences_per_second"]),
            "cycles_npu": int(float(row["cycles_npu"])), "cycles_total": int(float(row["cycles_total"])),
            "sram_kib": float(row["sram_memory_used"]), "dram_kib": float(row["dram_memory_used"]),
            "nn_macs": int(float(row["nn_macs"])), "core_clock_hz": float(row["core_clock"])}


def parse_per_layer_csv(path) -> dict:
    """Vela's per-layer CSV -> {"npu_ops", "cpu_ops", "npu_macs", "cpu_macs", "cpu_by_type": {original op: count}}.

    One row per lowered (NNG) operator; ``Target`` is NPU or CPU, ``MAC Count`` its MACs (Vela
    reports 0 for CPU rows: it does not estimate them)."""
    out = {"npu_ops": 0, "cpu_ops": 0, "npu_macs": 0, "cpu_macs": 0, "cpu_by_type": {}}
    with open(path, newline="") as f:
        for row in csv.DictReader(f):
            tgt = row["Target"].strip().lower()
            if tgt not in ("npu", "cpu"):
                continue
            out[f"{tgt}_ops"] += 1
            out[f"{tgt}_macs"] += int(float(row["MAC Count"] or 0))
            if tgt == "cpu":
                t = row["Original Operator"].strip()
                out["cpu_by_type"][t] = out["cpu_by_type"].get(t, 0) + 1
    return out


def vela_report(folder) -> dict:
    """Everything about one Vela run in ``folder`` (``vela.log``, ``*_summary_*.csv``, ``*_per-layer.csv``)."""
    folder = Path(folder)
    log = (folder / "vela.log").read_text() if (folder / "vela.log").exists() else ""
    summaries = sorted(folder.glob("*_summary_*.csv"))
    layers = sorted(folder.glob("*_per-layer.csv"))
    if not summaries:
        tail = [ln for ln in log.strip().splitlines() if ln.strip()][-12:]
        return {"ok": False, "error": "\n".join(tail), "fallbacks": parse_fallbacks(log)}
    rep = {"ok": True, "summary": parse_network_summary(log), "csv": parse_summary_csv(summaries[0]),
           "fallbacks": parse_fallbacks(log)}
    if layers:
        rep["placement"] = parse_per_layer_csv(layers[0])
    return rep
