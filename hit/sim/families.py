"""Randomized road-layout families: one freeway layout per (family, seed), drawn, built, recorded.

A family is a kind of freeway section (one direction); ``draw_layout_params(family, seed)``
draws one member of it with ``numpy.random.default_rng([seed, zlib.crc32(family)])`` (never
a global RNG, so a seed gives the same layout on every machine and every family has its
own stream), and ``family_layout(params)`` turns the draw into a ``hit.sim.network.Layout``.
Every value used is in ``FamilyParams`` (scene.json ``"layout_params"``).

Families (``FAMILIES``); ``n`` = mainline lanes, the "aux" lane is an extra (n+1-th,
rightmost) lane from ``aux_start_m`` to ``aux_end_m`` inside the observed section:

``weave``     an on-ramp joins as the aux lane at ``aux_start_m``; the aux lane leaves as an
              off-ramp at ``aux_end_m`` (US-101-like weaving: ramp traffic changes left,
              exiting traffic changes right). Routes through / exit / enter / ramp_to_ramp.
``merge``     an on-ramp joins as an acceleration lane at ``aux_start_m`` that ends at
              ``aux_end_m`` (its traffic must change left before the end). Routes through / enter.
``diverge``   a deceleration lane appears at ``aux_start_m`` (no lane leads into it: exiting
              vehicles change right into it) and leaves as an off-ramp at ``aux_end_m``.
              Routes through / exit.
``lanedrop``  the rightmost mainline lane ends at ``drop_at_m`` (n -> n-1, n >= 3). Route through.

Ramps run from a node ``RAMP_GAP`` m to the right of the aux lane and ``*_ramp_length_m``
up- or downstream, and meet the aux lane through a ``TAPER_LENGTH`` m part at 1.4 degrees
(so a vehicle's heading does not jump at the join). They are not recorded: ramp vehicles
appear in the tracks where they enter the aux lane, and leave where they leave it.
Exiting vehicles (weave, diverge) depart on the rightmost lane (SUMO ``departLane="best"``),
as if they had positioned themselves further upstream; everyone else on the lane with the
most free space, as in the fixed layouts.

Choices made against SUMO's lane-change model (LC2013 with our drivers): a 2 -> 1 lane drop
often locks up even at a few hundred veh/h (the vehicle at the end of the lane and a
cooperative vehicle beside it wait for each other), so lanedrop draws 3-5 lanes; exiting vehicles that depart
on any lane had to cross up to five lanes within the lead-in and the aux lane, which jammed
weave and diverge scenes at a few hundred veh/h per lane.

The draw, in this order, with ``U(a, b)`` uniform (the ``DRAW_RANGES`` constants; lengths
rounded to 0.1 m, speeds to 0.1 km/h, flows to 1 veh/h, shares and weights to 1e-4):

* mainline lanes ``n`` in {2, ..., 5} (lanedrop {3, 4, 5}); speed limit U(80, 130) km/h;
* curvature: straight with probability 1/3, else a constant-radius arc of radius
  U(600, 3000) m (the radius of the mainline centre line), left or right with
  probability 1/2 each (``hit.sim.bend``);
* observed length U(500, 800) m, after a 600 m lead-in and before a 300 m lead-out;
* geometry: weave ``aux_start`` U(0.05, 0.30) L, length U(max(250, 0.45 L), 0.95 L -
  aux_start); merge ``aux_start`` U(0.05, 0.35) L, acceleration lane U(120, min(350,
  L - 100 - aux_start)); diverge ``aux_start`` U(0.20, 0.55) L, deceleration lane
  U(100, min(300, 0.9 L - aux_start)); lanedrop ``drop_at`` U(0.30, 0.70) L; ramps
  U(150, 300) m long, ramp speed U(50, 80) km/h;
* demand: U(300, 2000) veh/h per mainline lane entering upstream (lanedrop: times
  (n-1)/n, so the flow per lane after the drop spans that range), on-ramp U(100, 1000)
  veh/h, exit share U(0.05, 0.30) of the mainline demand, ramp-to-ramp share U(0.05, 0.30)
  of the on-ramp demand (weave); with probability 0.4 a downstream bottleneck: the 300 m
  lead-out's speed limit is U(0.40, 0.75) times the limit (congestion waves then travel
  back into the section at high demand);
* trucks U(0, 0.20) of the vehicles; driver-type weights (calm, normal, aggressive)
  ~ Dirichlet(20 * (0.30, 0.50, 0.20)) (mean = ``DriverConfig``'s defaults).

Every random number is drawn whatever the branch (e.g. the radius of a straight road),
so the stream position of each value is fixed.
"""
from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass

