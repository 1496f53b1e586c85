"""Predictions as a Foxglove scene: an MCAP file with a ``foxglove.SceneUpdate`` channel.

Foxglove does not draw PredictedObjects, so ``SceneWriter`` turns each ``PredictionFrame`` into
one ``SceneUpdate`` (written with ``foxglove-sdk``'s MCAP writer, protobuf encoding) on
``topic`` (default ``/hit_edge/predictions``):

- one ``SceneEntity`` per object (``id`` = the track id, ``frame_id`` = the map frame,
  ``lifetime`` = ``lifetime_s`` so an object that is no longer answered disappears);
- one ``LINE_STRIP`` per mode from the object's current position through its 25 points, its
  opacity the mode's probability (at least ``min_alpha``, so an unlikely mode stays visible),
  colour by mode rank (most probable first); constant-velocity answers grey;
- the 1-sigma ellipse of each mode's Gaussian at 1, 3 and 5 s (points 5, 15, 25) as a
  ``LINE_LOOP`` of 24 points, same colour and opacity; the ellipse of (sigma_x, sigma_y, rho) is
  the one of the covariance ``[[sx^2, rho sx sy], [rho sx sy, sy^2]]`` (its eigenvectors and the
  square roots of its eigenvalues);
- a cube of the object's box where its length and width are known.

``DemoRecorder`` does the same for a live run: it subscribes to ``hit/tracks/**`` and
``hit/predictions/**`` (wire format) and writes each answer with the positions of its track frame.
"""
from __future__ import annotations

import math
import queue
import threading
from pathlib import Path

import numpy as np

from hit.errors import HitEdgeError, TransportUnavailable

from ..frames import DT_S, PredictionFrame, TrackFrame

#: the seconds ahead at which the 1-sigma ellipses are drawn
ELLIPSE_TIMES_S = (1.0, 3.0, 5.0)
ELLIPSE_POINTS = 24
#: RGB of the modes by rank (most probable first), and of constant-velocity answers
MODE_COLOURS = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
                (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13))
CV_COLOUR = (0.6, 0.6, 0.6)


def _foxglove():
    try:
        import foxglove
        import foxglove.channels
        import foxglove.messages
    except ImportError as exc:
        raise TransportUnavailable(f"Foxglove MCAP output needs 'foxglove-sdk' (pip install 'hit-edge[ros2]'): "
                                   f"{exc}") from exc
    return foxglove


def ellipse(sx: float, sy: float, rho: float, n: int = ELLIPSE_POINTS) -> np.ndarray:
    """(n, 2) float64 points (m, relative to the mean) of the 1-sigma ellipse of the 2-D Gaussian
    with standard deviations ``sx``, ``sy`` (m) and correlation ``rho``."""
    cov = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]], np.float64)
    vals, vecs = np.linalg.eigh(cov)
    radii = np.sqrt(np.clip(vals, 0.0, None))
    a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    circle = np.stack([np.cos(a), np.sin(a)], axis=1)
    return (circle * radii) @ vecs.T


