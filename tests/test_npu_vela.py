"""quant.npu_vela on stored Vela 5.2.0 output (excerpts of its log and CSVs for this model), and
quant.npu_compile's output matching (no tensorflow needed)."""
from __future__ import annotations

import numpy as np
import pytest

from quant.npu_compile import match_outputs
from quant.npu_vela import parse_fallbacks, parse_network_summary, parse_per_layer_csv, parse_summary_csv, vela_report

# Vela 5.2.0, ethos-u65-256, a version of the graph that still divided (its DIV stayed float, on the CPU)
LOG = """
Warning (supported operators) operator: GATHER, ofm: 'model_69/tf.compat.v1.gather_13/GatherV2;'
Reason: Unsupported opType

Warning (supported operators) operator: QUANTIZE, ofm: 'tfl.quantize'
Reason: Operation has tensor with unsupported DataType Float32 (model_69/tf.math.divide/truediv)
Feature-map dataTypes must be one of {"INT16", "INT32", "INT64", "INT8", "UINT8"}

Warning (supported operators) operator: DIV, ofm: 'model_69/tf.math.divide/truediv'
Reason: Unsupported opType

################################################################################
Performance for NPU Grap build/npu/vela-ethos-u65-256/hit-npu-b32-int8
Original Operator    NNG Operator         Target Staging Usage
-------------------- -------------------- ------ -------------

Network summary for hit-npu-b32-int8
Accelerator configuration               Ethos_U65_256
System configuration               Ethos_U65_High_End
Memory mode                      Dedicated_Sram_384KB
Accelerator clock                                1000 MHz
Design peak SRAM bandwidth                      14.90 GB/s
Design peak DRAM bandwidth                       3.49 GB/s

Total SRAM used                                384.00 KiB
Total DRAM used                                804.89 KiB

CPU operators = 20 (5.7%)
   CPU: Passthrough = model_69/tf.compat.v1.gather/GatherV2; (outputs [1, 96, 1, 48])
NPU operators = 331 (94.3%)
   NPU: FullyConnected = StatefulPartitionedCall:1 (outputs [1, 32, 1, 3])

Average SRAM bandwidth                           0.75 GB/s
Neural network macs                          35487072 MACs/batch
"""

SUMMARY_CSV = (
    "experiment,network,accelerator_configuration,system_config,memory_mode,core_clock,arena_cache_size,"
    "inferences_per_second,batch_size,inference_time,sram_memory_used,dram_memory_used,nn_macs,cycles_npu,cycles_total\n"
    "default,hit-npu-b32-int8,Ethos_U65_256,Ethos_U65_High_End,Dedicated_Sram_384KB,1000000000.0,384.0,"
    "84.26530763578512,1,0.01186728,384.0,804.890625,35487072,6504789,11867280\n")

PER_LAYER_CSV = (
    "Original Operator,NNG Operator,Target,Staging Usage,Peak% (Staging),Op Cycles,Network% (cycles),NPU,SRAM AC,"
    "DRAM AC,OnFlash AC,OffFlash AC,MAC Count,Network% (MAC),Util% (MAC),Name\n"
    "FullyConnected,FullyConnected,NPU,1344,0.34,136482,1.15,39378,616,136482,0,0,358400,1.01,1.03,model_69/tf.linalg.matmul_1/MatMul\n"
    "GatherV2,Passthrough,CPU,0,0.00,0,0.00,0,0,0,0,0,0,0.00,100.00,model_69/tf.compat.v1.gather/GatherV2;\n"
    "BatchMatMul,MatMul,NPU,42336,10.77,71975,0.61,71975,5400,20480,0,0,38400,0.11,0.21,model_69/tf.linalg.matmul_35/MatMul\n"
    "Div,Passthrough,CPU,0,0.00,0,0.00,0,0,0,0,0,0,0.00,100.00,model_69/tf.math.divide/truediv\n"
    "GatherV2,Passthrough,CPU,0,0.00,0,0.00,0,0,0,0,0,0,0.00,100.00,model_69/tf.compat.v1.gather_2/GatherV2;\n")


def test_fallbacks_keep_vela_reasons():
    fb = parse_fallbacks(LOG)
    assert [f.op for f in fb] == ["GATHER", "QUANTIZE", "DIV"]
    assert fb[0].ofm == "model_69/tf.compat.v1.gather_13/GatherV2;" and fb[0].reason == "Unsupported opType"
    assert fb[1].reason.startswith("Operation has tensor with unsupported DataType Float32")
    assert "Feature-map dataTypes must be one of" in fb[1].reason  # the continuation line is kept


def test_network_summary_numbers():
    s = parse_network_summary(LOG)
    assert s["accelerator"] == "Ethos_U65_256" and s["memory_mode"] == "Dedicated_Sram_384KB"
    assert s["clock_mhz"] == 1000.0
    assert s["sram_kib"] == pytest.approx(384.0) and s["dram_kib"] == pytest.approx(804.89)
    assert (s["cpu_operators"], s["cpu_operators_pct"]) == (20, 5.7)
    assert (s["npu_operators"], s["npu_operators_pct"]) == (331, 94.3)
    assert s["macs"] == 35487072
    assert parse_network_summary("Vela crashed before any summary") == {}


def test_summary_and_per_layer_csv(tmp_path):
    (tmp_path / "net_summary_Ethos_U65_High_End.csv").write_text(SUMMARY_CSV)
    (tmp_path / "net_per-layer.csv").write_text(PER_LAYER_CSV)
    (tmp_path / "vela.log").write_text(LOG)
    c = parse_summary_csv(tmp_path / "net_summary_Ethos_U65_High_End.csv")
    assert c["inference_ms"] == pytest.approx(11.86728) and c["cycles_total"] == 11867280
    assert c["dram_kib"] == pytest.approx(804.890625)
    p = parse_per_layer_csv(tmp_path / "net_per-layer.csv")
    assert (p["npu_ops"], p["cpu_ops"]) == (2, 3)
    assert (p["npu_macs"], p["cpu_macs"]) == (358400 + 38400, 0)
    assert p["cpu_by_type"] == {"GatherV2": 2, "Div": 1}
    rep = vela_report(tmp_path)
    assert rep["ok"] and rep["summary"]["cpu_operators"] == 20 and len(rep["fallbacks"]) == 3


def test_failed_compile_is_reported_verbatim(tmp_path):
    err = ("Warning (supported operators) operator: NOT_EQUAL, ofm: 'x'\nReason: Unsupported opType\n\n"
           "Error: Non-passthrough operation (NotEqual) could not run on NPU\n")
    (tmp_path / "vela.log").write_text(err)
    rep = vela_report(tmp_path)
    assert not rep["ok"]
    assert rep["error"].splitlines()[-1] == "Error: Non-passthrough operation (NotEqual) could not run on NPU"
    assert rep["fallbacks"][0].op == "NOT_EQUAL"


def test_outputs_are_matched_by_value_not_by_position():
    rng = np.random.default_rng(0)
    ref = {"lat_logits": rng.normal(size=(4, 3)), "lon_logits": rng.normal(size=(4, 3)),
           "raw_sr": rng.normal(size=(4, 9, 25, 3))}
    tfl = {"output_0": ref["lon_logits"] + 0.01, "output_1": ref["raw_sr"] - 0.02, "output_2": ref["lat_logits"]}
    assert match_outputs(tfl, ref) == {"lat_logits": "output_2", "lon_logits": "output_0", "raw_sr": "output_1"}
    with pytest.raises(RuntimeError):
        match_outputs({"output_0": ref["lat_logits"]}, ref)
