"""Road layouts for the SUMO scenes, written as plain XML and built with ``netconvert``.

Every layout is a straight road along SUMO's +x axis. Edges use SUMO's default
``spreadType="right"``: the node line (SUMO y = 0) is the *left* border of the
leftmost lane and lanes lie to its right (SUMO y < 0). So on every mainline edge
the lane counted from the left is ``floor(-y_sumo / lane_width)`` regardless of
how many lanes the edge has; ``lane_from_left`` uses that to give one lane index
over the whole section (0 = leftmost, increasing to the driver's right, the
direction of our x axis), like NGSIM's Lane_ID minus one.

Layouts (lengths in metres):

``us101``  US-101-like weaving section. 5 mainline lanes. An on-ramp joins at
           x = 0 as an auxiliary lane (the 6th, rightmost lane) that runs the
           whole observed section and ends in an off-ramp at x = 640, as the
           Ventura on-ramp / Cahuenga off-ramp auxiliary lane of NGSIM US-101.
           Ramp traffic must change left inside the section, exiting mainline
           traffic must change right into the auxiliary lane. Upstream lead-in
           600 m, downstream lead-out 300 m at a lower speed limit (17 m/s, the
           downstream bottleneck that, with the weaving, makes the section
           congested: mean speed ~15 m/s with stop-and-go waves at the defaults).
           Demand: 900 veh/h per mainline lane (10 % of it exits), 550 veh/h on
           the on-ramp (15 % of it leaves again at the off-ramp).
``lanedrop`` 3 lanes, the rightmost lane ends at x = 320 (3 -> 2); observed
           x in [0, 640]; lead-in 600 m, lead-out 300 m; 1100 veh/h per lane,
           above the capacity of two lanes, so a queue forms at the drop.

Only the lanes of the observed edges (and the internal junction lanes between them)
are recorded; ``observed_x`` is the SUMO x range kept after conversion.

The randomized layout families (``hit.sim.families``) are built the same way, in these
straight coordinates, and may then be bent onto an arc (``bend_layout``, the transform
of ``hit.sim.bend``); ``Layout.bend`` records it so the conversion can map the FCD back.
The two layouts above are always straight.
"""
from __future__ import annotations

import math
import subprocess
from dataclasses import dataclass, replace
from pathlib import Path
from xml.sax.saxutils import quoteattr

from hit.errors import ConfigError, SimulationError
from hit.sim.bend import Bend

LANE_WIDTH = 3.7  # m, 12 ft freeway lanes
# Bent edge shapes are polylines; SUMO's vehicle heading steps at every point. With points every
# 2 m (heading steps <= 0.2 degrees and chord sag <= 1 mm at a 600 m radius) and netconvert writing
# them to the micrometre, lane-keeping vehicles on a bend show no more lateral-acceleration noise than
# on a straight road (at 10 m the steps gave 1.2 m/s^2 spikes at 600 m; at 2 decimals the rounding
# of dense points gave the same as heading noise).
SHAPE_SPACING = 2.0   # m, largest gap between the points of a bent edge shape
BENT_PRECISION = 6    # decimals of netconvert's output for bent layouts (straight ones keep the default 2)


@dataclass(frozen=True)
class Layout:
    """A road layout: nodes, edges, connections, the observed section, routes and their demand."""

    name: str
    observed_edges: tuple[str, ...]      # FCD is recorded on these edges only
    observed_junctions: tuple[str, ...]  # junctions inside the section (their internal lanes are recorded)
    observed_x: tuple[float, float]      # SUMO x range of the observed section, m
    n_lanes_max: int                     # lanes across the observed section (incl. aux)
    routes: dict[str, tuple[str, ...]]   # route id -> edge ids
    route_flows: dict[str, float]        # route id -> demand, veh/h
    nodes: tuple[tuple[str, float, float], ...]          # id, x, y (m)
    edges: tuple[tuple[str, str, str, int, float, str], ...]  # id, from, to, lanes, speed m/s, shape
    connections: tuple[tuple[str, str, int, int], ...]   # from edge, to edge, from lane, to lane
    bend: Bend = Bend()                  # how nodes and shapes were bent (straight: as listed)
    depart_lanes: tuple[tuple[str, str], ...] = ()  # route id -> SUMO departLane (others: "free")


@dataclass(frozen=True)
class NetworkConfig:
    """Shape knobs of the layouts (defaults give the documented layouts)."""

    speed_limit: float = 29.0          # m/s (65 mph)
    bottleneck_speed: float = 17.0     # m/s, us101 downstream lead-out
    lead_in: float = 600.0             # m of road before the observed section
    observed_length: float = 640.0     # m, like NGSIM US-101
    lead_out: float = 300.0            # m after the observed section
    ramp_length: float = 250.0         # m, us101 on- and off-ramp
    ramp_speed: float = 22.0           # m/s
    drop_at: float = 320.0             # m into the observed section, lanedrop
    flow_per_lane: float = 900.0       # veh/h per mainline lane entering upstream
    ramp_flow: float = 550.0           # veh/h on the us101 on-ramp
    lanedrop_flow_per_lane: float = 1100.0  # veh/h per lane entering the lanedrop layout


