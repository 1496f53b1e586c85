"""Predictors: one small interface, an ONNX Runtime implementation and constant velocity.

``Predictor.predict(inputs) -> (traj, probs)``: inputs are the model's numpy arrays
(``edge.assemble.model_inputs_np``, names ``INPUT_NAMES``, batch B, in the model's frame:
origin = the target at t0); traj ``(B, M, F, 5) float32`` = μx, μy, σx, σy [m], ρ per mode
and future step ``t0 + dt·(1..F)``, same frame; probs ``(B, M) float32`` summing to 1.

- ``OnnxPredictor(path, intra_op_threads, inter_op_threads)``: an ONNX file exported from a
  ``hit.model`` checkpoint (``quant.export``: inputs ``INPUT_NAMES`` with a dynamic
  batch axis, outputs ``traj (B,9,25,5)`` and ``mode_logp (B,9)``). The ONNX file is the
  model boundary: ``edge`` never imports torch.

  Start-up checks (``verify_model_file``), each failing with a ``ModelLoadError`` naming the
  file: the file must exist and be a regular file; its sha256 must equal the expected one
  -- ``expected_sha256`` when given, else the one a ``MODEL_CARD.md`` in the file's directory
  lists for its name (the shipped ``hit/weights/MODEL_CARD.md`` table: ``| `name` | ... |
  `sha256` |``); the message gives the expected and the actual hash and the card. A file no
  card lists (a model exported by a test or a user) is not hash-checked (``sha256_checked``
  False); it must still load in ONNX Runtime and have the right inputs and outputs.
  Protocol (``check_graph_protocol``): the graph must be made for the runtime's prediction
  protocol (``protocol``, default ``hit.protocol.PAPER``; ``make_predictor`` passes
  ``GridConfig.protocol``): its static history axis T (``hist (B,T,N,6)``, ``agent_hist
  (A,T,6)``, ...), future axis F (``traj (B,k,F,5)``) and mode axis M (``mode_logp (B,M)``),
  and, when the graph has it, the protocol ``quant.export`` writes into its metadata
  (``PROTOCOL_METADATA_KEY``: dt, T, F, N, modes) must equal the runtime's; otherwise a
  ``ModelLoadError`` names the file, the quantity, the model's and the runtime's value. The
  node axis is dynamic in exported graphs; a static one must match ``budget.max_neighbors``
  (``edge.runtime``).
- An inference failure (the model call raises, or returns non-finite values:
  ``InferenceError``) never costs a frame: the runtime answers that batch's targets with
  constant velocity, flagged ``cv_fallback``, and counts them in the frame's
  ``shed["inference failed: cv fallback"]`` and in ``stats`` (``note_inference_failure``;
  logged rate-limited, the first one with its exception).
- Scene-level graphs (``hit.model``'s scene-level variant; inputs ``SCENE_INPUT_NAMES``: ``agent_hist
  (A,T,6)``, ``agent_mask (A,T)``, ``node_agent (B,N) int64`` and the window features) encode
  each agent once; the runtime builds their inputs (``EdgeRuntime.scene_inputs``); ``predict``
  also takes window inputs for them (``hit.inputs.scene_from_windows``, one agent per node).
  ``is_scene`` says which kind a predictor is.
- Graphs exported with ``decode_modes`` = k < 9 (output ``mode_index (B,k)``) return only those
  k modes: traj ``(B,k,F,5)``, probs ``(B,k)`` = their share of the 9-mode distribution (not
  renormalised over k, so they sum to at most 1).
- ``CVPredictor(cv, dt, fut_steps)``: one mode, probability 1, from the target's state at t0
  (``hist[:, -1, 0]``), σ growing with the horizon as ``CVConfig`` documents.
"""
from __future__ import annotations

import logging
import re
import time
from abc import ABC, abstractmethod
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import replace
from pathlib import Path

import numpy as np