import numpy as np

from hit.config_checks import bad, check_fields, checked
from hit.errors import ConfigError
from hit.sim.bend import Bend
from hit.sim.drivers import DriverConfig
from hit.sim.network import LANE_WIDTH, Layout, bend_layout

FAMILIES = ("weave", "merge", "diverge", "lanedrop")
TURNS = ("straight", "left", "right")

LEAD_IN = 600.0    # m of mainline before the observed section
LEAD_OUT = 300.0   # m after it (the bottleneck, when drawn)
RAMP_GAP = 25.0    # m between the aux lane's left border and a ramp's far node, laterally
EXIT_DEPART_LANE = "best"  # departLane of exiting vehicles: furthest without a change (the rightmost lane)
TAPER_LENGTH = 80.0  # m, last (on-ramp) / first (off-ramp) part of a ramp, nearly parallel to the road
TAPER_OFFSET = 2.0   # m, lateral offset of that part's far end (1.4 degrees: no heading jump at the join)

DRAW_RANGES = {
    "n_lanes": (2, 5),
    "lanedrop_n_lanes": (3, 5),
    "speed_limit_kmh": (80.0, 130.0),
    "straight_probability": 1.0 / 3.0,
    "radius_m": (600.0, 3000.0),
    "observed_length_m": (500.0, 800.0),
    "ramp_length_m": (150.0, 300.0),
    "ramp_speed_kmh": (50.0, 80.0),
    "flow_per_lane_veh_h": (300.0, 2000.0),
    "on_ramp_flow_veh_h": (100.0, 1000.0),
    "exit_share": (0.05, 0.30),
    "ramp_to_ramp_share": (0.05, 0.30),
    "bottleneck_probability": 0.4,
    "bottleneck_factor": (0.40, 0.75),
    "truck_share": (0.0, 0.20),
    "type_weights_concentration": 20.0,
}

# which optional fields a family uses (None for the others)
_USES = {
    "aux_start_m": ("weave", "merge", "diverge"),
    "aux_end_m": ("weave", "merge", "diverge"),
    "ramp_speed_kmh": ("weave", "merge", "diverge"),
    "on_ramp_length_m": ("weave", "merge"),
    "on_ramp_flow_veh_h": ("weave", "merge"),
    "off_ramp_length_m": ("weave", "diverge"),
    "exit_share": ("weave", "diverge"),
    "ramp_to_ramp_share": ("weave",),
    "drop_at_m": ("lanedrop",),
}
_FLOATS = ("speed_limit_kmh", "radius_m", "observed_length_m", "lead_in_m", "lead_out_m", *_USES,
           "flow_per_lane_veh_h", "bottleneck_speed_kmh", "truck_share")