def _us101(c: NetworkConfig) -> Layout:
    w, L = LANE_WIDTH, c.observed_length
    ramp_y = -6 * w - 25.0
    nodes = (
        ("up", -c.lead_in, 0.0), ("merge", 0.0, 0.0), ("diverge", L, 0.0), ("down", L + c.lead_out, 0.0),
        ("ramp_on", -c.ramp_length, ramp_y), ("ramp_off", L + c.ramp_length, ramp_y),
    )
    # ramp shapes end/start beside the rightmost (aux) lane so the merge is a straight lane join
    y_aux = -5 * w
    edges = (
        ("main_in", "up", "merge", 5, c.speed_limit, ""),
        ("weave", "merge", "diverge", 6, c.speed_limit, ""),
        ("main_out", "diverge", "down", 5, c.bottleneck_speed, ""),
        ("onramp", "ramp_on", "merge", 1, c.ramp_speed,
         f"{-c.ramp_length},{ramp_y} {-60.0},{y_aux} 0,{y_aux}"),
        ("offramp", "diverge", "ramp_off", 1, c.ramp_speed,
         f"{L},{y_aux} {L + 60.0},{y_aux} {L + c.ramp_length},{ramp_y}"),
    )
    conns = tuple(("main_in", "weave", i, i + 1) for i in range(5)) + (("onramp", "weave", 0, 0),) + tuple(
        ("weave", "main_out", i + 1, i) for i in range(5)) + (("weave", "offramp", 0, 0),)
    routes = {
        "through": ("main_in", "weave", "main_out"),
        "exit": ("main_in", "weave", "offramp"),
        "enter": ("onramp", "weave", "main_out"),
        "ramp_to_ramp": ("onramp", "weave", "offramp"),
    }
    main, ramp = 5 * c.flow_per_lane, c.ramp_flow
    flows = {"through": 0.9 * main, "exit": 0.1 * main, "enter": 0.85 * ramp, "ramp_to_ramp": 0.15 * ramp}
    return Layout("us101", ("weave",), (), (0.0, L), 6, routes, flows, nodes, edges, conns)


def _lanedrop(c: NetworkConfig) -> Layout:
    L = c.observed_length
    nodes = (("up", -c.lead_in, 0.0), ("s0", 0.0, 0.0), ("drop", c.drop_at, 0.0), ("s1", L, 0.0),
             ("down", L + c.lead_out, 0.0))
    edges = (
        ("main_in", "up", "s0", 3, c.speed_limit, ""),
        ("three", "s0", "drop", 3, c.speed_limit, ""),
        ("two", "drop", "s1", 2, c.speed_limit, ""),
        ("main_out", "s1", "down", 2, c.speed_limit, ""),
    )
    # lanes 1, 2 (middle, left) continue as 0, 1; lane 0 (rightmost) ends at the drop
    conns = tuple(("main_in", "three", i, i) for i in range(3)) + (
        ("three", "two", 1, 0), ("three", "two", 2, 1)) + tuple(("two", "main_out", i, i) for i in range(2))
    routes = {"through": ("main_in", "three", "two", "main_out")}
    return Layout("lanedrop", ("three", "two"), ("drop",), (0.0, L), 3, routes, {"through": 3 * c.lanedrop_flow_per_lane}, nodes, edges, conns)


_LAYOUTS = {"us101": _us101, "lanedrop": _lanedrop}
LAYOUT_NAMES = tuple(_LAYOUTS)


def get_layout(name: str, cfg: NetworkConfig = NetworkConfig()) -> Layout:
    """The layout called ``name`` (one of ``LAYOUT_NAMES``)."""
    try:
        return _LAYOUTS[name](cfg)
    except KeyError:
        raise ConfigError(f"unknown layout {name!r}; choose from {', '.join(LAYOUT_NAMES)}") from None


def edge_points(layout: Layout, edge: tuple[str, str, str, int, float, str]) -> list[tuple[float, float]]:
    """The polyline of one edge of ``layout``: its ``shape`` if given, else from-node -> to-node; (x, y) m."""
    _, fr, to, _, _, shape = edge
    if shape:
        try:
            return [(float(a), float(b)) for a, b in (p.split(",") for p in shape.split())]
        except ValueError as exc:
            raise ConfigError(f"layout {layout.name!r}: edge {edge[0]!r} has a bad shape {shape!r}") from exc
    where = {i: (x, y) for i, x, y in layout.nodes}
    return [where[fr], where[to]]


