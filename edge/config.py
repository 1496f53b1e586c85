"""Configuration of the edge runtime: frozen dataclasses with working defaults.

``EdgeConfig`` composes the parts; ``load_config(path)`` reads a JSON file whose top-level
keys are the part names (``budget``, ``grid``, ``model``, ``cv``, ``loop``, ``sanitize``) and whose values
override the defaults field by field (unknown keys raise ``ConfigError``)::

    {"budget": {"max_targets": 32}, "model": {"onnx_path": "hit-s.onnx", "intra_op_threads": 2}}
"""
from __future__ import annotations

import json
import tomllib
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

from hit.config_checks import bad, check_fields, checked, whole_numbers_to_int
from hit.protocol import PAPER, Protocol
from hit.errors import ConfigError

from .cv import CVConfig  # EdgeConfig.cv; its own module with cv_points (edge.cv says why)
from .sanitize import SanitizeConfig


@dataclass(frozen=True)
class BudgetConfig:
    """Fixed per-frame budget.

    max_targets (N): objects predicted per frame, nearest to ``reference_xy`` first; the rest
    are shed (counted as ``shed["target budget"]``). max_neighbors (K): neighbours per target
    in the featurizer / model (N_nodes = K + 1 must equal the model's node axis).
    max_objects: objects tracked at once (the streaming featurizer's ``stream_capacity``);
    past it the farthest objects of a frame are shed (``shed["object capacity"]``).
    reference_xy: metres, source frame; "nearest" is Euclidean distance to this point (the
    sensor origin for a radar; for road data any point of interest, default the origin).
    frame_budget_ms: the overload policy's per-frame processing budget, ms (None: off): when
    a frame's predicted cost exceeds ``overload_margin * frame_budget_ms`` the farthest
    targets get constant velocity, counted in ``shed["overload: cv fallback"]``
    (``edge.overload``); overload_chunk: the fewest targets per model call under a frame
    budget (a call takes more while it is predicted to fit in half the planned time left; the
    policy re-plans from the measured time between calls). abort_margin: with a frame budget,
    a model call still running ``abort_margin * frame_budget_ms`` after the frame was received
    is aborted (``edge.watchdog``) and its targets and the ones after it get constant
    velocity, counted in ``shed["overload: model call aborted"]`` (None: calls are never
    aborted; must be >= overload_margin).
    """

    # int fields: a bound, not ``integer=True`` -- the old checks (``int(x) >= 1``) took 2.0 too
    max_targets: int = checked(64, ge=1)
    max_neighbors: int = checked(PAPER.max_neighbours, ge=1)
    max_objects: int = checked(160, ge=1)
    reference_xy: tuple[float, float] = (0.0, 0.0)
    frame_budget_ms: float | None = checked(None, gt=0, optional=True, unit="ms")
    overload_margin: float = checked(0.8, gt=0, le=1)
    overload_chunk: int = checked(8, ge=1)
    abort_margin: float | None = checked(None, le=1, optional=True)

    def __post_init__(self) -> None:
        object.__setattr__(self, "reference_xy", tuple(float(v) for v in self.reference_xy))
        check_fields(self)
        if self.max_targets > self.max_objects:
            bad(self, "max_targets", f"exceeds max_objects={self.max_objects}")
        if len(self.reference_xy) != 2:
            bad(self, "reference_xy", "must be (x, y) metres")
        if self.abort_margin is not None and self.abort_margin < self.overload_margin:
            bad(self, "abort_margin", f"must be in [overload_margin={self.overload_margin}, 1] or None (off)")

    @property
    def n_nodes(self) -> int:
        return self.max_neighbors + 1