from featurizer.config import CRITERIA, CRITERIA_METADATA_KEY
from hit.protocol import PAPER, PROTOCOL_METADATA_KEY, Protocol, check_protocol
from hit.errors import ConfigError, HitEdgeError, ModelLoadError
from hit.paths import file_sha256

from hit.inputs import SCENE_INPUT_NAMES, scene_from_windows, scene_of_targets

from .assemble import INPUT_NAMES
from .cv import CVConfig, cv_points
from .ort_session import SessionConfig, make_session
from .sanitize import RateLimitedLog

FUT_STEPS = PAPER.future_steps     # F of the paper protocol (the default of CVPredictor)
#: ``OnnxPredictor(batch_parts=k)`` splits a batch into parts of at least this many targets (a
#: part's call has a fixed cost of ~0.4 ms here whatever its size; 2 targets as 1 + 1 buy nothing)
MIN_PART_TARGETS = 4
MODEL_CARD = "MODEL_CARD.md"
#: the shed / stats reason of targets answered by constant velocity after an inference failure
INFERENCE_FALLBACK = "inference failed: cv fallback"
_failure_log = RateLimitedLog(logging.getLogger("hit_edge.predictor"), interval_s=10.0)


class ModelCallAborted(HitEdgeError):
    """A model call was stopped at its deadline (``edge.watchdog``); its targets get constant
    velocity, counted apart from inference failures."""


class InferenceError(HitEdgeError):
    """One model call failed (the ONNX Runtime error is the cause) or returned non-finite values."""


def note_inference_failure(exc: BaseException, n_targets: int, shed, stats) -> None:
    """Count a failed model call whose ``n_targets`` targets get constant velocity instead:
    ``shed[INFERENCE_FALLBACK]`` (this frame's diagnostics) and ``stats[INFERENCE_FALLBACK]``
    += n_targets, ``stats["inference failures"]`` += 1; logged rate-limited."""
    shed[INFERENCE_FALLBACK] += n_targets
    stats[INFERENCE_FALLBACK] += n_targets
    stats["inference failures"] += 1
    _failure_log.warn(INFERENCE_FALLBACK, n_targets, f"{type(exc).__name__}: {exc}")
_CARD_ROW = re.compile(r"^\| `([^`]+)` \|.*\| `([0-9a-f]{64})` \|\s*$", re.M)



def card_sha256(path) -> tuple[str | None, Path | None]:
    """(expected sha256, card path) of model file ``path`` from the ``MODEL_CARD.md`` in its
    directory, or (None, None) when there is no card or the card does not list the file."""
    path = Path(path)
    card = path.parent / MODEL_CARD
    if not card.is_file():
        return None, None
    try:
        rows = dict(_CARD_ROW.findall(card.read_text(encoding="utf-8")))
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelLoadError(f"{card}: model card unreadable ({exc}); cannot check {path.name}") from exc
    digest = rows.get(path.name)
    return (digest, card) if digest else (None, None)


def verify_model_file(path, expected_sha256: str | None = None) -> tuple[str, bool]:
    """Check a model file before loading it (module docstring); returns (actual sha256,
    whether it was checked against an expected hash). Raises ModelLoadError naming the file."""
    path = Path(path)
    if not path.exists():
        raise ModelLoadError(f"{path}: model file not found (export one with "
                             "`python -m quant.export CHECKPOINT OUT.onnx`, or fix model.onnx_path)")
    if not path.is_file():
        raise ModelLoadError(f"{path}: model path is not a regular file")
    try:
        actual = file_sha256(path)
    except OSError as exc:
        raise ModelLoadError(f"{path}: model file unreadable ({exc})") from exc
    where = "given expected_sha256"
    if expected_sha256 is None:
        expected_sha256, card = card_sha256(path)
        where = str(card)
    if expected_sha256 is None:
        return actual, False
    if actual != expected_sha256.lower():
        raise ModelLoadError(f"{path}: model file corrupted or replaced: sha256 {actual}, expected "
                             f"{expected_sha256.lower()} ({where}); {path.stat().st_size} bytes")
    return actual, True