class SceneWriter:
    """Writes ``SceneUpdate`` messages into a new MCAP file at ``path`` (see the module docstring)."""

    def __init__(self, path, *, topic: str = "/hit_edge/predictions", frame_id: str = "map",
                 lifetime_s: float = 0.5, min_alpha: float = 0.15, thickness_m: float = 0.25):
        self.path = Path(path)
        self.topic, self.frame_id = topic, frame_id
        self.lifetime_s, self.min_alpha, self.thickness_m = lifetime_s, min_alpha, thickness_m
        fg = _foxglove()
        self._fm = fg.messages
        self._ctx = fg.Context()
        try:
            self._writer = fg.open_mcap(self.path, allow_overwrite=True, context=self._ctx)
        except Exception as exc:         # the SDK raises its own error types for an unwritable path
            raise HitEdgeError(f"cannot write the MCAP file {self.path}: {exc}") from exc
        self._channel = fg.channels.SceneUpdateChannel(topic, context=self._ctx)
        self.messages = 0

    def _colour(self, rgb, alpha: float):
        return self._fm.Color(r=rgb[0], g=rgb[1], b=rgb[2], a=float(alpha))

    def _line(self, kind, xy: np.ndarray, colour):
        fm = self._fm
        return fm.LinePrimitive(type=kind, thickness=self.thickness_m, scale_invariant=False,
                                points=[fm.Point3(x=float(x), y=float(y), z=0.0) for x, y in xy], color=colour)

    def write(self, pred: PredictionFrame, positions: dict[int, tuple[float, float, float, float, float]] | None = None):
        """One ``SceneUpdate`` for ``pred``; ``positions``: track id -> (x, y, heading, length, width) of
        the answered frame (m, rad; without it the lines start at the first predicted point)."""
        fm = self._fm
        sec = int(math.floor(pred.t))
        stamp = fm.Timestamp(sec=sec, nsec=min(int(round((pred.t - sec) * 1e9)), 10**9 - 1))
        life_ns = int(self.lifetime_s * 1e9)
        lifetime = fm.Duration(sec=life_ns // 10**9, nsec=life_ns % 10**9)
        ellipse_idx = [int(round(t / DT_S)) - 1 for t in ELLIPSE_TIMES_S]
        entities = []
        for i in range(len(pred)):
            tid = int(pred.track_id[i])
            pos = (positions or {}).get(tid)
            m = int(pred.n_modes[i])
            lines, cubes = [], []
            cv = bool(pred.cv_fallback[i])
            for k in range(m):
                pts = pred.points[i, k].astype(np.float64)
                rgb = CV_COLOUR if cv else MODE_COLOURS[k % len(MODE_COLOURS)]
                colour = self._colour(rgb, max(self.min_alpha, float(pred.probs[i, k])))
                xy = pts[:, :2] if pos is None else np.vstack([[pos[0], pos[1]], pts[:, :2]])
                lines.append(self._line(fm.LinePrimitiveLineType.LineStrip, xy, colour))
                for j in ellipse_idx:
                    sx, sy, rho = pts[j, 2], pts[j, 3], pts[j, 4]
                    if sx > 0 and sy > 0 and np.isfinite([sx, sy, rho]).all():
                        loop = ellipse(sx, sy, float(np.clip(rho, -1.0, 1.0))) + pts[j, :2]
                        lines.append(self._line(fm.LinePrimitiveLineType.LineLoop, loop, colour))
            if pos is not None and np.isfinite(pos[3]) and np.isfinite(pos[4]):
                yaw = pos[2] if np.isfinite(pos[2]) else 0.0
                cubes.append(fm.CubePrimitive(
                    pose=fm.Pose(position=fm.Vector3(x=pos[0], y=pos[1], z=0.75),
                                 orientation=fm.Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))),
                    size=fm.Vector3(x=pos[3], y=pos[4], z=1.5), color=self._colour((0.3, 0.3, 0.3), 0.6)))
            entities.append(fm.SceneEntity(timestamp=stamp, frame_id=self.frame_id, id=str(tid), lifetime=lifetime,
                                           lines=lines, cubes=cubes))
        self._channel.log(fm.SceneUpdate(entities=entities), log_time=max(0, int(round(pred.t * 1e9))))
        self.messages += 1

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> SceneWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def positions_of(frame: TrackFrame) -> dict[int, tuple[float, float, float, float, float]]:
    """track id -> (x, y, heading, length, width) of ``frame``'s objects."""
    tr = frame.tracks
    return {int(tr.track_id[i]): (float(tr.x[i]), float(tr.y[i]), float(tr.heading[i]), float(tr.length[i]),
                                  float(tr.width[i])) for i in range(len(tr))}


class DemoRecorder:
    """A live run's answers into an MCAP scene: subscribes (on an open zenoh ``session``) to the
    track frames and predictions of the wire format, and writes every answer with its track
    frame's positions from a worker thread (the zenoh callbacks only queue)."""

    def __init__(self, session, path, *, tracks_key: str = "hit/tracks/**",
                 predictions_key: str = "hit/predictions/**", **scene_options):
        self.scene = SceneWriter(path, **scene_options)
        self._queue: queue.Queue = queue.Queue()
        self._frames: dict[tuple[str, int], dict] = {}
        self.undecodable = 0
        self._subs = [session.declare_subscriber(k, self._on_sample) for k in (tracks_key, predictions_key)]
        self._thread = threading.Thread(target=self._work, name="mcap-scene", daemon=True)
        self._thread.start()

    def _on_sample(self, sample) -> None:
        self._queue.put(sample.payload.to_bytes())

    def _work(self) -> None:
        from .. import wire

        while True:
            payload = self._queue.get()
            if payload is None:
                return
            try:
                frame = wire.decode(payload)
            except HitEdgeError:
                self.undecodable += 1
                continue
            if isinstance(frame, TrackFrame):
                self._frames[(frame.source, frame.seq)] = positions_of(frame)
                while len(self._frames) > 256:
                    self._frames.pop(next(iter(self._frames)))
            elif isinstance(frame, PredictionFrame):
                self.scene.write(frame, self._frames.pop((frame.source, frame.seq), None))

    def close(self) -> int:
        """Stop, finish the file; returns the SceneUpdate messages written."""
        for s in self._subs:
            s.undeclare()
        self._queue.put(None)
        self._thread.join(timeout=30)
        self.scene.close()
        return self.scene.messages
