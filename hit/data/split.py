"""Train / val / test split by vehicle id, per recording.

Every window of one vehicle (``track_id`` within one source) lands in one split, so a
vehicle seen in training never appears in the test set. Vehicles of each recording
are shuffled with a generator seeded by ``(seed, crc32(source name))`` and cut at the
configured fractions (by vehicle count, rounded), so the assignment is deterministic
for a given seed and set of vehicles, and independent of the other recordings.
"""
from __future__ import annotations

import zlib

import numpy as np

from hit.errors import ConfigError

TRAIN, VAL, TEST = 0, 1, 2
SPLIT_NAMES = ("train", "val", "test")


def vehicle_split(track_ids: np.ndarray, source_name: str, fractions=(0.7, 0.1, 0.2), seed: int = 0) -> dict[int, int]:
    """Map each distinct id in ``track_ids`` (int64) to a split (0 train, 1 val, 2 test)."""
    fr = np.asarray(fractions, np.float64)
    if fr.shape != (3,) or np.any(fr < 0) or not np.isclose(fr.sum(), 1.0):
        raise ConfigError(f"split fractions must be 3 non-negative numbers summing to 1, got {fractions}")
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