#: graph inputs whose axis 1 is the history (T steps); outputs: traj (B,k,F,5) axis 2 = F, mode_logp (B,M) axis 1 = M
HISTORY_AXIS_INPUTS = ("hist", "hist_mask", "polar", "bie", "bfe", "agent_hist", "agent_mask")


def check_graph_protocol(path, input_shapes: dict[str, list], output_shapes: dict[str, list],
                         metadata: dict[str, str], protocol: Protocol = PAPER) -> Protocol | None:
    """The load-time protocol check of an ONNX graph (module docstring): ``ModelLoadError`` naming
    ``path``, the quantity, where it was read, the model's and the runtime's value, when a static
    shape -- T (axis 1 of ``HISTORY_AXIS_INPUTS``), F (axis 2 of ``traj``), M (axis 1 of
    ``mode_logp``) -- or the graph's ``PROTOCOL_METADATA_KEY`` metadata differs from ``protocol``.

    input_shapes / output_shapes: name -> shape as ONNX Runtime reports it (an int per static
    axis, a name or None per dynamic one). Returns the metadata's protocol (None: the graph has
    no such metadata -- graphs exported before it, e.g. the shipped ones; then dt and N cannot
    be checked, only the static shapes)."""
    sources: dict[str, dict] = {}

    def static(kind, shapes, name, axis, quantity):
        shape = shapes.get(name)
        if shape is not None and len(shape) > axis and isinstance(shape[axis], int):
            sources[f"{kind} {name!r} shape {list(shape)}, axis {axis}"] = {quantity: shape[axis]}

    for name in HISTORY_AXIS_INPUTS:
        static("input", input_shapes, name, 1, "history_steps")
    static("output", output_shapes, "traj", 2, "future_steps")
    static("output", output_shapes, "mode_logp", 1, "n_modes")
    found = None
    if PROTOCOL_METADATA_KEY in metadata:
        text = metadata[PROTOCOL_METADATA_KEY]
        found = Protocol.from_json(text, str(path))
        sources[f"metadata {PROTOCOL_METADATA_KEY}={text}"] = found.to_dict()
    check_protocol(str(path), sources, protocol)
    return found


class Predictor(ABC):
    """Maps model inputs (batch B) to multimodal trajectories; see the module docstring."""

    #: modes this predictor returns
    n_modes: int = PAPER.n_modes
    #: nodes per window it expects (None: any)
    n_nodes: int | None = None
    #: True for a scene-level graph (inputs ``SCENE_INPUT_NAMES``)
    is_scene: bool = False
    #: featurizer criteria its behavior inputs must be computed with (``FeaturizerConfig.criteria``)
    criteria: str = "centrality"
    #: concurrent parts a call's batch is split into (``OnnxPredictor``)
    batch_parts: int = 1

    @abstractmethod
    def predict(self, inputs: dict[str, np.ndarray], deadline_s: float | None = None
                ) -> tuple[np.ndarray, np.ndarray]:
        """``deadline_s`` (``time.perf_counter()`` s, None: none): a call still running then is
        aborted with ``ModelCallAborted`` where the predictor can abort (ONNX); others ignore it."""
        ...

    def zero_inputs(self, b: int, n: int, hist_steps: int = PAPER.history_steps,
                    all_present: bool = False) -> dict[str, np.ndarray]:
        """Zero inputs of ``b`` targets x ``n`` nodes (targets present; the other nodes too if
        ``all_present``), of this predictor's kind: windows, or for a scene-level graph ``b``
        agents that make up every window's nodes (node n of window i = agent (i + n) mod b)."""
        t = hist_steps
        win = {"hist": np.zeros((b, t, n, 6), np.float32), "hist_mask": np.full((b, t, n), all_present),
               "node_mask": np.full((b, n), all_present), "polar": np.zeros((b, t, n, 4), np.float32),
               "bie": np.zeros((b, t, n, 3), np.float32), "bfe": np.zeros((b, t, n, 3), np.float32),
               "H": np.zeros((b, n, 3), np.float32)}
        win["hist_mask"][:, :, 0] = True
        win["node_mask"][:, 0] = True
        return scene_of_targets(win) if self.is_scene else win

    def warmup(self, n_nodes: int, hist_steps: int = PAPER.history_steps) -> None:
        """Run once on a zero batch (of 2, or big enough to use every batch-part thread) so
        first-frame costs (allocation, kernel selection, thread start) do not count against a
        frame's budget."""
        b = 2 if self.batch_parts < 2 else self.batch_parts * MIN_PART_TARGETS
        self.predict(self.zero_inputs(b, self.n_nodes or n_nodes, hist_steps))


