"""A scene = layout + demand + drivers, written as the SUMO route file.

Demand: for every route of the layout, departures form a Poisson process with the
route's rate (veh/h, ``Layout.route_flows`` times ``SceneConfig.demand_scale``),
drawn with the scene's ``numpy.random.Generator`` as exponential gaps. Vehicles are
numbered ``v000000, v000001, ...`` in departure order and each gets its own vType
``t<vehicle id>`` (see ``hit.sim.drivers``). Vehicles depart on the lane with the most
free space (``departLane="free"``, unless the layout's ``depart_lanes`` names another
rule for the route) at the highest safe speed (``departSpeed="max"``);
insertion that cannot happen within ``max_depart_delay`` is skipped by SUMO and counted.

A scene has either a fixed ``layout`` (``hit.sim.network.LAYOUT_NAMES``) or a ``family``
(``hit.sim.families.FAMILIES``): then the layout, its demand and the driver mix are drawn
from ``(seed, family)`` (``hit.sim.families.draw_layout_params``), ``layout`` is set to the
family's name, and ``drivers`` / ``network`` must stay at their defaults (the draw replaces
them; ``demand_scale`` still multiplies the drawn flows).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hit.config_checks import bad, check_fields, checked
from hit.sim.drivers import Driver, DriverConfig, draw_driver, vtype_xml
from hit.sim.families import FAMILIES
from hit.sim.network import Layout, NetworkConfig

DEFAULT_LAYOUT = "us101"


@dataclass(frozen=True)
class SceneConfig:
    """Everything that defines one scene; same config -> same output bytes."""

    layout: str = DEFAULT_LAYOUT       # a fixed layout; with a family, the family's name
    seed: int = checked(1, integer=True, ge=0, lt=2**31)
    minutes: float = checked(10.0, gt=0, unit="min")   # recorded (observed) time, after the warm-up
    warmup_s: float = checked(60.0, ge=0, unit="s")    # simulated before recording starts
    step_length: float = 0.1           # s (10 Hz FCD); must be 0.1
    demand_scale: float = checked(1.0, gt=0)           # multiplies every route flow
    lanechange_duration: float = 3.0   # s, lateral motion of a lane change (0 = SUMO's instant jump)
    max_depart_delay: float = 20.0     # s a vehicle may wait for insertion before SUMO skips it
    drivers: DriverConfig = field(default_factory=DriverConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    family: str | None = checked(None, choices=FAMILIES, optional=True)  # randomized layout family

    def __post_init__(self):
        # int and float spellings of the same value must give the same scene.json bytes
        for name in ("minutes", "warmup_s", "step_length", "demand_scale", "lanechange_duration", "max_depart_delay"):
            object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "seed", int(self.seed))
        check_fields(self)
        if abs(self.step_length * 10 - 1) > 1e-12:
            bad(self, "step_length", "must be 0.1 s (10 Hz)")
        if self.family is not None:
            if self.layout not in (DEFAULT_LAYOUT, self.family):
                bad(self, "layout", f"a scene has a layout or a family, not both (family={self.family!r})")
            if self.drivers != DriverConfig():
                bad(self, "drivers", "must stay at the default with a family: the family draws the driver mix")
            if self.network != NetworkConfig():
                bad(self, "network", "must stay at the default with a family: the family draws the layout")
            object.__setattr__(self, "layout", self.family)

    @property
    def end_s(self) -> float:
        """Simulation end time, s."""
        return self.warmup_s + 60.0 * self.minutes


@dataclass(frozen=True)
class Vehicle:
    vid: str
    route: str
    depart: float  # s, a multiple of the step length
    driver: Driver


def draw_vehicles(layout: Layout, cfg: SceneConfig, rng: np.random.Generator,
                  drivers: DriverConfig | None = None) -> list[Vehicle]:
    """Departures of all routes up to ``cfg.end_s`` with their drivers, sorted by (depart, route).

    ``drivers``: the driver mix (a family's drawn one); None = ``cfg.drivers``.
    """
    drivers = cfg.drivers if drivers is None else drivers
    pending: list[tuple[float, str]] = []
    for route in sorted(layout.route_flows):
        rate = layout.route_flows[route] * cfg.demand_scale / 3600.0  # veh/s
        if rate <= 0:
            continue
        t = 0.0
        while True:
            t += float(rng.exponential(1.0 / rate))
            if t >= cfg.end_s:
                break
            pending.append((round(t, 1), route))
    pending.sort()
    return [Vehicle(f"v{i:06d}", route, depart, draw_driver(rng, drivers))
            for i, (depart, route) in enumerate(pending)]


def write_routes(layout: Layout, vehicles: list[Vehicle], path: Path) -> Path:
    """The SUMO route file: routes, one vType per vehicle, vehicles in departure order."""
    lines = ["<routes>"]
    for rid in sorted(layout.routes):
        lines.append(f'    <route id="{rid}" edges="{" ".join(layout.routes[rid])}"/>')
    depart_lane = dict(layout.depart_lanes)
    for v in vehicles:
        lines.append(vtype_xml(f"t{v.vid}", v.driver))
        lines.append(f'    <vehicle id="{v.vid}" type="t{v.vid}" route="{v.route}" depart="{v.depart:.1f}" '
                     f'departLane="{depart_lane.get(v.route, "free")}" departSpeed="max"/>')
    lines.append("</routes>")
    path.write_text("\n".join(lines) + "\n")
    return path