@dataclass(frozen=True)
class FamilyParams:
    """One drawn member of a family (see the module docstring); positions are metres from the
    start of the observed section along the road, speeds km/h, flows veh/h."""

    family: str = checked("weave", choices=FAMILIES)
    seed: int = checked(1, integer=True, ge=0, lt=2**31)
    n_lanes: int = checked(3, integer=True, ge=2, le=8)             # mainline lanes upstream
    speed_limit_kmh: float = checked(100.0, gt=0, unit="km/h")
    turn: str = checked("straight", choices=TURNS)
    radius_m: float | None = checked(None, ge=100.0, optional=True, unit="m")  # mainline centre line; None = straight
    observed_length_m: float = checked(640.0, gt=0, unit="m")
    lead_in_m: float = checked(LEAD_IN, gt=0, unit="m")
    lead_out_m: float = checked(LEAD_OUT, gt=0, unit="m")
    aux_start_m: float | None = checked(100.0, gt=0, optional=True, unit="m")
    aux_end_m: float | None = checked(500.0, gt=0, optional=True, unit="m")
    drop_at_m: float | None = checked(None, gt=0, optional=True, unit="m")
    on_ramp_length_m: float | None = checked(200.0, gt=0, optional=True, unit="m")
    off_ramp_length_m: float | None = checked(200.0, gt=0, optional=True, unit="m")
    ramp_speed_kmh: float | None = checked(60.0, gt=0, optional=True, unit="km/h")
    flow_per_lane_veh_h: float = checked(1000.0, ge=0, unit="veh/h")
    on_ramp_flow_veh_h: float | None = checked(500.0, ge=0, optional=True, unit="veh/h")
    exit_share: float | None = checked(0.1, ge=0, le=1, optional=True)
    ramp_to_ramp_share: float | None = checked(0.1, ge=0, le=1, optional=True)
    bottleneck_speed_kmh: float | None = checked(None, gt=0, optional=True, unit="km/h")  # lead-out limit; None = none
    truck_share: float = checked(0.05, ge=0, le=1)
    type_weights: tuple[float, float, float] = (0.30, 0.50, 0.20)  # calm, normal, aggressive

    def __post_init__(self):
        for name in _FLOATS:
            v = getattr(self, name)
            if v is not None and not isinstance(v, bool) and isinstance(v, (int, float, np.number)):
                object.__setattr__(self, name, float(v))
        object.__setattr__(self, "type_weights", tuple(float(w) for w in self.type_weights))
        check_fields(self)
        for name, users in _USES.items():
            if (getattr(self, name) is None) == (self.family in users):
                bad(self, name, f"is used by {', '.join(users)} only: "
                                f"{'give it' if self.family in users else 'leave it None'} for {self.family}")
        if (self.radius_m is None) != (self.turn == "straight"):
            bad(self, "radius_m", "must be None for a straight road and a radius for a left or right turn")
        L = self.observed_length_m
        if self.aux_start_m is not None:
            if not 10.0 <= self.aux_start_m < self.aux_end_m - 50.0 or self.aux_end_m > L - 10.0:
                bad(self, "aux_end_m", f"the aux lane must run inside the observed section, >= 50 m long, "
                                       f">= 10 m from its ends: 10 <= aux_start_m={self.aux_start_m} "
                                       f"< aux_end_m - 50, aux_end_m <= {L - 10.0}")
        if self.on_ramp_length_m is not None and self.aux_start_m - self.on_ramp_length_m <= -self.lead_in_m:
            bad(self, "on_ramp_length_m", f"the on-ramp must start after the lead-in's start (-{self.lead_in_m} m)")
        if self.drop_at_m is not None and not 10.0 <= self.drop_at_m <= L - 10.0:
            bad(self, "drop_at_m", f"must be inside the observed section, in [10, {L - 10.0}] m")
        if self.bottleneck_speed_kmh is not None and self.bottleneck_speed_kmh >= self.speed_limit_kmh:
            bad(self, "bottleneck_speed_kmh", f"must be below the speed limit {self.speed_limit_kmh} km/h")
        self.drivers()  # validates type_weights and truck_share (DriverConfig's rules)

    @property
    def curvature(self) -> float:
        """Signed curvature of the mainline centre line, 1/m (> 0 turns left, 0 straight)."""
        if self.radius_m is None:
            return 0.0
        return (1.0 if self.turn == "left" else -1.0) / self.radius_m

    def drivers(self) -> DriverConfig:
        """The drawn driver mix as the ``DriverConfig`` of the scene."""
        return DriverConfig(type_weights=self.type_weights, truck_share=self.truck_share)

    def as_dict(self) -> dict:
        """JSON-ready record (scene.json ``layout_params``), plus the derived ``curvature_per_m``."""
        d = dataclasses.asdict(self)
        d["type_weights"] = list(self.type_weights)
        d["curvature_per_m"] = self.curvature
        return d


