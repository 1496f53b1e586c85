"""Run one scene in SUMO: build the network, write the demand, step the simulation with a
progress bar over simulated time, and keep the FCD of the observed section.

SUMO runs as a subprocess (``sumo`` from the ``eclipse-sumo`` wheel; libsumo/traci are
not importable in this venv and per-step control is not needed): the progress bar
follows SUMO's step log on stdout, stderr goes to a file whose tail is raised in a
``SimulationError`` if SUMO fails.

SUMO options that matter for the output (see ``sumo_command``): ``--step-length 0.1``
(10 Hz), ``--seed`` = the scene seed, ``--lanechange.duration`` (lateral motion during a
lane change instead of a jump), FCD with acceleration, restricted to the observed
edges (and the internal junction lanes between them) by
``--fcd-output.filter-edges.input-file``, collisions only warned, no teleports for
waiting (``--time-to-teleport -1``) so vehicles never jump.

A family scene (``SceneConfig.family``) draws its layout and driver mix first
(``hit.sim.families``); the vehicles are then drawn exactly as for a fixed layout.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from hit.errors import SimulationError
from hit.sim.drivers import DriverConfig
from hit.sim.families import draw_layout_params, family_layout
from hit.sim.network import Layout, build_network, get_layout
from hit.sim.scenario import SceneConfig, Vehicle, draw_vehicles, write_routes

FCD_ATTRIBUTES = "id,type,x,y,angle,speed,acceleration,lane"
_STEP_RE = re.compile(rb"Step #([0-9]+(?:\.[0-9]+)?)")


@dataclass(frozen=True)
class SumoRun:
    """What one SUMO run left behind in its work directory."""

    layout: Layout
    vehicles: list[Vehicle]
    fcd_path: Path
    stats: dict[str, int]      # deterministic counters from SUMO's statistic output
    sumo_version: str
    drivers: DriverConfig = DriverConfig()  # the driver mix the vehicles were drawn with
    layout_params: dict | None = None       # a family's drawn FamilyParams.as_dict(); None for a fixed layout


def sumo_binary(name: str = "sumo") -> str:
    """Path of a SUMO binary (``sumo``, ``netconvert``).

    Looked up in order: the ``eclipse-sumo`` wheel (``sumo.SUMO_HOME/bin``, the real
    binaries), ``$SUMO_HOME/bin``, the interpreter's ``bin`` (the wheel's Python
    wrappers), then PATH. Raises ``SimulationError`` when none exists.
    """
    import sys

    candidates = []
    try:
        import sumo  # the eclipse-sumo wheel  # noqa: PLC0415

        candidates.append(Path(sumo.SUMO_HOME) / "bin" / name)
    except (ImportError, AttributeError):
        pass
    if os.environ.get("SUMO_HOME"):
        candidates.append(Path(os.environ["SUMO_HOME"]) / "bin" / name)
    candidates.append(Path(sys.executable).parent / name)
    for c in candidates:
        if c.is_file() and os.access(c, os.X_OK):
            return str(c)
    found = shutil.which(name)
    if found:
        return found
    raise SimulationError(f"SUMO binary {name!r} not found (looked in {[str(c) for c in candidates]} and PATH); "
                          "install the [sim] extra: pip install 'hit-edge[sim]'")


def sumo_version(sumo: str) -> str:
    """First line of ``sumo --version``, e.g. 'Eclipse SUMO sumo 1.28.0'."""
    try:
        out = subprocess.run([sumo, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        raise SimulationError(f"cannot run {sumo} --version: {exc}") from exc
    return out.strip().splitlines()[0] if out.strip() else "unknown"


def internal_edges(net_path: Path, junctions: tuple[str, ...]) -> list[str]:
    """Ids of the internal (junction) edges of ``junctions`` in a .net.xml."""
    out = []
    for _, el in ET.iterparse(net_path, events=("start",)):
        if el.tag == "edge" and el.get("function") == "internal":
            eid = el.get("id", "")
            if eid.startswith(":") and eid[1:].rsplit("_", 1)[0] in junctions:
                out.append(eid)
    return sorted(out)


def sumo_command(sumo: str, cfg: SceneConfig, net: Path, routes: Path, fcd: Path, edge_filter: Path,
                 stats: Path) -> list[str]:
    """The sumo command line of a scene."""
    return [
        sumo, "--net-file", str(net), "--route-files", str(routes),
        "--begin", "0", "--end", f"{cfg.end_s:.1f}", "--step-length", f"{cfg.step_length}",
        "--seed", str(cfg.seed),
        "--lanechange.duration", f"{cfg.lanechange_duration}",
        "--max-depart-delay", f"{cfg.max_depart_delay}",
        "--time-to-teleport", "-1", "--collision.action", "warn",
        "--fcd-output", str(fcd), "--fcd-output.acceleration", "true",
        "--fcd-output.attributes", FCD_ATTRIBUTES,
        "--fcd-output.filter-edges.input-file", str(edge_filter),
        "--statistic-output", str(stats),
        "--step-log.period", "100", "--duration-log.disable", "true",
        "--xml-validation", "never", "--no-warnings", "true",
    ]


def run_scene(cfg: SceneConfig, workdir: Path, progress: bool = True) -> SumoRun:
    """Build, write and simulate ``cfg`` inside ``workdir``; returns the FCD path and counters."""
    workdir.mkdir(parents=True, exist_ok=True)
    if cfg.family is not None:
        params = draw_layout_params(cfg.family, cfg.seed)
        layout, drivers, layout_params = family_layout(params), params.drivers(), params.as_dict()
    else:
        layout, drivers, layout_params = get_layout(cfg.layout, cfg.network), cfg.drivers, None
    net = build_network(layout, workdir, sumo_binary("netconvert"))
    rng = np.random.default_rng(cfg.seed)
    vehicles = draw_vehicles(layout, cfg, rng, drivers)
    routes = write_routes(layout, vehicles, workdir / "scene.rou.xml")
    edge_filter = workdir / "observed_edges.txt"
    edges = list(layout.observed_edges) + internal_edges(net, layout.observed_junctions)
    edge_filter.write_text("".join(f"edge:{e}\n" for e in edges))
    fcd, stats = workdir / "fcd.xml", workdir / "statistics.xml"
    sumo = sumo_binary("sumo")
    cmd = sumo_command(sumo, cfg, net, routes, fcd, edge_filter, stats)
    _run_with_progress(cmd, cfg.end_s, workdir / "sumo.stderr.txt", progress, f"sumo {cfg.layout} seed {cfg.seed}")
    if not fcd.is_file():
        raise SimulationError(f"sumo finished but wrote no FCD file at {fcd}")
    return SumoRun(layout, vehicles, fcd, read_statistics(stats), sumo_version(sumo), drivers, layout_params)


def _run_with_progress(cmd: list[str], end_s: float, stderr_path: Path, progress: bool, desc: str) -> None:
    with open(stderr_path, "wb") as err, tqdm(total=round(end_s), unit="sim s", desc=desc, disable=not progress,
                                              leave=False) as bar:
        try:
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err)
        except OSError as exc:
            raise SimulationError(f"sumo could not be started ({cmd[0]}): {exc}") from exc
        done = 0.0
        tail = b""
        while True:
            chunk = proc.stdout.read1(4096)  # type: ignore[union-attr]  (PIPE given)
            if not chunk:
                break
            tail = (tail + chunk)[-256:]
            steps = _STEP_RE.findall(tail)
            if steps:
                now = float(steps[-1])
                if now > done:
                    bar.update(round(now) - round(done))
                    done = now
            tail = tail[tail.rfind(b"\r") + 1:] if b"\r" in tail else tail
        rc = proc.wait()
        bar.update(round(end_s) - round(done))
    if rc != 0:
        text = stderr_path.read_text(errors="replace").strip().splitlines()
        raise SimulationError(f"sumo failed with exit code {rc}; stderr tail:\n" + "\n".join(text[-15:]) +
                              f"\ncommand: {' '.join(cmd)}")


def read_statistics(path: Path) -> dict[str, int]:
    """Deterministic counters of SUMO's ``--statistic-output`` (no timing fields)."""
    if not path.is_file():
        return {}
    root = ET.parse(path).getroot()
    out: dict[str, int] = {}
    wanted = {"vehicles": ("loaded", "inserted", "running", "waiting"), "teleports": ("total",),
              "safety": ("collisions", "emergencyStops", "emergencyBraking")}
    for tag, keys in wanted.items():
        el = root.find(tag)
        if el is None:
            continue
        for k in keys:
            if el.get(k) is not None:
                out[f"{tag}_{k}"] = int(float(el.get(k)))
    return out
