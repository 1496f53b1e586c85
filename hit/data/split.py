"""Train / val / test splits: by time (the default), by vehicle, or a whole recording to one split.

``time``  (default) each recording is cut into three consecutive periods by its own time
          range ``[t_min, t_max]``: the first ``fractions[0]`` of it trains, the next
          ``fractions[1]`` validates, the rest tests. Around each cut a guard gap of
          ``guard_s`` seconds (at least one window span, 8 s) belongs to no split: a window
          whose span ``[t0 - 3 s, t0 + 5 s]`` reaches into a guard, or across a cut, is dropped
          and counted (``DROP_GUARD``). A window's neighbours are sampled inside that same
          span, so no train window, target or neighbour shares a moment with a val or test
          window: the last train window ends at least ``guard_s`` before the first val window
          begins. This is the split that cannot leak traffic waves from train into test.
``vehicle`` every window of one vehicle (``track_id`` within one recording) lands in one
          split; vehicles are shuffled with a generator seeded by ``(seed, crc32(source
          name))`` and cut at ``fractions`` (by vehicle count). Windows of different
          vehicles in the same period share traffic, so this split flatters a model; it is
          kept for comparison with earlier numbers.
``train`` / ``val`` / ``test``  every window of the file goes to that split: for whole
          simulated scenes (a seed or a layout family held out as a whole).
"""
from __future__ import annotations

import zlib

import numpy as np

from hit.errors import ConfigError

TRAIN, VAL, TEST = 0, 1, 2
SPLIT_NAMES = ("train", "val", "test")
SPLIT_MODES = ("time", "vehicle", *SPLIT_NAMES)
TIME_FRACTIONS = (0.6, 0.15, 0.25)
VEHICLE_FRACTIONS = (0.7, 0.1, 0.2)
DROP_GUARD = "window in a time-split guard gap"
NOT_SPLIT = -1  # label of a window that belongs to no split (dropped)


def _check_fractions(fractions) -> np.ndarray:
    fr = np.asarray(fractions, np.float64)
    if fr.shape != (3,) or np.any(fr < 0) or not np.isclose(fr.sum(), 1.0):
        raise ConfigError(f"split fractions must be 3 non-negative numbers summing to 1, got {fractions}")
    return fr


def vehicle_split(track_ids: np.ndarray, source_name: str, fractions=VEHICLE_FRACTIONS, seed: int = 0) -> dict[int, int]:
    """Map each distinct id in ``track_ids`` (int64) to a split (0 train, 1 val, 2 test)."""
    fr = _check_fractions(fractions)
    ids = np.unique(np.asarray(track_ids, np.int64))
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, zlib.crc32(source_name.encode())])
    ids = ids[rng.permutation(ids.shape[0])]
    n = ids.shape[0]
    n_train = int(round(fr[0] * n))
    n_val = int(round((fr[0] + fr[1]) * n)) - n_train
    labels = np.full(n, TEST, np.int8)
    labels[:n_train] = TRAIN
    labels[n_train:n_train + n_val] = VAL
    return dict(zip(ids.tolist(), labels.tolist()))


def time_split_periods(t_min: float, t_max: float, fractions=TIME_FRACTIONS,
                       guard_s: float = 8.0) -> tuple[tuple[float, float], ...]:
    """The (start, end) seconds of the train, val and test periods of a recording spanning
    ``[t_min, t_max]`` s, guards removed: cut ``c1 = t_min + f0 D``, ``c2 = c1 + f1 D``
    (``D = t_max - t_min``), train ``[t_min, c1 - g/2]``, val ``[c1 + g/2, c2 - g/2]``,
    test ``[c2 + g/2, t_max]``. A period may be empty (end < start)."""
    fr = _check_fractions(fractions)
    if not guard_s >= 0:
        raise ConfigError(f"guard_s must be >= 0 s, got {guard_s}")
    d = float(t_max) - float(t_min)
    c1 = float(t_min) + fr[0] * d
    c2 = c1 + fr[1] * d
    g = guard_s / 2.0
    return (float(t_min), c1 - g), (c1 + g, c2 - g), (c2 + g, float(t_max))


def time_split(span_start: np.ndarray, span_end: np.ndarray, periods) -> np.ndarray:
    """(W,) int8 split of windows spanning ``[span_start, span_end]`` s: the period
    (``time_split_periods``) that contains the whole span, ``NOT_SPLIT`` (-1) where none does."""
    a = np.asarray(span_start, np.float64)
    b = np.asarray(span_end, np.float64)
    out = np.full(a.shape, NOT_SPLIT, np.int8)
    eps = 1e-6  # timestamps are rounded to the grid; a span ending exactly at a period end is inside
    for label, (lo, hi) in enumerate(periods):
        out[(a >= lo - eps) & (b <= hi + eps) & (out == NOT_SPLIT)] = label
    return out