def family_rng(family: str, seed: int) -> np.random.Generator:
    """The Generator of one draw: ``default_rng([seed, crc32(family)])``."""
    if family not in FAMILIES:
        raise ConfigError(f"unknown layout family {family!r}; choose from {', '.join(FAMILIES)}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**31:
        raise ConfigError(f"seed must be an integer in [0, 2**31), got {seed!r}")
    return np.random.default_rng([int(seed), zlib.crc32(family.encode())])


def draw_layout_params(family: str, seed: int) -> FamilyParams:
    """Draw one member of ``family`` for ``seed`` (deterministic; see the module docstring)."""
    rng = family_rng(family, seed)
    r = DRAW_RANGES

    def u(lo: float, hi: float, digits: int = 1) -> float:
        return round(float(rng.uniform(lo, hi)), digits)

    lo_lanes = r["lanedrop_n_lanes"][0] if family == "lanedrop" else r["n_lanes"][0]
    n_lanes = int(rng.integers(lo_lanes, r["n_lanes"][1] + 1))
    speed = u(*r["speed_limit_kmh"])
    is_straight = bool(rng.random() < r["straight_probability"])
    radius = u(*r["radius_m"], digits=0)
    left = bool(rng.random() < 0.5)
    L = u(*r["observed_length_m"])
    geo: dict[str, float | None] = dict.fromkeys(_USES)
    if family == "weave":
        geo["aux_start_m"] = u(0.05 * L, 0.30 * L)
        geo["aux_end_m"] = round(geo["aux_start_m"] + u(max(250.0, 0.45 * L), 0.95 * L - geo["aux_start_m"]), 1)
    elif family == "merge":
        geo["aux_start_m"] = u(0.05 * L, 0.35 * L)
        geo["aux_end_m"] = round(geo["aux_start_m"] + u(120.0, min(350.0, L - 100.0 - geo["aux_start_m"])), 1)
    elif family == "diverge":
        geo["aux_start_m"] = u(0.20 * L, 0.55 * L)
        geo["aux_end_m"] = round(geo["aux_start_m"] + u(100.0, min(300.0, 0.9 * L - geo["aux_start_m"])), 1)
    else:
        geo["drop_at_m"] = u(0.30 * L, 0.70 * L)
    on_len, off_len = u(*r["ramp_length_m"]), u(*r["ramp_length_m"])
    ramp_speed = u(*r["ramp_speed_kmh"])
    flow = u(*r["flow_per_lane_veh_h"], digits=0)
    if family == "lanedrop":
        flow = round(flow * (n_lanes - 1) / n_lanes)
    ramp_flow = u(*r["on_ramp_flow_veh_h"], digits=0)
    exit_share, r2r = u(*r["exit_share"], digits=4), u(*r["ramp_to_ramp_share"], digits=4)
    has_bottleneck = bool(rng.random() < r["bottleneck_probability"])
    factor = float(rng.uniform(*r["bottleneck_factor"]))
    truck = u(*r["truck_share"], digits=4)
    weights = np.round(rng.dirichlet(r["type_weights_concentration"] * np.asarray(DriverConfig().type_weights)), 4)
    weights[int(np.argmax(weights))] += 1.0 - float(weights.sum())  # sum exactly 1 after rounding
    uses = {name: family in users for name, users in _USES.items()}
    if uses["ramp_speed_kmh"]:
        geo["ramp_speed_kmh"] = ramp_speed
    if uses["on_ramp_length_m"]:
        geo["on_ramp_length_m"], geo["on_ramp_flow_veh_h"] = on_len, ramp_flow
    if uses["off_ramp_length_m"]:
        geo["off_ramp_length_m"] = off_len
    if uses["exit_share"]:
        geo["exit_share"] = exit_share
    if uses["ramp_to_ramp_share"]:
        geo["ramp_to_ramp_share"] = r2r
    return FamilyParams(
        family=family, seed=int(seed), n_lanes=n_lanes, speed_limit_kmh=speed,
        turn="straight" if is_straight else ("left" if left else "right"),
        radius_m=None if is_straight else radius, observed_length_m=L, lead_in_m=LEAD_IN, lead_out_m=LEAD_OUT,
        flow_per_lane_veh_h=flow, bottleneck_speed_kmh=round(factor * speed, 1) if has_bottleneck else None,
        truck_share=truck, type_weights=tuple(round(float(w), 4) for w in weights), **geo)


def family_layout(p: FamilyParams) -> Layout:
    """The ``Layout`` of a drawn member: built straight, then bent by ``p.curvature``.

    Node ids: ``up`` (lead-in start), ``s0`` (observed start, s = 0), the family's nodes,
    ``s1`` (observed end, s = L), ``down``; ramps ``ramp_on`` / ``ramp_off``. Observed: the
    edges between ``s0`` and ``s1`` and the junctions from ``s0`` to ``s1``.
    """
    straight = _BUILDERS[p.family](p)
    bend = Bend(curvature=p.curvature, centre_offset=-p.n_lanes * LANE_WIDTH / 2,
                s_ref=(p.observed_length_m + p.lead_out_m - p.lead_in_m) / 2)
    return bend_layout(straight, bend)


def _mainline(p: FamilyParams, inner: list[tuple[str, float]], lanes: list[int], names: list[str]):
    """Nodes up, s0, ``inner``..., s1, down and the edges between them (lanes and names of the
    observed edges s0 -> ... -> s1 given; lead-in/out take the first/last count)."""
    L, v = p.observed_length_m, p.speed_limit_kmh / 3.6
    vb = p.bottleneck_speed_kmh / 3.6 if p.bottleneck_speed_kmh is not None else v
    chain = [("up", -p.lead_in_m), ("s0", 0.0)] + inner + [("s1", L), ("down", L + p.lead_out_m)]
    nodes = tuple((nid, s, 0.0) for nid, s in chain)
    counts = [lanes[0]] + lanes + [lanes[-1]]
    ids = ["main_in"] + names + ["main_out"]
    speeds = [v] * (len(ids) - 1) + [vb]
    edges = tuple((eid, chain[i][0], chain[i + 1][0], counts[i], speeds[i], "") for i, eid in enumerate(ids))
    junctions = tuple(nid for nid, _ in chain[1:-1])
    return nodes, edges, junctions


def _same_lanes(a: str, b: str, n: int, shift: int = 0) -> tuple[tuple[str, str, int, int], ...]:
    """Connections of lane i of ``a`` to lane i + shift of ``b`` (SUMO lane indices, from the right)."""
    return tuple((a, b, i, i + shift) for i in range(n))


def _ramp(p: FamilyParams, nid: str, s: float) -> tuple[str, float, float]:
    return (nid, s, -(p.n_lanes + 1) * LANE_WIDTH - RAMP_GAP)


def _ramp_shape(far: tuple[str, float, float], s_join: float, y_aux: float, on: bool) -> str:
    """Ramp polyline between its far node and the aux lane's left border at ``s_join``: a steep
    part, then ``TAPER_LENGTH`` m at a shallow angle (``TAPER_OFFSET`` m across) into the join."""
    sign = -1.0 if on else 1.0
    taper = (s_join + sign * TAPER_LENGTH, y_aux - TAPER_OFFSET)
    pts = [(far[1], far[2]), taper, (s_join, y_aux)]
    return " ".join(f"{x},{y}" for x, y in (pts if on else pts[::-1]))


def _weave(p: FamilyParams) -> Layout:
    n, a, b = p.n_lanes, p.aux_start_m, p.aux_end_m
    nodes, edges, junctions = _mainline(p, [("merge", a), ("diverge", b)], [n, n + 1, n], ["pre", "weave", "post"])
    on, off = _ramp(p, "ramp_on", a - p.on_ramp_length_m), _ramp(p, "ramp_off", b + p.off_ramp_length_m)
    y_aux, vr = -n * LANE_WIDTH, p.ramp_speed_kmh / 3.6
    edges += (("onramp", "ramp_on", "merge", 1, vr, _ramp_shape(on, a, y_aux, True)),
              ("offramp", "diverge", "ramp_off", 1, vr, _ramp_shape(off, b, y_aux, False)))
    conns = (_same_lanes("main_in", "pre", n) + _same_lanes("pre", "weave", n, 1) + (("onramp", "weave", 0, 0),)
             + tuple(("weave", "post", i + 1, i) for i in range(n)) + (("weave", "offramp", 0, 0),)
             + _same_lanes("post", "main_out", n))
    routes = {"through": ("main_in", "pre", "weave", "post", "main_out"),
              "exit": ("main_in", "pre", "weave", "offramp"),
              "enter": ("onramp", "weave", "post", "main_out"),
              "ramp_to_ramp": ("onramp", "weave", "offramp")}
    main, ramp = n * p.flow_per_lane_veh_h, p.on_ramp_flow_veh_h
    flows = {"through": (1 - p.exit_share) * main, "exit": p.exit_share * main,
             "enter": (1 - p.ramp_to_ramp_share) * ramp, "ramp_to_ramp": p.ramp_to_ramp_share * ramp}
    return Layout("weave", ("pre", "weave", "post"), junctions, (0.0, p.observed_length_m), n + 1, routes, flows,
                  nodes + (on, off), edges, conns, depart_lanes=(("exit", EXIT_DEPART_LANE),))


def _merge(p: FamilyParams) -> Layout:
    n, a, b = p.n_lanes, p.aux_start_m, p.aux_end_m
    nodes, edges, junctions = _mainline(p, [("merge", a), ("accel_end", b)], [n, n + 1, n], ["pre", "accel", "post"])
    on = _ramp(p, "ramp_on", a - p.on_ramp_length_m)
    edges += (("onramp", "ramp_on", "merge", 1, p.ramp_speed_kmh / 3.6, _ramp_shape(on, a, -n * LANE_WIDTH, True)),)
    # the acceleration lane (SUMO lane 0 of "accel") has no successor: it ends at accel_end
    conns = (_same_lanes("main_in", "pre", n) + _same_lanes("pre", "accel", n, 1) + (("onramp", "accel", 0, 0),)
             + tuple(("accel", "post", i + 1, i) for i in range(n)) + _same_lanes("post", "main_out", n))
    routes = {"through": ("main_in", "pre", "accel", "post", "main_out"),
              "enter": ("onramp", "accel", "post", "main_out")}
    flows = {"through": n * p.flow_per_lane_veh_h, "enter": p.on_ramp_flow_veh_h}
    return Layout("merge", ("pre", "accel", "post"), junctions, (0.0, p.observed_length_m), n + 1, routes, flows,
                  nodes + (on,), edges, conns)


def _diverge(p: FamilyParams) -> Layout:
    n, a, b = p.n_lanes, p.aux_start_m, p.aux_end_m
    nodes, edges, junctions = _mainline(p, [("exit_start", a), ("diverge", b)], [n, n + 1, n], ["pre", "decel", "post"])
    off = _ramp(p, "ramp_off", b + p.off_ramp_length_m)
    edges += (("offramp", "diverge", "ramp_off", 1, p.ramp_speed_kmh / 3.6,
               _ramp_shape(off, b, -n * LANE_WIDTH, False)),)
    # the deceleration lane (SUMO lane 0 of "decel") has no predecessor: vehicles change into it
    conns = (_same_lanes("main_in", "pre", n) + _same_lanes("pre", "decel", n, 1)
             + tuple(("decel", "post", i + 1, i) for i in range(n)) + (("decel", "offramp", 0, 0),)
             + _same_lanes("post", "main_out", n))
    routes = {"through": ("main_in", "pre", "decel", "post", "main_out"),
              "exit": ("main_in", "pre", "decel", "offramp")}
    main = n * p.flow_per_lane_veh_h
    flows = {"through": (1 - p.exit_share) * main, "exit": p.exit_share * main}
    return Layout("diverge", ("pre", "decel", "post"), junctions, (0.0, p.observed_length_m), n + 1, routes, flows,
                  nodes + (off,), edges, conns, depart_lanes=(("exit", EXIT_DEPART_LANE),))


def _lanedrop(p: FamilyParams) -> Layout:
    n = p.n_lanes
    nodes, edges, junctions = _mainline(p, [("drop", p.drop_at_m)], [n, n - 1], ["before", "after"])
    # lanes 1..n-1 (SUMO, from the right) continue as 0..n-2; lane 0, the rightmost, ends at the drop
    conns = (_same_lanes("main_in", "before", n) + tuple(("before", "after", i + 1, i) for i in range(n - 1))
             + _same_lanes("after", "main_out", n - 1))
    routes = {"through": ("main_in", "before", "after", "main_out")}
    return Layout("lanedrop", ("before", "after"), junctions, (0.0, p.observed_length_m), n, routes,
                  {"through": n * p.flow_per_lane_veh_h}, nodes, edges, conns)


_BUILDERS = {"weave": _weave, "merge": _merge, "diverge": _diverge, "lanedrop": _lanedrop}
