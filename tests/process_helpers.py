"""Pieces the multi-process tests share: stopping child processes, and a US-101 clip to publish."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def kill_all(*procs) -> None:
    """SIGKILL every child still running (None entries skipped) and reap it."""
    for p in procs:
        if p is not None and p.poll() is None:
            p.kill()
            p.wait(5)


def answer_every_config(path: Path, onnx_path: Path) -> Path:
    """A ``--config`` file at ``path`` for a runtime under test: model ``onnx_path``, every frame
    answered, nothing dropped for a slow publisher, a deadline no loaded host misses."""
    import json

    Path(path).write_text(json.dumps({"model": {"kind": "onnx", "onnx_path": str(onnx_path)},
                                      "loop": {"answer": "every", "publish_full": "wait", "deadline_ms": 1000.0}}))
    return Path(path)


def us101_clip(us101_path: Path, start_s: float, n_frames: int, out_dir: Path):
    """``n_frames`` frames of the US-101 extract from ``start_s`` (s after its first timestamp),
    saved as ``out_dir/clip.npz`` for a publisher to play; returns (that path, the frames a local
    replay of it yields: what a runtime must answer)."""
    from hit.data.loaders import load
    from hit.data.store import save_tracks
    from transports.replay import TracksReplaySource

    tracks, _ = load(us101_path)
    t = np.unique(tracks.t)
    t_first = t[np.searchsorted(t, t[0] + start_s)]
    keep = (tracks.t >= t_first) & (tracks.t <= t[np.searchsorted(t, t_first) + n_frames - 1])
    path = save_tracks(Path(out_dir) / "clip.npz", tracks.take(np.nonzero(keep)[0]))
    with TracksReplaySource(path) as src:
        frames = list(src)
    assert len(frames) == n_frames
    return path, frames