class CVPredictor(Predictor):
    """Constant velocity from the target's state at t0 (one mode)."""

    n_modes = 1

    def __init__(self, cv: CVConfig | None = None, dt: float = PAPER.dt_s, fut_steps: int = FUT_STEPS):
        self.cv, self.dt, self.fut_steps = cv or CVConfig(), dt, fut_steps

    def predict(self, inputs, deadline_s=None):
        hist = np.asarray(inputs["hist"])
        s = hist[:, -1, 0, :].astype(np.float64)                            # (B,6)
        traj = cv_points(s[:, 0:2], s[:, 2:4], self.cv, self.dt, self.fut_steps)[:, None]   # (B,1,F,5)
        return traj, np.ones((hist.shape[0], 1), np.float32)


class OnnxPredictor(Predictor):
    """ONNX Runtime session on a ``quant.export`` export, built by
    ``edge.ort_session.make_session`` (``session_config``: CPU, threads from config;
    ``qdq_fusion``: ``SessionConfig``).

    ``batch_parts`` = k > 1: a call on B >= 2·``MIN_PART_TARGETS`` targets is split into
    min(k, B // MIN_PART_TARGETS) contiguous parts of the batch, run at the same time on the
    one session (ONNX Runtime's ``run`` is thread-safe and releases the GIL): the calling
    thread runs the first part, k - 1 worker threads the others, and the outputs are
    concatenated in batch order. Why not ONNX Runtime's own intra-op threads: the graphs'
    ops are small (an unrolled GRU step is a (3B, 64) x (64, 192) Gemm and a few element-wise
    ops on (3B, 64)), so splitting each op over threads costs more in hand-over than it saves
    (measured: 2 intra-op threads no faster than 1), while a batch part is ~1-4 ms of
    independent work: calls back to back on 2 cores, 24 targets 3.05 -> 2.17 ms, 64 targets
    7.7 -> 5.0 ms. In a loop paced at 10-20 frames/s on this VM two parts were *slower* (24
    targets 3.4 -> 5.4 ms): a core idle between frames runs the next call cold (README,
    "Runtime speed"). Hence ``ModelConfig.batch_parts`` defaults to 1.
    Every target's output depends only on its own rows (and, for a scene-level graph, on the
    agents its nodes name), so a part gives the same values as the whole call up to the
    summation order inside ONNX Runtime's kernels (tested). A scene-level part takes only
    the agents its ``node_agent`` rows name (``np.unique``), so no agent is encoded twice in
    one part. A deadline (``deadline_s``) applies to every part (one shared ``RunOptions``)."""

    def __init__(self, path, intra_op_threads: int = 1, inter_op_threads: int = 1,
                 expected_sha256: str | None = None, qdq_fusion: bool = False, batch_parts: int = 1,
                 protocol: Protocol = PAPER):
        if int(batch_parts) < 1:
            raise ConfigError(f"batch_parts={batch_parts!r}: must be >= 1")
        self.batch_parts = int(batch_parts)
        self._pool = None                        # ThreadPoolExecutor of batch_parts - 1 workers, made on first split
        self.path = Path(path)
        self.sha256, self.sha256_checked = verify_model_file(self.path, expected_sha256)
        self.session_config = SessionConfig(intra_op_threads=intra_op_threads, inter_op_threads=inter_op_threads,
                                            qdq_fusion=qdq_fusion)
        try:
            self.session = make_session(self.path, self.session_config)
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ModelLoadError(f"{self.path}: ONNX Runtime cannot load the model (sha256 {self.sha256}): "
                                 f"{type(exc).__name__}: {exc}") from exc
        names = tuple(i.name for i in self.session.get_inputs())
        self.is_scene = set(names) == set(SCENE_INPUT_NAMES)
        self.input_names = SCENE_INPUT_NAMES if self.is_scene else INPUT_NAMES
        if set(names) != set(self.input_names):
            raise ModelLoadError(f"{self.path}: model inputs {names}, expected {INPUT_NAMES} (windows) or "
                                 f"{SCENE_INPUT_NAMES} (scene-level)")
        outs = [o.name for o in self.session.get_outputs()]
        for need in ("traj", "mode_logp"):
            if need not in outs:
                raise ModelLoadError(f"{self.path}: model has no output {need!r} (outputs {outs})")
        self._outputs = ["traj", "mode_logp"] + (["mode_index"] if "mode_index" in outs else [])
        meta = self.session.get_modelmeta().custom_metadata_map
        self.criteria = meta.get(CRITERIA_METADATA_KEY, "centrality")   # graphs from before the key: centrality
        if self.criteria not in CRITERIA:
            raise ModelLoadError(f"{self.path}: metadata {CRITERIA_METADATA_KEY}={self.criteria!r}; known: {sorted(CRITERIA)}")
        shapes = {i.name: i.shape for i in self.session.get_inputs()}
        out_shapes = {o.name: o.shape for o in self.session.get_outputs()}
        self.protocol = protocol
        self.model_protocol = check_graph_protocol(self.path, shapes, out_shapes, meta, protocol)
        self.n_nodes = shapes["node_mask"][1] if isinstance(shapes["node_mask"][1], int) else None
        self.hist_steps = shapes["polar"][1] if isinstance(shapes["polar"][1], int) else None
        k = out_shapes["traj"][1]
        self.n_modes = k if isinstance(k, int) else protocol.n_modes
        self._watchdog = None                    # edge.watchdog.CallWatchdog, made on the first deadline
        self._types = {i.name: (np.bool_ if i.type == "tensor(bool)" else np.int64 if i.type == "tensor(int64)"
                                else np.float32) for i in self.session.get_inputs()}

    def predict(self, inputs, deadline_s=None):
        if self.is_scene and "agent_hist" not in inputs:
            inputs = scene_from_windows(inputs)
        feed = {name: np.ascontiguousarray(np.asarray(inputs[name]), dtype=self._types[name])
                for name in self.input_names}
        n = feed["node_mask"].shape[1]
        if self.n_nodes is not None and n != self.n_nodes:
            raise ConfigError(f"{self.path}: the model takes {self.n_nodes} nodes per window, got {n} "
                              f"(set budget.max_neighbors = {self.n_nodes - 1})")
        ro = None
        if deadline_s is not None:
            if self._watchdog is None:
                from .watchdog import CallWatchdog

                self._watchdog = CallWatchdog()
            ro = self._watchdog.arm(deadline_s)
        t0 = time.perf_counter()
        try:
            res = self._run_parts(feed, ro)
        except Exception as exc:  # onnxruntime raises its own exception types
            if ro is not None and self._watchdog.disarm():
                raise ModelCallAborted(f"{self.path}: model call on a batch of {_batch_desc(feed)} aborted at "
                                       f"its deadline after {(time.perf_counter() - t0) * 1e3:.2f} ms") from exc
            raise InferenceError(f"{self.path}: inference failed on a batch of {_batch_desc(feed)}: "
                                 f"{type(exc).__name__}: {exc}") from exc
        if ro is not None:
            self._watchdog.disarm()
        traj, logp = res[0], res[1]
        if not (np.isfinite(traj).all() and np.isfinite(logp).all()):
            raise InferenceError(f"{self.path}: the model returned non-finite values for a batch of "
                                 f"{_batch_desc(feed)}")
        probs = np.exp(logp.astype(np.float64))
        probs /= probs.sum(axis=1, keepdims=True)
        if len(res) > 2:                         # decode_modes < 9: the graph's k most probable modes
            probs = np.take_along_axis(probs, res[2].astype(np.int64), axis=1)
        return traj.astype(np.float32, copy=False), probs.astype(np.float32)

    def _run(self, feed, ro):
        return self.session.run(self._outputs, feed, ro)

    def _run_parts(self, feed: dict[str, np.ndarray], ro) -> list[np.ndarray]:
        """The outputs of one call on ``feed``, its batch split into parts (class docstring)."""
        b = feed["node_mask"].shape[0]
        k = min(self.batch_parts, b // MIN_PART_TARGETS)
        if k < 2:
            return self._run(feed, ro)
        if self._pool is None:
            self._pool = ThreadPoolExecutor(self.batch_parts - 1, thread_name_prefix="hit-edge-batch-part")
        bounds = np.linspace(0, b, k + 1).round().astype(int)
        parts = [self._part_feed(feed, lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:])]
        futures = [self._pool.submit(self._run, part, ro) for part in parts[1:]]
        try:
            first = self._run(parts[0], ro)
        except BaseException:
            wait(futures)                        # never leave a part running on a call that has ended
            raise
        results = [first] + [f.result() for f in futures]   # re-raises a worker's exception
        return [np.concatenate([r[i] for r in results], axis=0) for i in range(len(results[0]))]

    def _part_feed(self, feed: dict[str, np.ndarray], lo: int, hi: int) -> dict[str, np.ndarray]:
        """Targets ``lo:hi`` of ``feed``; a scene-level feed keeps only the agents they name
        (``node_agent`` renumbered into that subset)."""
        part = {name: (a if name in ("agent_hist", "agent_mask") else a[lo:hi]) for name, a in feed.items()}
        if self.is_scene:
            rows, inverse = np.unique(part["node_agent"], return_inverse=True)
            part["node_agent"] = inverse.reshape(part["node_agent"].shape).astype(np.int64)
            part["agent_hist"] = feed["agent_hist"][rows]
            part["agent_mask"] = feed["agent_mask"][rows]
        return part


def _batch_desc(feed: dict[str, np.ndarray]) -> str:
    """"B targets x N nodes" of a model feed (for messages)."""
    b, n = feed["node_mask"].shape
    extra = f" ({feed['agent_hist'].shape[0]} agents)" if "agent_hist" in feed else ""
    return f"{b} targets x {n} nodes{extra}"


def make_predictor(model_cfg, cv: CVConfig, dt: float = PAPER.dt_s, protocol: Protocol | None = None) -> Predictor:
    """The predictor a ``ModelConfig`` names. ``protocol``: the runtime's (``GridConfig.protocol``);
    None: ``PAPER`` with the step ``dt``. An ONNX model made for another is refused (``ModelLoadError``)."""
    if model_cfg.kind == "onnx":
        return OnnxPredictor(model_cfg.onnx_path, model_cfg.intra_op_threads, model_cfg.inter_op_threads,
                             qdq_fusion=model_cfg.qdq_fusion, batch_parts=model_cfg.batch_parts,
                             protocol=protocol or replace(PAPER, dt_s=dt))
    if model_cfg.kind == "cv":
        return CVPredictor(cv, dt)
    raise ConfigError(f"unknown predictor kind {model_cfg.kind!r}")
