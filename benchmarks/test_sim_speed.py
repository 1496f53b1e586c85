"""`hit-edge sim --minutes 10 --seed 1` (us101): target under 60 s wall on the 2-core machine.

Run with `make bench` (or `.venv/bin/python -m pytest -q benchmarks/test_sim_speed.py --benchmark-enable`).
One round: a scene is ~10 s of SUMO plus the FCD conversion; the median is the number to compare
with the 60 s target. The same thing by hand: `time .venv/bin/hit-edge sim --minutes 10 --seed 1`.
"""
from __future__ import annotations

import pytest

from hit.sim.generate import generate_scene
from hit.sim.scenario import SceneConfig


@pytest.mark.benchmark(group="sim")
def test_sim_us101_10_minutes(benchmark, tmp_path):
    res = benchmark.pedantic(generate_scene, args=(SceneConfig(layout="us101", seed=1, minutes=10.0), tmp_path),
                             kwargs={"progress": False}, rounds=1, iterations=1)
    c = res.summary["counts"]
    assert c["tracks"] > 500 and c["lane_changes"] > 100
