"""Velocity, acceleration and heading for sources that give only part of them.

All functions take rows sorted by (track, t) and a boolean ``seg_start`` (R,) that is
True where a contiguous run starts (a new track or a time gap; see
``_common.segment_starts``). Nothing is differentiated or smoothed across a run
boundary. Units: metres, seconds.

The scheme, used by the NGSIM and SUMO loaders (sources with a scalar speed and a
scalar acceleration along the path):

* direction of travel ``u`` (unit vector): the chord ``p[i+k] - p[i-k]`` over
  +-``k`` samples (clipped to the run). This is the light smoothing: NGSIM's lateral
  position jitter makes a +-1 sample difference noisy, a chord over +-3 samples
  (0.6 s at 10 Hz) is stable and still follows a lane change (3-6 s long). Where the chord is shorter than
  ``min_chord`` metres (standing still, or a single-row run) the direction is taken
  from the previous valid row of the track, else the next, else ``fallback``.
* velocity = source speed * ``u`` (magnitude from the source, direction from the path).
* acceleration = source tangential acceleration * ``u`` + the normal component of the
  time derivative of that velocity vector (central differences over +-``span``
  samples within the run).
  The source's scalar acceleration is kept as the along-path part; only the
  cornering / lane-change part, which the source does not give, is differentiated.
"""
from __future__ import annotations

import numpy as np


def run_bounds(seg_start: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R,) first and last row index of the run each row belongs to."""
    n = seg_start.shape[0]
    starts = np.nonzero(seg_start)[0]
    ends = np.concatenate([starts[1:], [n]]) - 1
    run = np.cumsum(seg_start) - 1
    return starts[run], ends[run]


def chord_direction(x: np.ndarray, y: np.ndarray, seg_start: np.ndarray, track_start: np.ndarray,
                    k: int = 2, min_chord: float = 0.05,
                    fallback: tuple[float, float] = (0.0, 1.0),
                    moving: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit direction of travel (ux, uy), each (R,) float64, and (R,) bool ``assumed``: rows
    whose track never gives a direction, set to ``fallback``. See the module docstring.

    ``track_start`` (R,) bool marks the first row of each track (fill never crosses it).
    ``moving`` (R,) bool, optional: rows where the source says the object moves; other
    rows take their direction from a neighbouring row (position noise at stand-still
    would otherwise give a random heading). ``fallback`` is (0, 1): along the road.
    """
    n = x.shape[0]
    if n == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool)
    first, last = run_bounds(seg_start)
    i = np.arange(n)
    lo = np.maximum(i - k, first)
    hi = np.minimum(i + k, last)
    dx = x[hi] - x[lo]
    dy = y[hi] - y[lo]
    norm = np.hypot(dx, dy)
    valid = norm >= min_chord
    if moving is not None:
        valid &= moving
    ux = np.where(valid, dx / np.where(valid, norm, 1.0), np.nan)
    uy = np.where(valid, dy / np.where(valid, norm, 1.0), np.nan)
    ux, uy = _fill_within_tracks(ux, uy, valid, track_start)
    missing = np.isnan(ux)
    ux[missing] = fallback[0]
    uy[missing] = fallback[1]
    return ux, uy, missing


def _fill_within_tracks(ux, uy, valid, track_start):
    """Forward-fill invalid rows from the previous valid row of the same track, then backward."""
    n = ux.shape[0]
    idx = np.where(valid, np.arange(n), -1)
    # forward fill: last valid index so far, reset at track starts
    track_first = np.maximum.accumulate(np.where(track_start, np.arange(n), 0))
    last_valid = np.maximum.accumulate(idx)
    fwd_ok = last_valid >= track_first
    src = np.where(valid, np.arange(n), np.where(fwd_ok, last_valid, -1))
    # backward fill for the rows before the first valid row of their track
    rev_idx = np.where(valid, np.arange(n), n)[::-1]
    next_valid = np.minimum.accumulate(rev_idx)[::-1]
    track_end = np.concatenate([np.nonzero(track_start)[0][1:], [n]]) - 1
    end_of_row = track_end[np.cumsum(track_start) - 1]
    bwd_ok = next_valid <= end_of_row
    src = np.where(src >= 0, src, np.where(bwd_ok, next_valid, -1))
    out_x = np.full(n, np.nan)
    out_y = np.full(n, np.nan)
    ok = src >= 0
    out_x[ok] = ux[src[ok]]
    out_y[ok] = uy[src[ok]]
    return out_x, out_y


def derivative(v: np.ndarray, t: np.ndarray, seg_start: np.ndarray, span: int = 1) -> np.ndarray:
    """d v / d t (R,) within runs: central differences over +-``span`` rows (clipped to the
    run, so one-sided at run ends), 0 for single-row runs."""
    n = v.shape[0]
    if n == 0:
        return np.zeros(0)
    first, last = run_bounds(seg_start)
    i = np.arange(n)
    lo = np.maximum(i - span, first)
    hi = np.minimum(i + span, last)
    dt = t[hi] - t[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        d = (v[hi] - v[lo]) / dt
    return np.where(hi > lo, d, 0.0)


def velocity_acceleration(speed: np.ndarray, accel: np.ndarray | None, ux: np.ndarray, uy: np.ndarray,
                          t: np.ndarray, seg_start: np.ndarray, span: int = 1):
    """(vx, vy, ax, ay), each (R,) float64, from speed (m/s) and optional tangential accel (m/s^2).

    Without ``accel`` the tangential part is the derivative of ``speed`` within runs.
    ``span``: half-width in rows of the central difference for the normal part.
    """
    vx = speed * ux
    vy = speed * uy
    dvx = derivative(vx, t, seg_start, span)
    dvy = derivative(vy, t, seg_start, span)
    along = dvx * ux + dvy * uy
    nx, ny = dvx - along * ux, dvy - along * uy  # normal (cornering) part
    a_t = derivative(speed, t, seg_start) if accel is None else accel
    return vx, vy, a_t * ux + nx, a_t * uy + ny