def densify(points: list[tuple[float, float]], spacing: float = SHAPE_SPACING) -> list[tuple[float, float]]:
    """Split every segment of a polyline ((x, y) m) into equal pieces no longer than ``spacing`` m."""
    out = [points[0]]
    for (x0, y0), (x1, y1) in zip(points[:-1], points[1:]):
        k = max(1, math.ceil(math.hypot(x1 - x0, y1 - y0) / spacing - 1e-9))
        out += [(x0 + (x1 - x0) * i / k, y0 + (y1 - y0) * i / k) for i in range(1, k + 1)]
    return out


def bend_layout(layout: Layout, bend: Bend, spacing: float = SHAPE_SPACING) -> Layout:
    """``layout`` (straight coordinates) mapped through ``bend``: every node, and every edge as a
    shape densified to ``spacing`` m before mapping. A straight ``bend`` returns ``layout`` as is."""
    if not layout.bend.straight:
        raise ConfigError(f"layout {layout.name!r} is bent already")
    if bend.straight:
        return layout
    nodes = []
    for nid, x, y in layout.nodes:
        bx, by = bend.to_world(x, y)
        nodes.append((nid, float(bx), float(by)))
    edges = []
    for edge in layout.edges:
        pts = densify(edge_points(layout, edge), spacing)
        bx, by = bend.to_world([p[0] for p in pts], [p[1] for p in pts])
        shape = " ".join(f"{a:.{BENT_PRECISION}f},{b:.{BENT_PRECISION}f}" for a, b in zip(bx.tolist(), by.tolist()))
        edges.append(edge[:5] + (shape,))
    return replace(layout, nodes=tuple(nodes), edges=tuple(edges), bend=bend)


def write_plain_xml(layout: Layout, directory: Path) -> tuple[Path, Path, Path]:
    """Write ``<name>.nod.xml``, ``.edg.xml``, ``.con.xml`` into ``directory``; returns the paths."""
    directory.mkdir(parents=True, exist_ok=True)
    nod = directory / f"{layout.name}.nod.xml"
    edg = directory / f"{layout.name}.edg.xml"
    con = directory / f"{layout.name}.con.xml"
    d = 2 if layout.bend.straight else BENT_PRECISION  # decimals of node coordinates
    lines = ["<nodes>"] + [
        f'    <node id="{i}" x="{x:.{d}f}" y="{y:.{d}f}" type="priority"/>' for i, x, y in layout.nodes] + ["</nodes>"]
    nod.write_text("\n".join(lines) + "\n")
    lines = ["<edges>"]
    for eid, fr, to, n, speed, shape in layout.edges:
        shape_attr = f" shape={quoteattr(shape)}" if shape else ""
        lines.append(f'    <edge id="{eid}" from="{fr}" to="{to}" numLanes="{n}" speed="{speed:.2f}" '
                     f'width="{LANE_WIDTH}"{shape_attr}/>')
    edg.write_text("\n".join(lines + ["</edges>"]) + "\n")
    lines = ["<connections>"] + [
        f'    <connection from="{a}" to="{b}" fromLane="{i}" toLane="{j}"/>' for a, b, i, j in layout.connections]
    con.write_text("\n".join(lines + ["</connections>"]) + "\n")
    return nod, edg, con


def build_network(layout: Layout, directory: Path, netconvert: str = "netconvert") -> Path:
    """Run netconvert on the plain XML of ``layout``; returns the ``.net.xml`` path.

    Raises ``SimulationError`` with netconvert's stderr tail when it fails.
    """
    nod, edg, con = write_plain_xml(layout, directory)
    net = directory / f"{layout.name}.net.xml"
    cmd = [netconvert, "--node-files", str(nod), "--edge-files", str(edg), "--connection-files", str(con),
           "--output-file", str(net), "--no-turnarounds", "true", "--offset.disable-normalization", "true",
           "--no-internal-links", "false", "--write-license", "false", "--output.street-names", "false",
           "--junctions.corner-detail", "0", "--xml-validation", "never", "--no-warnings", "true"]
    if not layout.bend.straight:
        # lane shapes of a bend with mm-exact points: at the default 2 decimals the rounding of
        # densely spaced points turns into heading noise (and lateral acceleration spikes)
        cmd += ["--precision", str(BENT_PRECISION)]
    _run_checked(cmd, "netconvert")
    return net


def _run_checked(cmd: list[str], what: str) -> subprocess.CompletedProcess:
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True)
    except OSError as exc:
        raise SimulationError(f"{what} could not be started ({cmd[0]}): {exc}") from exc
    if proc.returncode != 0:
        tail = "\n".join((proc.stderr or proc.stdout).strip().splitlines()[-15:])
        raise SimulationError(f"{what} failed with exit code {proc.returncode}:\n{tail}")
    return proc


def lane_from_left(x_lateral, lane_width: float = LANE_WIDTH):
    """Section-wide lane index from our lateral x (m, = -SUMO y; 0 at the left road border).

    ``x_lateral``: array-like float64 metres. Returns int16 array: 0 = leftmost lane,
    increasing to the right.
    """
    import numpy as np

    return np.floor(np.asarray(x_lateral, dtype=np.float64) / lane_width).astype(np.int16)