@dataclass(frozen=True)
class GridConfig:
    """The model's time grid and the resampling rules (``edge.buffers``).

    dt: grid spacing, s (5 Hz, the model's); hist_steps: T grid steps of history a target
    needs for a model prediction (fewer -> constant-velocity fallback); max_gap_s: two
    consecutive samples of one track further apart than this are not interpolated across
    -- the track restarts (a new history) at the later sample; max_speed: m/s, a jump between
    consecutive samples faster than this is taken as id reuse (a new object, history
    restarts); time_eps_s: a sample within this of a grid instant counts as on it. dt and
    hist_steps default to the paper protocol (``hit.protocol.PAPER``); ``protocol`` is the
    runtime's, against which ``edge.predictor`` checks a model at load.

    phases: P interleaved 5 Hz grids offset by dt/P (``edge.buffers``); each target is predicted
    on the ticks of one of them (phase = its track instance key mod P, ``edge.runtime``). With
    P = 2 and 10 Hz input every frame predicts about half the targets, instead of every other
    frame all of them: each target still gets a fresh prediction every dt from a window of the
    model's spacing dt, and its newest sample is no older -- but the peak work per frame is
    about halved. Input at or below 1/dt (5 Hz) finalises a tick of every phase in each frame,
    so P > 1 then only splits the frame's model call in P (a little more fixed cost per frame);
    set P = 1 for such sources. P = 1: the plain 5 Hz grid.
    """

    dt: float = checked(PAPER.dt_s, gt=0, unit="s")
    hist_steps: int = checked(PAPER.history_steps, ge=3)       # the featurizer's BFE needs 3
    phases: int = checked(2, integer=True, ge=1)
    max_gap_s: float = checked(0.5, gt=0, unit="s")
    max_speed: float = checked(80.0, gt=0, unit="m/s")
    time_eps_s: float = checked(1e-6, gt=0, unit="s")

    def __post_init__(self) -> None:
        whole_numbers_to_int(self, "phases")                    # 2.0 means 2 (it always did)
        check_fields(self)
        if self.max_gap_s < self.dt / 2:
            bad(self, "max_gap_s", f"must be >= dt/2 = {self.dt / 2} s")

    @property
    def protocol(self) -> Protocol:
        """The runtime's prediction protocol: ``PAPER`` with this grid's dt and hist_steps."""
        return replace(PAPER, dt_s=float(self.dt), history_steps=int(self.hist_steps))


@dataclass(frozen=True)
class ModelConfig:
    """The predictor. kind: "onnx" (needs ``onnx_path``) or "cv" (constant velocity for every
    object, no model file). intra_op_threads / inter_op_threads: ONNX Runtime session
    threads; max_modes: modes reported per object (most probable first, <= the protocol's 9); min_prob:
    modes below this probability are not reported (the most probable one always is);
    qdq_fusion: let ONNX Runtime fuse an int8 (QDQ) graph's DequantizeLinear / op /
    QuantizeLinear groups into its integer kernels (False, the default: the graph runs as
    written, DQ -> fp32 op -> Q, and its constant weight DQs are folded once at load;
    ``edge.ort_session.SessionConfig`` says why); batch_parts: split a model call's batch
    into up to this many parts run at the same time, one thread each (``OnnxPredictor``; 1:
    one call in the calling thread; 2 uses both cores of the 2-core target)."""

    kind: str = checked("cv", choices=("onnx", "cv"))
    onnx_path: str | None = None
    intra_op_threads: int = checked(1, ge=1)
    inter_op_threads: int = checked(1, ge=1)
    qdq_fusion: bool = False
    batch_parts: int = checked(1, ge=1)
    max_modes: int = checked(PAPER.n_modes, ge=1, le=PAPER.n_modes)
    min_prob: float = checked(0.0, ge=0, lt=1)

    def __post_init__(self) -> None:
        check_fields(self)
        if self.kind == "onnx" and not self.onnx_path:
            bad(self, "onnx_path", "kind 'onnx' needs the path of the .onnx file")


