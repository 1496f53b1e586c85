"""One frame in, one prediction frame and its diagnostics out: buffers -> featurizer -> predictor.

``EdgeRuntime.process(frame)`` (single-threaded; ``edge.loop`` drives it):

1. *Validate* (``edge.sanitize``): a frame whose time is duplicated, out of order or extreme
   is wholly ``invalid[reason]``; a clock jump is answered by constant velocity and not
   ingested until confirmed (then every track restarts, ``stats["clock reset"]``); objects with a non-finite or implausible x, y, vx, vy or
   acceleration are ``invalid[reason]``; a non-finite ax / ay alone is taken as 0
   (``stats["acceleration missing"]``). The other objects of the frame go on.
2. *Capacity*: past ``budget.max_objects`` the farthest objects (from ``reference_xy``) are
   ``shed["object capacity"]``: they are neither tracked nor predicted.
3. *Resample* (``edge.buffers``) onto the grid of ``grid.phases`` (P) interleaved 5 Hz
   phases; every tick the frame finalises is one ``StreamingFeaturizer.step`` of that tick's
   phase (one featurizer per phase, each seeing a 5 Hz stream) over the track instances
   present at that tick (the featurizer is keyed by instance key, so restarts and id reuse
   start fresh).
4. *Targets*: the nearest ``budget.max_targets`` objects are answered, the rest
   ``shed["target budget"]``. Neighbours past K per target are counted (summed over targets)
   in ``shed["neighbour budget"]`` -- those objects may still be targets themselves.
5. *Predict*: each target belongs to the phase ``key mod P`` of its track instance key (keys
   are handed out in order, so the phases share the targets about evenly). A target present
   at all T ticks of the window ending at its phase's newest tick gets
   the model (``edge.assemble``: the featurizer's node set, the buffers' history, the numpy
   twin of ``hit.model.model_inputs``; the node axis trimmed to the nodes present when the
   model allows it; for a scene-level graph, ``scene_inputs``: every agent of the batch's
   windows once, so each history is encoded once per tick however many windows hold it),
   anchored at that tick (``t_obj`` = tick time, which
   is at most one grid step before the frame time). A model prediction is computed once per
   tick of its phase and reused by later frames before that phase's next tick (10 Hz input,
   P = 2: each frame predicts the targets of the phase it ticked; P = 1: every other frame
   predicts all of them). One model call per phase that needs one.
   Any other target (too little history, not on the newest tick) gets constant velocity
   from its latest raw sample (``t_obj`` = that sample's time), flagged ``cv_fallback``.
   Output points are translated back to the source frame; modes are sorted by probability,
   cut at ``model.max_modes`` and ``model.min_prob`` (the most probable mode is kept).

If the featurizer's capacity is exceeded (more track instances within T ticks than
``max_objects``, possible only with heavy id churn) it is restarted, counted in
``stats["featurizer reset: capacity"]``.

Overload policy (``edge.overload``, on when ``budget.frame_budget_ms`` is set): after step 4
the runtime predicts the frame's cost from a learnt linear model of the model call; if it
exceeds ``overload_margin * frame_budget_ms`` only the nearest affordable targets get the
model, the farthest get constant velocity, counted in ``shed["overload: cv fallback"]``
(they are still predicted, so the invariant below is unchanged). The model then runs in
chunks, nearest first -- at least ``budget.overload_chunk`` targets, more while one call is
predicted to fit in half of the planned time left (``_chunk_size``) -- re-planning from the
measured time before each chunk, so a slow chunk (a throttled CPU) moves more targets to CV
instead of overrunning the budget. With ``budget.abort_margin`` every call has a deadline
(``edge.watchdog``): a call still running ``abort_margin * frame_budget_ms`` after the frame
was received is aborted, its targets and the rest get constant velocity, counted in
``shed["overload: model call aborted"]`` (and ``stats["model calls aborted"]``).

Stage timings: after each ``process`` call ``last_stages`` holds the wall time, ms, of
"buffering" (validation, capacity, resampling), "featurize" (featurizer steps), "infer"
(target selection, window assembly, the model call) and "output" (constant velocity and
packing the answer); after ``ingest`` ``last_ingest_ms`` holds that frame's total.

Invariant (tested): ``received == predicted + shed["object capacity"] + shed["target
budget"] + sum(invalid)``.
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from featurizer.config import FeaturizerConfig
from featurizer.streaming import StreamFrame, StreamingFeaturizer
from hit.errors import BudgetExceeded, ConfigError, DataFormatError
from transports.frames import (DT_S, HORIZON, MAX_MODES, N_FIELDS, Diagnostics, PredictionFrame, TrackFrame,
                              hand_over)

from .assemble import model_inputs_np, nearest_first, translate_to_target
from .buffers import IngestResult, TrackBuffers
from .config import EdgeConfig
from .cv import cv_points
from .overload import ABORT_REASON, OVERLOAD_REASON, CostModel, plan
from .predictor import CVPredictor, ModelCallAborted, Predictor, make_predictor, note_inference_failure
from .sanitize import CV_ONLY, REJECT, RESET, FrameSanitizer, stack_within_limits


@dataclass
class Phase:
    """One grid phase's state: its featurizer, the StreamFrame of its newest tick (``feat``,
    ``row``: instance key -> row of it, ``tick``) and the model predictions made on that tick
    (``cache``: key -> (probs (M,) float32, points (M, F, 5) float32), source frame)."""

    featurizer: StreamingFeaturizer
    feat: StreamFrame | None = None
    row: dict[int, int] = field(default_factory=dict)
    tick: int | None = None
    cache: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)


class EdgeRuntime:
    """The per-frame pipeline (see the module docstring). Not thread-safe: one caller."""

    def __init__(self, cfg: EdgeConfig | None = None, predictor: Predictor | None = None,
                 featurizer_cfg: FeaturizerConfig | None = None):
        self.cfg = cfg = cfg or EdgeConfig()
        if abs(cfg.grid.dt - DT_S) > 1e-12:
            raise ConfigError(f"grid.dt={cfg.grid.dt} s: the prediction frame format fixes {DT_S} s")
        self.predictor = predictor if predictor is not None else make_predictor(cfg.model, cfg.cv, cfg.grid.dt,
                                                                                  cfg.grid.protocol)
        # the behavior inputs are computed with the criteria the model was trained on (its graph says)
        crit = getattr(self.predictor, "criteria", "centrality")
        if featurizer_cfg is not None and featurizer_cfg.criteria != crit:
            raise ConfigError(f"featurizer criteria={featurizer_cfg.criteria!r}, but the model was trained on "
                              f"{crit!r} criteria (its ONNX metadata)")
        fcfg = featurizer_cfg or FeaturizerConfig(criteria=crit)
        self.featurizer_cfg = FeaturizerConfig(**{**vars(fcfg), "hist_steps": cfg.grid.hist_steps,
                                                  "max_neighbors": cfg.budget.max_neighbors,
                                                  "dt": cfg.grid.dt, "stream_capacity": cfg.budget.max_objects})
        if self.predictor.n_nodes is not None and self.predictor.n_nodes != cfg.budget.n_nodes:
            raise ConfigError(f"the model takes {self.predictor.n_nodes} nodes per window but budget.max_neighbors="
                              f"{cfg.budget.max_neighbors} gives {cfg.budget.n_nodes}; set max_neighbors = "
                              f"{self.predictor.n_nodes - 1}")
        self.use_model = not isinstance(self.predictor, CVPredictor)
        self.buffers = TrackBuffers(cfg.grid, capacity=2 * cfg.budget.max_objects)
        self.phases = self._new_phases()
        self.stats: Counter = Counter()
        self.sanitizer = FrameSanitizer(cfg.sanitize)   # frame-time gate and object checks (edge.sanitize)
        self._last_start: float | None = None
        self.cost = CostModel()                  # the overload policy's cost model (edge.overload)
        self.last_stages: dict[str, float] = {}  # ms per stage of the last processed frame
        self.last_ingest_ms = 0.0
        self.warmed = False                      # warmup() has run

    def warmup(self) -> None:
        """Compile the featurizer kernels (numba cache) and run the predictor once, on
        throw-away state, so no frame pays for it."""
        small = FeaturizerConfig(**{**vars(self.featurizer_cfg), "stream_capacity": 4})
        f = StreamingFeaturizer(small, n_threads=self.cfg.loop.featurizer_threads)
        st = np.zeros((2, 6))
        st[1, 1] = 5.0
        for k in range(3):
            st[:, 1] += 2.0
            f.step(np.array([1, 2]), st)
        # the buffers' and the object checks' numba kernels: a first call loads each from the numba
        # cache (~10 ms: the budget harness saw it as frame 0's buffering stage)
        buf = TrackBuffers(self.cfg.grid, capacity=4)
        for k in range(3):
            buf.ingest(1.0 + k * buf.step_s, np.array([1, 2]), st)
        buf.agent_history(np.array([0, -1]), buf.last_tick, (0.0, 0.0))
        stack_within_limits(*np.zeros((6, 2)), 1.0, 1.0, 1.0)
        self.predictor.warmup(self.cfg.budget.n_nodes, self.cfg.grid.hist_steps)
        if self.use_model and self.cfg.budget.frame_budget_ms is not None:
            self._calibrate_cost()
            if self.cfg.budget.abort_margin is not None:    # start edge.watchdog's thread now, not in a frame
                n = self.predictor.n_nodes or self.cfg.budget.n_nodes
                self.predictor.predict(self.predictor.zero_inputs(2, n, self.cfg.grid.hist_steps),
                                       time.perf_counter() + 60.0)
        self.warmed = True

    def _calibrate_cost(self, sizes: tuple[int, ...] = (4, 16, 32, 64), reps: int = 3) -> None:
        """Time the model on zero batches of ``sizes`` targets x all nodes (one untimed call, then
        the fastest of ``reps``: the least disturbed by other work) to give the overload policy's
        cost model its shape on this machine. No batch of 1: under a CPU quota with a short
        period a call shorter than the period's budget runs unthrottled while longer ones are
        slowed, which bends the line (intercept ~0, slope doubled; seen under the 2 ms real-time
        budget of ``2core-50pct``)."""
        n, t = self.predictor.n_nodes or self.cfg.budget.n_nodes, self.cfg.grid.hist_steps
        samples = []
        for b in sizes:
            inputs = self.predictor.zero_inputs(b, n, t, all_present=True)
            self.predictor.predict(inputs)
            times = []
            for _ in range(reps):
                t0 = time.perf_counter()
                self.predictor.predict(inputs)
                times.append((time.perf_counter() - t0) * 1e3)
            samples.append((b, min(times)))
        self.cost.calibrate(samples)

    # ---- the pipeline -------------------------------------------------------------------------
    def admit(self, frame: TrackFrame, now: float) -> str | None:
        """The source checks before any work (``edge.sanitize.SourceGate``: allow-list,
        quarantine, rate limit) for ``frame`` received at ``now`` (s, monotonic clock): None
        when it may go on, else why it is dropped (counted in ``stats``)."""
        return self.sanitizer.admit(frame, now, self.stats)

    def process(self, frame: TrackFrame, t_start: float | None = None,
                now: float | None = None) -> tuple[PredictionFrame, Diagnostics]:
        """Answer ``frame``. ``t_start``: ``time.perf_counter()`` when it was received (for
        ``processing_time_ms``; default now); ``now``: the same instant on the loop's monotonic
        clock (the source quarantine's; default ``time.monotonic()``)."""
        t_start = time.perf_counter() if t_start is None else t_start
        shed: Counter = Counter()
        invalid: Counter = Counter()
        answered = self._answer(frame, shed, invalid, ingest_only=False, t_start=t_start, now=now)
        pred = answered
        t_end = time.perf_counter()
        cyc = 0.0 if self._last_start is None else (t_start - self._last_start) * 1e3
        self._last_start = t_start
        proc = (t_end - t_start) * 1e3
        diag = Diagnostics(node=self.cfg.loop.node, source=frame.source, seq=frame.seq, t=frame.t,
                           processing_time_ms=proc, cyclic_time_ms=cyc,
                           is_processing_in_time=proc <= self.cfg.loop.deadline_ms,
                           received=len(frame), predicted=len(pred), shed=dict(shed), invalid=dict(invalid))
        self.stats["frames"] += 1
        return pred, diag

    def ingest(self, frame: TrackFrame, now: float | None = None) -> None:
        """Take ``frame`` into the buffers and the featurizer without answering it (a stale
        frame the loop skips: history must stay complete). ``now``: as for ``process``."""
        t0 = time.perf_counter()
        self._answer(frame, Counter(), Counter(), ingest_only=True, now=now)
        self.last_ingest_ms = (time.perf_counter() - t0) * 1e3
        self.stats["frames ingested only"] += 1

    def _states(self, frame: TrackFrame, invalid: Counter) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.sanitizer.objects(frame, invalid, self.stats)

    def _new_featurizer(self) -> StreamingFeaturizer:
        return StreamingFeaturizer(self.featurizer_cfg, n_threads=self.cfg.loop.featurizer_threads)

    def _new_phases(self) -> list[Phase]:
        return [Phase(self._new_featurizer()) for _ in range(self.buffers.phases)]

    @property
    def newest_phase(self) -> Phase | None:
        """The phase of the newest finalised tick (None before the first)."""
        k = self.buffers.last_tick
        return None if k is None else self.phases[self.buffers.phase_of(k)]

    def _restart_tracks(self) -> None:
        """Forget every track (a confirmed source clock jump, ``edge.sanitize``). The new buffers
        keep the old ones' restart counts, so ``buffers.restarts`` stays a whole-run count."""
        restarts = self.buffers.restarts
        self.buffers = TrackBuffers(self.cfg.grid, capacity=self.buffers.capacity)
        self.buffers.restarts.update(restarts)
        self.phases = self._new_phases()

    def _answer(self, frame: TrackFrame, shed: Counter, invalid: Counter, ingest_only: bool,
                t_start: float | None = None, now: float | None = None) -> PredictionFrame:
        """The pipeline of the module docstring for one frame: gate, admit and buffer the objects,
        step the featurizers, then (unless ``ingest_only``) pick the targets, run the model and
        pack the answer, timing each stage into ``stages`` (``last_stages``)."""
        t_start = time.perf_counter() if t_start is None else t_start
        stages = {"buffering": 0.0, "featurize": 0.0, "infer": 0.0, "output": 0.0}
        if not ingest_only:
            self.last_stages = stages
        gated = self._gate_frame(frame, shed, invalid, now)
        if gated is not None:
            return gated
        admitted = self._admit_objects(frame, shed, invalid)
        if admitted is None:
            return PredictionFrame.empty(frame.source, frame.t, frame.seq)
        ids, st, res = admitted
        t_mark = time.perf_counter()
        stages["buffering"] = (t_mark - t_start) * 1e3
        newest = self._featurize_ticks(res)
        if ingest_only:
            return PredictionFrame.empty(frame.source, frame.t, frame.seq)
        t_feat = time.perf_counter()
        stages["featurize"] = (t_feat - t_mark) * 1e3
        if newest is not None:            # the newest tick's count (one per frame whatever P is)
            shed_nb = int(newest.feat.features.n_shed.sum())
            if shed_nb:
                shed["neighbour budget"] += shed_nb
        targets, keys, slots = self._select_targets(st, res, shed)
        use_model, phase_idx = self._model_eligible(keys, slots)
        key_list = keys.tolist()
        self._predict_uncached(st, targets, keys, key_list, phase_idx, use_model, shed, t_start)
        t_out = time.perf_counter()
        stages["infer"] = (t_out - t_feat) * 1e3
        out = self._pack_answer(frame, ids[targets], slots, key_list, phase_idx, use_model)
        stages["output"] = (time.perf_counter() - t_out) * 1e3
        self.cost.observe_output(stages["output"])
        return out

    def _gate_frame(self, frame: TrackFrame, shed: Counter, invalid: Counter,
                    now: float | None = None) -> PredictionFrame | None:
        """The frame-time gate (``edge.sanitize``; with the source quarantine, ``live`` when the
        loop answers the newest frame): the answer of a frame that goes no further
        (rejected: empty; a clock-jump suspect: constant velocity), else None (after restarting
        every track on a confirmed clock jump)."""
        gate = self.sanitizer.frame_time(frame, invalid, self.stats, now, live=self.cfg.loop.answer == "newest")
        if gate == REJECT:
            return PredictionFrame.empty(frame.source, frame.t, frame.seq)
        if gate == CV_ONLY:                      # a clock-jump suspect: answered, not ingested
            return self.sanitizer.cv_answer(frame, invalid, shed, self.stats, self.cfg)
        if gate == RESET:
            self._restart_tracks()
        return None

    def _admit_objects(self, frame: TrackFrame, shed: Counter, invalid: Counter
                       ) -> tuple[np.ndarray, np.ndarray, IngestResult] | None:
        """The frame's valid objects, the nearest ``budget.max_objects`` of them (the rest
        ``shed["object capacity"]``), taken into the buffers: (ids (n,), states (n, 6) float64,
        the buffers' ingest result), or None when nothing was taken in (no valid object, or
        time not increasing: counted in ``invalid``)."""
        b = self.cfg.budget
        idx, ids, st = self._states(frame, invalid)
        if not len(idx):                         # no valid object: no state to take in (edge.sanitize)
            return None
        if len(idx) > b.max_objects:
            kept, lost = nearest_first(st[:, :2], b.reference_xy, b.max_objects)
            shed["object capacity"] += len(lost)
            kept = np.sort(kept)
            idx, ids, st = idx[kept], ids[kept], st[kept]
        try:
            res = self.buffers.ingest(frame.t, ids, st)
        except DataFormatError:
            invalid["time not increasing"] += len(idx)
            return None
        return ids, st, res

    def _featurize_ticks(self, res: IngestResult) -> Phase | None:
        """One featurizer step per grid tick the frame finalised (``res.ticks``), into its phase
        (restarted on ``BudgetExceeded``); returns the phase of the newest tick (None: no tick)."""
        if res.skipped_ticks:
            self.stats["silent ticks skipped"] += res.skipped_ticks
        newest = None
        for k in res.ticks.tolist():
            ph = self.phases[self.buffers.phase_of(k)]
            keys, states = self.buffers.tick_members(k)
            try:
                ph.feat = ph.featurizer.step(keys, states)
            except BudgetExceeded:
                # more track instances within T ticks than its capacity (heavy id churn):
                # start the featurizer afresh (its history is lost, counted) and step again
                self.stats["featurizer reset: capacity"] += 1
                ph.featurizer = self._new_featurizer()
                ph.feat = ph.featurizer.step(keys, states)
            ph.row = {key: i for i, key in enumerate(keys.tolist())}
            ph.tick = k
            ph.cache.clear()
            newest = ph
            self.stats["ticks"] += 1
        return newest

    def _select_targets(self, st: np.ndarray, res: IngestResult, shed: Counter) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The nearest ``budget.max_targets`` objects (the rest ``shed["target budget"]``), in
        input order: (rows of ``st`` (B,) int, their instance keys (B,), their buffer slots (B,))."""
        b = self.cfg.budget
        targets, lost = nearest_first(st[:, :2], b.reference_xy, b.max_targets)
        if len(lost):
            shed["target budget"] += len(lost)
        targets = np.sort(targets)                               # answer in input order
        return targets, res.keys[targets], res.slots[targets]

    def _model_eligible(self, keys: np.ndarray, slots: np.ndarray) -> tuple[np.ndarray, list[int]]:
        """Which targets get the model (none with a CV predictor): present at all T ticks of the
        window ending at their phase's newest tick and featurized on that tick: (use_model (B,)
        bool, each target's grid phase as a list of B ints)."""
        use_model = np.zeros(len(keys), bool)
        phase_of = keys % len(self.phases)                          # each target's grid phase
        phase_idx = phase_of.tolist()
        if self.use_model:
            for p, ph in enumerate(self.phases):
                sel = np.nonzero(phase_of == p)[0]
                if ph.tick is None or not sel.size:
                    continue
                full = self.buffers.present(slots[sel], ph.tick).all(axis=1)
                in_feat = np.array([k in ph.row for k in keys[sel].tolist()], bool)
                use_model[sel] = full & in_feat
        return use_model, phase_idx

    def _predict_uncached(self, st: np.ndarray, targets: np.ndarray, keys: np.ndarray, key_list: list[int],
                          phase_idx: list[int], use_model: np.ndarray, shed: Counter, t_start: float) -> None:
        """The model for the eligible targets without a prediction of their phase's tick yet
        (``st`` (n, 6) float64: every admitted object's state, x, y metres first; ``targets``
        the rows of the targets),
        under the overload policy; on an inference failure the targets left uncached get CV
        (``use_model`` cleared, ``edge.predictor``)."""
        need = [i for i in np.nonzero(use_model)[0].tolist() if key_list[i] not in self.phases[phase_idx[i]].cache]
        if need:
            try:
                self._run_model_budgeted(need, st[targets[need], :2], keys, use_model, shed, t_start)
            except Exception as exc:  # inference failure: targets left without a model answer get CV (edge.predictor)
                failed = [i for i in need if key_list[i] not in self.phases[phase_idx[i]].cache]
                use_model[failed] = False
                note_inference_failure(exc, len(failed), shed, self.stats)

    def _pack_answer(self, frame: TrackFrame, track_id: np.ndarray, slots: np.ndarray, key_list: list[int],
                     phase_idx: list[int], use_model: np.ndarray) -> PredictionFrame:
        """The prediction frame for the B targets: the cached model predictions (anchored at
        their phase's tick) and constant velocity for the rest (``cv_fallback``), as probs
        (B, M) float32 and points (B, M, F, 5) float32, source frame."""
        n = len(key_list)
        probs = np.zeros((n, MAX_MODES), np.float32)
        points = np.zeros((n, MAX_MODES, HORIZON, N_FIELDS), np.float32)
        n_modes = np.zeros(n, np.int64)
        t_obj = np.full(n, frame.t, np.float64)
        cv_idx = np.nonzero(~use_model)[0]
        tick_t = [None if ph.tick is None else float(self.buffers.tick_time(ph.tick)) for ph in self.phases]
        for i in np.nonzero(use_model)[0].tolist():
            p, q = self.phases[phase_idx[i]].cache[key_list[i]]
            m = p.shape[0]
            probs[i, :m], points[i, :m], n_modes[i] = p, q, m
            t_obj[i] = tick_t[phase_idx[i]]
        if cv_idx.size:
            s = self.buffers.last_state[slots[cv_idx]]
            points[cv_idx, 0] = cv_points(s[:, 0:2], s[:, 2:4], self.cfg.cv, self.cfg.grid.dt, HORIZON)
            probs[cv_idx, 0] = 1.0
            n_modes[cv_idx] = 1
            t_obj[cv_idx] = self.buffers.last_t[slots[cv_idx]]
        self.stats["model predictions"] += int(use_model.sum())
        self.stats["cv predictions"] += int(cv_idx.size)
        # the arrays are this frame's own: handed over read-only, the frame keeps them without copies
        return PredictionFrame(frame.source, frame.t, frame.seq, n_modes=n_modes, **hand_over(
            track_id=track_id, t_obj=t_obj, cv_fallback=~use_model, probs=probs, points=points))

    def _run_model_budgeted(self, need: list[int], xy: np.ndarray, keys: np.ndarray, use_model: np.ndarray,
                            shed: Counter, t_start: float) -> None:
        """The model for targets ``need`` (indices into ``keys``; ``xy`` (len(need), 2) metres their
        positions), under the overload policy: nearest first, in chunks (``_chunk_size``);
        before each chunk the frame's cost is re-predicted from the
        time actually spent, and the targets that no longer fit (the farthest) get CV
        (``use_model`` cleared, counted in ``shed``). Without a frame budget: one call."""
        b = self.cfg.budget
        if b.frame_budget_ms is None:
            t_m = time.perf_counter()
            self._run_model(keys[need])
            self.cost.observe(len(need), (time.perf_counter() - t_m) * 1e3)
            return
        d2 = (xy[:, 0] - b.reference_xy[0]) ** 2 + (xy[:, 1] - b.reference_xy[1]) ** 2
        order = [need[j] for j in np.argsort(d2, kind="stable").tolist()]      # nearest first
        deadline = None if b.abort_margin is None else t_start + b.abort_margin * b.frame_budget_ms / 1e3
        done, aborted = 0, 0
        while done < len(order):
            n_ok = plan(len(order) - done, b.frame_budget_ms, b.overload_margin,
                        (time.perf_counter() - t_start) * 1e3, self.cost)
            if n_ok <= 0:
                break
            take = sorted(order[done:done + min(n_ok, self._chunk_size(t_start))])
            t_m = time.perf_counter()
            try:
                self._run_model(keys[take], deadline)
            except ModelCallAborted:
                aborted = len(take)
                self.stats["model calls aborted"] += 1
            self.cost.observe(len(take), (time.perf_counter() - t_m) * 1e3)
            done += len(take)
            if aborted:
                break
        if done == 0:
            self.cost.forget()           # no sample this frame: drift back to the calibration
        if aborted:
            lost = order[done - aborted:done]
            use_model[lost] = False
            shed[ABORT_REASON] += aborted
            self.stats[ABORT_REASON] += aborted
        far = order[done:]
        if far:
            use_model[far] = False
            shed[OVERLOAD_REASON] += len(far)
            self.stats[OVERLOAD_REASON] += len(far)

    def _chunk_size(self, t_start: float) -> int:
        """Targets in the next model call under a frame budget: at least ``budget.overload_chunk``,
        more while one call is predicted to take at most half of the frame's planned time left
        (``overload_margin * frame_budget_ms`` - elapsed - output) -- or all of it when calls
        have a deadline (``budget.abort_margin``: the watchdog bounds a slow call). Few large
        calls when there is time (each call has a fixed cost: ~1 ms here, so 16 calls of 4 cost
        twice one call of 64); without a deadline short ones near the end, so a call that runs
        slow (a throttled CPU) overruns by little. On the half-speed cores of the budget
        harness a call costs ~5.5 ms whatever its size (1-8 targets), more than half of what a
        frame has left, so the half rule kept every call at the minimum chunk."""
        b = self.cfg.budget
        left = b.overload_margin * b.frame_budget_ms - (time.perf_counter() - t_start) * 1e3 - self.cost.output_ms
        share = 1.0 if b.abort_margin is not None else 0.5
        return max(b.overload_chunk, self.cost.affordable(share * left))

    def phase_of_keys(self, keys: np.ndarray) -> Phase:
        """The one grid phase of targets ``keys`` (``ConfigError`` if they span several)."""
        p = np.unique(np.asarray(keys, np.int64) % len(self.phases))
        if p.size != 1:
            raise ConfigError(f"the targets of one model call must share a grid phase, got phases {p.tolist()}")
        return self.phases[int(p[0])]

    def _node_keys(self, keys: np.ndarray, trim: bool | None, ph: Phase) -> tuple[np.ndarray, dict]:
        """Node instance keys (B,N') (-1 absent; N' = N, or trimmed after
        the last node present in any window of the batch) and the window features of targets
        ``keys`` at phase ``ph``'s newest tick. Trimming is exact: absent nodes contribute nothing to HiT
        and the ONNX exports have a dynamic node axis. Default: trim when the predictor takes
        any node count."""
        if trim is None:
            trim = self.predictor.n_nodes is None
        rows = np.array([ph.row[int(k)] for k in keys], np.int64)
        node_keys = ph.feat.node_ids[rows]                                      # (B,N) keys, -1 absent
        n_keep = node_keys.shape[1]
        if trim:
            used = np.nonzero((node_keys >= 0).any(axis=0))[0]
            n_keep = int(used[-1]) + 1 if used.size else 1
            node_keys = node_keys[:, :n_keep]
        f = ph.feat.features
        feats = {"polar": f.polar[rows, :, :n_keep], "bie": f.bie[rows, :, :n_keep],
                 "bfe": f.bfe[rows, :, :n_keep], "H": f.H[rows, :n_keep]}
        return node_keys, feats

    def window_inputs(self, keys: np.ndarray, trim: bool | None = None) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Model inputs for targets (instance ``keys``, all of one grid phase) at their phase's
        newest tick: (inputs of ``model_inputs_np``, origin (B, 2) float64 metres = each target
        at t0, source frame). trim: see ``_node_keys``."""
        ph = self.phase_of_keys(keys)
        node_keys, feats = self._node_keys(keys, trim, ph)
        node_slots = self.buffers.slots_of_keys(node_keys.ravel().tolist()).reshape(node_keys.shape)   # -1 absent
        hist, mask = self.buffers.history(node_slots, ph.tick)
        hist, origin = translate_to_target(hist, mask)
        return model_inputs_np({"hist": hist, "hist_mask": mask}, feats), origin

    def scene_inputs(self, keys: np.ndarray, trim: bool | None = None) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """Inputs of a scene-level graph (``SCENE_INPUT_NAMES``) for targets ``keys`` (all of one
        grid phase) at their phase's newest tick -- every agent that is a target or a node of one appears **once** in
        ``agent_hist (A,T,6) float32`` -- and the origin (B, 2) float64 metres (each target at
        t0, source frame; the graph's μ are relative to it). ``agent_hist`` is translated by
        the first target's t0 position (float64 subtraction, then float32: source frames may
        have large coordinates; the model is translation-invariant). trim: see ``_node_keys``."""
        ph = self.phase_of_keys(keys)
        node_keys, feats = self._node_keys(keys, trim, ph)
        present = node_keys >= 0
        uniq, inv = np.unique(node_keys[present], return_inverse=True)
        node_agent = np.zeros(node_keys.shape, np.int64)
        node_agent[present] = inv
        slots = self.buffers.slots_of_keys(uniq.tolist())
        origin, at_t0 = self.buffers.positions_at(slots[node_agent[:, 0]], ph.tick)   # (B,2) float64, (B,)
        if not at_t0.all():
            raise ConfigError("scene_inputs: every target must be present at t0")
        agent_hist, mask = self.buffers.agent_history(slots, ph.tick, origin[0])      # (A,T,6) f32, (A,T)
        node_mask = present & mask[node_agent, -1]
        inputs = {"agent_hist": agent_hist, "agent_mask": mask,
                  "node_agent": node_agent, "node_mask": node_mask,
                  **{k: np.ascontiguousarray(v, dtype=np.float32) for k, v in feats.items()}}
        return inputs, origin

    def _run_model(self, keys: np.ndarray, deadline_s: float | None = None) -> None:
        """The model for targets ``keys``: one call per grid phase among them (usually one), the
        answers into that phase's ``cache``. A failing call does not cost the other phases theirs:
        they run, then the first error is raised (the caller gives CV to what is left uncached);
        an aborted call (``ModelCallAborted``: the frame's deadline has passed) stops at once."""
        phase_idx = keys % len(self.phases)
        error = None
        for p in np.unique(phase_idx).tolist():
            try:
                self._run_model_phase(keys[phase_idx == p], self.phases[p], deadline_s)
            except ModelCallAborted:
                raise
            except Exception as exc:  # noqa: BLE001 - re-raised below, after the other phases
                error = error or exc
        if error is not None:
            raise error

    def _run_model_phase(self, keys: np.ndarray, ph: Phase, deadline_s: float | None) -> None:
        inputs, origin = (self.scene_inputs if self.predictor.is_scene else self.window_inputs)(keys)
        if deadline_s is None:
            traj, probs = self.predictor.predict(inputs)
        else:
            traj, probs = self.predictor.predict(inputs, deadline_s)
        mc = self.cfg.model
        order = np.argsort(-probs, axis=1, kind="stable")[:, :mc.max_modes]      # most probable first
        rows = np.arange(order.shape[0])[:, None]
        p = probs[rows, order].astype(np.float32)                                # (B,k)
        sel = traj[rows, order].astype(np.float64)                               # (B,k,F,5)
        sel[..., 0:2] += origin[:, None, None, :]
        sel = sel.astype(np.float32)
        n_keep = 1 + (p[:, 1:] >= mc.min_prob).sum(axis=1)    # p is sorted: the kept modes are a prefix
        for b, key in enumerate(keys.tolist()):
            m = int(n_keep[b])
            ph.cache[int(key)] = (p[b, :m], sel[b, :m])
        self.stats["model batches"] += 1
