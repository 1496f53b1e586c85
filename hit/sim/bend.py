"""The bend transform: a road laid out straight, mapped onto a constant-radius arc, and back.

Every layout is built in straight road coordinates ``(s, n)``: ``s`` along the road (SUMO
x of a straight layout, metres), ``n`` lateral (SUMO y, metres; the left road border is
``n = 0`` and lanes lie at ``n < 0``, see ``hit.sim.network``). ``Bend.to_world`` maps a
point onto an arc; ``Bend.to_road`` is its exact inverse.

The arc. ``curvature`` k (1/m) is signed: k > 0 turns left (the centre of the circle is on
the driver's left, SUMO +y side), k < 0 turns right, k = 0 is straight (both maps are the
identity, bit for bit). ``centre_offset`` n_c (m, <= 0) is the lateral position of the
reference line, the centre line of the mainline lanes: that line becomes a circle of
radius ``1/|k|`` and its arc length equals ``s``. The line at lateral ``n`` has radius
``1/|k| - sign(k) (n - n_c)``. At ``s = 0`` the map is the identity, and with the angle
``theta = k s`` (radians, counter-clockwise, the road heading at ``s``)::

    X = sin(theta) (1/k - m)
    Y = n_c + 1/k - cos(theta) (1/k - m),        m = n - n_c

i.e. the point ``(0, n)`` rotated by ``theta`` about the centre ``(0, n_c + 1/k)``.

Why the reference is the mainline centre line: netconvert gives every lane of an edge the
same length, the mean of the lane shapes' lengths (the centre line of the edge), and SUMO
advances a vehicle's lane position at its ``speed`` in those units. With ``s`` = arc length
of the centre line, ``ds/dt`` of a lane-keeping vehicle equals SUMO's speed on every
mainline edge (on an edge with one lane more or less, within ``LANE_WIDTH / 2 |k|``,
0.3 % at a radius of 600 m).

Inverse. ``theta`` comes from ``atan2`` of the point relative to the centre, unwrapped
around ``theta_ref = k s_ref`` (``s_ref``, m, the middle of the road), so a road may turn
by up to +-pi from its middle. Points must lie on the road's side of the centre
(``sign(k) (n - n_c) < 1/|k|``); ``to_world`` raises ``ConfigError`` otherwise.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hit.config_checks import bad, check_fields, checked
from hit.errors import ConfigError

MAX_CURVATURE = 1.0 / 100.0  # 1/m: radius >= 100 m (the families draw 600-3000 m)


@dataclass(frozen=True)
class Bend:
    """A constant-radius bend of a straight layout (see the module docstring); default: straight."""

    curvature: float = checked(0.0, ge=-MAX_CURVATURE, le=MAX_CURVATURE, unit="1/m")  # > 0 turns left
    centre_offset: float = checked(0.0, le=0.0, unit="m")  # lateral n of the reference (arc-length) line
    s_ref: float = checked(0.0, unit="m")                  # inverse unwraps theta around k * s_ref

    def __post_init__(self):
        for name in ("curvature", "centre_offset", "s_ref"):
            object.__setattr__(self, name, float(getattr(self, name)))
        check_fields(self)
        if self.curvature != 0.0 and abs(self.s_ref * self.curvature) > np.pi:
            bad(self, "s_ref", "must lie within half a turn of s = 0 (|curvature * s_ref| <= pi)")

    @property
    def straight(self) -> bool:
        """True for curvature 0 (both maps are the identity)."""
        return self.curvature == 0.0

    @property
    def radius(self) -> float:
        """Radius of the reference line, m (inf when straight)."""
        return np.inf if self.straight else 1.0 / abs(self.curvature)

    def heading(self, s):
        """Road heading at ``s`` (array-like, m): float64 radians counter-clockwise from SUMO +x."""
        return self.curvature * np.asarray(s, dtype=np.float64)

    def to_world(self, s, n) -> tuple[np.ndarray, np.ndarray]:
        """Straight ``(s, n)`` -> SUMO ``(X, Y)`` on the arc; float64 arrays, metres (same shapes)."""
        s = np.asarray(s, dtype=np.float64)
        n = np.asarray(n, dtype=np.float64)
        if self.straight:
            return s.copy(), n.copy()
        k = self.curvature
        m = n - self.centre_offset
        if np.any(np.sign(k) * m >= 1.0 / abs(k)):
            raise ConfigError(f"bend of radius {self.radius:.1f} m: a point lies {np.max(np.sign(k) * m):.1f} m "
                              "towards the centre of the circle, at or beyond it")
        theta = k * s
        rho = 1.0 / k - m
        return np.sin(theta) * rho, self.centre_offset + 1.0 / k - np.cos(theta) * rho

    def to_road(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """SUMO ``(X, Y)`` -> straight ``(s, n)``, the exact inverse of ``to_world``; float64, metres."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        if self.straight:
            return x.copy(), y.copy()
        k = self.curvature
        sg = np.sign(k)
        dx, dy = x, y - self.centre_offset - 1.0 / k
        rho = np.hypot(dx, dy)
        theta_ref = k * self.s_ref
        theta = np.arctan2(sg * dx, -sg * dy)
        theta = theta_ref + np.remainder(theta - theta_ref + np.pi, 2.0 * np.pi) - np.pi
        return theta / k, self.centre_offset + 1.0 / k - sg * rho