@dataclass(frozen=True)
class LoopConfig:
    """The streaming loop (``edge.loop``).

    node: diagnostics node name; deadline_ms: the per-frame processing budget behind
    ``is_processing_in_time``; answer: "newest" (live: when several frames wait, all are
    ingested into the buffers but only the newest is answered, the others counted as
    ``stale``) or "every" (replays as fast as possible: every frame answered);
    recv_timeout_s: how long one receive waits; idle_timeout_s: stop after this long without
    a frame, counted from the first frame (None: run until stopped or the source is exhausted); publish_queue: answers
    waiting for the sink thread; publish_full: what a full queue does -- "drop_oldest" (live:
    the oldest answer is dropped, counted; the loop never waits for a slow consumer) or
    "wait" (offline replays: the loop waits, nothing is dropped); featurizer_threads:
    numba threads of the streaming featurizer; warmup: compile / warm the featurizer and the
    model before the first frame; gil_switch_interval_ms: while the loop runs, Python's
    thread switch interval (``sys.setswitchinterval``; None: leave it, Python's default is
    5 ms). Another Python thread that wants the GIL (the publisher, a transport callback,
    ``edge.watchdog``) forces the loop thread to hand it over after this long, mid-frame; a
    long interval (e.g. 100 ms) makes the helpers wait until the loop releases the GIL by
    itself, which it does in every ONNX Runtime call and while waiting for a frame. Restored
    when the loop ends. gc_freeze: after the warm-up, run one full garbage collection and
    move every object then alive into Python's permanent generation (``gc.freeze``), so the
    cyclic collector's full collections during the loop only walk objects made since. Why:
    the warmed runtime holds ~114,000 tracked objects (numba, ONNX Runtime, the transports);
    a full collection over them takes 23-26 ms at full core speed here (frozen: ~0.1 ms),
    a whole frame budget on half-speed cores. The loop itself allocates few containers (the
    budget harness, which records every collection, saw 4-5 young-generation collections in
    3000 frames and no full one), so such a pause is rare -- hours apart -- but it would land
    in a frame. Undone (``gc.unfreeze``) when the loop ends, unless something else had frozen
    objects first.
    """

    node: str = "hit-edge"
    deadline_ms: float = checked(100.0, gt=0, unit="ms")
    answer: str = checked("newest", choices=("newest", "every"))
    recv_timeout_s: float = checked(0.1, gt=0, unit="s")
    idle_timeout_s: float | None = checked(None, gt=0, optional=True, unit="s")
    publish_queue: int = checked(16, ge=1)
    publish_full: str = checked("drop_oldest", choices=("drop_oldest", "wait"))
    featurizer_threads: int = checked(1, ge=1)
    warmup: bool = True
    gil_switch_interval_ms: float | None = checked(None, gt=0, le=1000, optional=True, unit="ms")
    gc_freeze: bool = True

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class EdgeConfig:
    """The whole runtime configuration (one of each part; ``sanitize``: the bounds of plausible
    input, ``edge.sanitize.SanitizeConfig``)."""

    budget: BudgetConfig = field(default_factory=BudgetConfig)
    grid: GridConfig = field(default_factory=GridConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    cv: CVConfig = field(default_factory=CVConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    sanitize: SanitizeConfig = field(default_factory=SanitizeConfig)

    def to_dict(self) -> dict:
        return asdict(self)


_PARTS = {"budget": BudgetConfig, "grid": GridConfig, "model": ModelConfig, "cv": CVConfig, "loop": LoopConfig,
          "sanitize": SanitizeConfig}


def config_from_dict(d: dict, base: EdgeConfig | None = None) -> EdgeConfig:
    """``base`` (default ``EdgeConfig()``) with the parts' fields in ``d`` overridden."""
    base = base or EdgeConfig()
    if not isinstance(d, dict):
        raise ConfigError(f"edge config must be a JSON object of parts {sorted(_PARTS)}, got {type(d).__name__}")
    unknown = set(d) - set(_PARTS)
    if unknown:
        raise ConfigError(f"edge config: unknown parts {sorted(unknown)}; known: {sorted(_PARTS)}")
    parts = {}
    for name, klass in _PARTS.items():
        over = d.get(name, {})
        if not isinstance(over, dict):
            raise ConfigError(f"edge config part {name!r} must be an object, got {over!r}")
        known = {f.name for f in fields(klass)}
        unknown_keys = set(over) - known
        if unknown_keys:
            raise ConfigError(f"edge config part {name!r}: unknown keys {sorted(unknown_keys)}; known: {sorted(known)}")
        parts[name] = replace(getattr(base, name), **over)
    return EdgeConfig(**parts)


def read_config_file(path, what: str, fmt: str = "JSON"):
    """The parsed content of a ``fmt`` ("JSON" or "TOML") file; ``ConfigError`` naming the file,
    ``what`` it is, and why, if it is missing or does not parse."""
    parse, error = (json.loads, json.JSONDecodeError) if fmt == "JSON" else (tomllib.loads, tomllib.TOMLDecodeError)
    path = Path(path)
    try:
        return parse(path.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: {what} file not found") from exc
    except error as exc:
        raise ConfigError(f"{path}: not valid {fmt} ({exc})") from exc


def load_config(path) -> EdgeConfig:
    """An ``EdgeConfig`` from a JSON file (see the module docstring)."""
    return config_from_dict(read_config_file(path, "edge config"))
