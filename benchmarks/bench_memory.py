"""Where the runtime's memory goes: resident set (RSS) stage by stage, and the peak while serving.

    .venv/bin/python benchmarks/bench_memory.py [--objects 64] [--frames 600]

What runs, in a fresh child process so nothing else is resident: the imports the runtime needs
(numpy, scipy's LAPACK that numba's linear algebra uses, numba/llvmlite, ONNX Runtime, zenoh,
the runtime's own modules), an ``EdgeRuntime`` on the shipped default model
(``hit.paths.RUNTIME_ONNX``; file name and sha256 printed), its warm-up (the featurizer's
cached numba kernels loaded and the first calls made), then ``--frames`` frames of
``--objects`` synthetic vehicles (``reliability.soak.SyntheticTraffic``) through
``EdgeRuntime.process``. Printed: ``VmRSS`` after each stage with the increment, and the peak
(``VmHWM``) at the end, in MB (2**20 bytes). The first two frames are a row of their own: their
model calls at the real batch sizes allocate most of what serving adds, natively (neither a new
numba specialization nor Python/numpy objects: ``tracemalloc`` sees 0.2 MB of it, and ONNX
Runtime's arena and memory-pattern options do not change it). One run on this machine; no pass/fail. The
transports' own threads and queues are not in it (the soak measures the whole loop).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, sys

def status(field):
    for line in open("/proc/self/status"):
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0

objects, frames = int(sys.argv[1]), int(sys.argv[2])
rows = [("Python interpreter", status("VmRSS"))]
import numpy
rows.append(("numpy", status("VmRSS")))
import scipy.linalg
rows.append(("scipy.linalg (LAPACK for numba's np.linalg)", status("VmRSS")))
import numba
rows.append(("numba + llvmlite", status("VmRSS")))
import onnxruntime
rows.append(("onnxruntime", status("VmRSS")))
import zenoh
rows.append(("zenoh", status("VmRSS")))
import edge.loop, edge.runtime, transports.zenoh_io
rows.append(("the runtime's modules (edge, transports, featurizer)", status("VmRSS")))
from edge.config import EdgeConfig, ModelConfig
from hit.paths import RUNTIME_ONNX
rt = edge.runtime.EdgeRuntime(EdgeConfig(model=ModelConfig(kind="onnx", onnx_path=str(RUNTIME_ONNX))))
rows.append(("EdgeRuntime: the ONNX Runtime session of the default model", status("VmRSS")))
rt.warmup()
rows.append(("warm-up: numba kernels loaded from the cache, first calls", status("VmRSS")))
from reliability.soak import SyntheticTraffic
traffic = SyntheticTraffic(objects, seed=0)
for _ in range(2):
    rt.process(traffic.frame())
rows.append((f"the first 2 frames x {objects} objects (one model call per grid phase)", status("VmRSS")))
for _ in range(frames - 2):
    rt.process(traffic.frame())
rows.append((f"{frames - 2} more frames", status("VmRSS")))
print(json.dumps({"rows": rows, "peak": status("VmHWM"), "model_predictions": int(rt.stats["model predictions"])}))
"""


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--objects", type=int, default=64, help="vehicles per frame (default 64)")
    p.add_argument("--frames", type=int, default=600, help="frames through the runtime (default 600, one minute)")
    args = p.parse_args(argv)
    from hit import paths

    print(f"model {paths.RUNTIME_ONNX.name} sha256 {paths.file_sha256(paths.RUNTIME_ONNX)}")
    out = subprocess.run([sys.executable, "-c", CHILD, str(args.objects), str(args.frames)], check=True,
                         capture_output=True, text=True).stdout
    res = json.loads(out.strip().splitlines()[-1])
    prev = 0.0
    print(f"{'stage':62s} {'RSS MB':>8s} {'+MB':>7s}")
    for name, mb in res["rows"]:
        print(f"{name:62s} {mb:8.1f} {mb - prev:+7.1f}")
        prev = mb
    print(f"peak RSS (VmHWM): {res['peak']:.1f} MB; model predictions {res['model_predictions']:,}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
