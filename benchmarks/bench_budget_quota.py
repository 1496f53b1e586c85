"""Does the harness's CPU quota really slow work down? (prints figures; no asserts on speed)

    .venv/bin/python benchmarks/bench_budget_quota.py

A busy loop pinned to CPU 0 runs for 1 s of wall time inside an ``edge.cpulimits.CpuQuota``
cgroup (share 0.25, period 2 ms and 10 ms), once under normal scheduling (CFS bandwidth) and
once under SCHED_FIFO (the group's real-time budget); it reports the CPU time it got
(``resource.getrusage`` of the child) as a share of the wall time. Expect <= 0.25 (less when
other jobs share the CPU under CFS). Needs root for the cgroup; says so otherwise.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys

from edge.cpulimits import CpuQuota

_BUSY = """
import json, os, resource, sys, time
cg, fifo = sys.argv[1], int(sys.argv[2])
os.sched_setaffinity(0, {0})
open(cg, "w").write(str(os.getpid()))
if fifo:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
t0 = time.perf_counter()
while time.perf_counter() - t0 < 1.0:
    pass
wall = time.perf_counter() - t0
ru = resource.getrusage(resource.RUSAGE_SELF)
print(json.dumps({"wall": wall, "cpu": ru.ru_utime + ru.ru_stime}))
"""


def main() -> int:
    for period in (2000, 10_000):
        for fifo in (False, True):
            q = CpuQuota(0.25, n_cpus=1, period_us=period, rt=fifo)
            if not q.apply():
                print(f"cgroup quota not available: {q.error}")
                return 0
            try:
                out = subprocess.run([sys.executable, "-c", _BUSY, str(q.path / "cgroup.procs"), str(int(fifo))],
                                     capture_output=True, text=True, timeout=30, env=dict(os.environ))
            finally:
                q.close()
            if out.returncode != 0:
                print(f"period {period} us fifo={fifo}: failed: {out.stderr.strip()[-200:]}")
                continue
            r = json.loads(out.stdout)
            print(f"quota 0.25 of CPU 0, period {period / 1000:g} ms, {'SCHED_FIFO (rt budget)' if fifo else 'CFS'}: "
                  f"CPU share got {r['cpu'] / r['wall']:.3f} over {r['wall']:.2f} s; files {q.files}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
