"""The streaming loop: source -> ``EdgeRuntime`` -> sink, never blocked by a slow consumer.

``StreamingLoop(source, sink, runtime)`` owns one publisher thread (like python-can's
``Notifier``: it keeps the thread's exception and re-raises it from ``run``/``stop``):

- The loop thread receives a frame, then takes whatever else has *already* arrived
  (``recv(timeout=0)``). Each received frame first passes the source checks
  (``EdgeRuntime.admit``, ``edge.sanitize.SourceGate``: allow-list, quarantine, per-source
  rate limit); a dropped frame costs no further work and is counted by reason in
  ``stats["frames dropped: unknown source" | "...: source quarantined" | "...: source rate
  limit"]``. With ``answer="newest"`` (live sources) every waiting frame of a source but its
  newest is ingested into the buffers (history stays complete) and not answered, counted in
  ``stats["stale frames dropped"]``; each source's newest is answered (frames in arrival
  order), so frames of another source never make a source's frame stale. With
  ``answer="every"`` (replays as fast as possible) each frame is answered.
- Answers (a ``PredictionFrame`` and its ``Diagnostics``) go to a bounded queue
  (``loop.publish_queue``) read by the publisher thread, which calls ``sink.send``. When the
  queue is full the *oldest* answer is dropped (``stats["answers dropped: sink slow"]``), so
  a slow sink never stalls processing. With ``publish_full="wait"`` (offline replays) the loop
  waits for room instead and nothing is dropped.
- ``processing_time_ms`` runs from the moment the frame was received to the moment its
  answer is queued for publishing; ``cyclic_time_ms`` is the time between the starts of two
  answered frames.

``run()`` blocks until the source is exhausted, ``idle_timeout_s`` passes without a frame
(counted from the first frame: waiting for a first frame is normal for a live source),
``max_frames`` frames are answered, or ``stop()`` is called from another thread;
``start()`` / ``stop()`` run it in a background thread instead. Both return / keep
``stats`` (a Counter), ``diagnostics`` (the last ``keep_diagnostics`` of them: a ``Diagnostics``
is ~0.5 kB, so an hour at 10 Hz would hold ~17 MB) and ``processing_ms`` (every answered frame's
``processing_time_ms``, float32: 4 bytes a frame, for whole-run percentiles).
"""
from __future__ import annotations

import gc
import sys
import threading
from array import array
import time
from collections import Counter, deque

from hit.errors import HitEdgeError
from transports.base import Sink, Source

from .runtime import EdgeRuntime


class _Publisher:
    """A thread sending queued answers to ``sink``; keeps its failure."""

    def __init__(self, sink: Sink, maxsize: int, stats: Counter, wait: bool = False):
        self.sink, self.maxsize, self.stats, self.wait = sink, maxsize, stats, wait
        self._items: deque = deque()
        self._cond = threading.Condition()
        self._stop = False
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="hit-edge-publisher", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def put(self, items: tuple) -> None:
        with self._cond:
            while self.wait and len(self._items) >= self.maxsize and self.error is None \
                    and self._thread.is_alive():
                self._cond.wait(0.1)
            if len(self._items) >= self.maxsize:
                self._items.popleft()
                self.stats["answers dropped: sink slow"] += 1
            self._items.append(items)
            self._cond.notify()

    def _run(self) -> None:
        try:
            while True:
                with self._cond:
                    while not self._items and not self._stop:
                        self._cond.wait(0.5)
                    if not self._items and self._stop:
                        return
                    items = self._items.popleft()
                    self._cond.notify_all()
                for frame in items:
                    self.sink.send(frame)
                self.stats["answers published"] += 1
        except BaseException as exc:  # kept and re-raised by the loop
            self.error = exc

    def close(self, timeout: float = 5.0) -> None:
        """Flush what is queued, then stop."""
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(timeout)
        if self._thread.is_alive():
            self.stats["publisher did not stop"] += 1


def freeze_heap() -> bool:
    """``LoopConfig.gc_freeze``: one full garbage collection, then every object alive moves to
    Python's permanent generation (``gc.freeze``), so no later full collection walks the warm
    heap. False (and nothing done) if objects were frozen already: whoever froze them unfreezes."""
    if gc.get_freeze_count():
        return False
    gc.collect()
    gc.freeze()
    return True


class StreamingLoop:
    """See the module docstring. ``source`` and ``sink`` must be open; ``send_diagnostics``:
    also publish each frame's ``Diagnostics`` (after its prediction frame); ``clock``: the
    monotonic clock (s) of receive times for the source checks (rate limit, quarantine), read
    once per received frame (tests pass a simulated one)."""

    def __init__(self, source: Source, sink: Sink, runtime: EdgeRuntime, *, max_frames: int | None = None,
                 send_diagnostics: bool = True, keep_diagnostics: int = 1_000, on_answer=None,
                 clock=time.monotonic):
        self.source, self.sink, self.runtime = source, sink, runtime
        self.clock = clock                     # receive times for the source checks (s, monotonic)
        self.cfg = runtime.cfg.loop
        self.max_frames = max_frames
        self.send_diagnostics = send_diagnostics
        self.on_answer = on_answer
        self.stats: Counter = Counter()
        self.diagnostics: deque = deque(maxlen=keep_diagnostics)
        self.processing_ms = array("f")
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    # ---- control ------------------------------------------------------------------------------
    def start(self) -> "StreamingLoop":
        """Run in a background thread; ``stop()`` ends it and re-raises its failure."""
        if self._thread is not None:
            raise HitEdgeError("StreamingLoop already started")

        def target():
            try:
                self.run()
            except BaseException as exc:
                self._error = exc

        self._thread = threading.Thread(target=target, name="hit-edge-loop", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 10.0) -> Counter:
        """Ask the loop to stop, wait for it, re-raise a worker's failure; returns stats."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        if self._error is not None:
            raise self._error
        return self.stats

    def join(self, timeout: float | None = None) -> bool:
        """Wait for a started loop to end by itself; True if it has."""
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    # ---- the loop -----------------------------------------------------------------------------
    def run(self) -> Counter:
        """Process frames until a stop condition (module docstring); returns ``stats``."""
        if self.cfg.warmup and not self.runtime.warmed:
            self.runtime.warmup()
        pub = _Publisher(self.sink, self.cfg.publish_queue, self.stats, wait=self.cfg.publish_full == "wait")
        pub.start()
        last_frame = None                      # idle time counts from the first frame
        switch = sys.getswitchinterval()
        if self.cfg.gil_switch_interval_ms is not None:
            sys.setswitchinterval(self.cfg.gil_switch_interval_ms / 1e3)
        froze = self.cfg.gc_freeze and freeze_heap()
        try:
            while not self._stop.is_set():
                if self.max_frames is not None and self.stats["frames answered"] >= self.max_frames:
                    break
                if pub.error is not None:
                    break
                frame = self.source.recv(timeout=self.cfg.recv_timeout_s)
                if frame is None:
                    if self.source.exhausted:
                        break
                    idle = self.cfg.idle_timeout_s
                    if idle is not None and last_frame is not None and time.monotonic() - last_frame > idle:
                        self.stats["stopped: idle"] += 1
                        break
                    continue
                last_frame = time.monotonic()
                batch: list = []
                self._take(frame, batch)
                if self.cfg.answer == "newest":
                    while True:
                        newer = self.source.recv(timeout=0)
                        if newer is None:
                            break
                        self._take(newer, batch)
                self._run_batch(batch, pub)
        finally:
            sys.setswitchinterval(switch)
            if froze:
                gc.unfreeze()
            pub.close()
        if pub.error is not None:
            raise HitEdgeError(f"publisher thread failed: {type(pub.error).__name__}: {pub.error}") from pub.error
        return self.stats

    def _take(self, frame, batch: list) -> None:
        """Count ``frame`` received and, unless the source checks drop it (allow-list,
        quarantine, rate limit: ``EdgeRuntime.admit``, counted by reason in ``stats``), append
        (frame, receive time on ``perf_counter``, receive time on ``clock``) to ``batch``."""
        t_recv, now = time.perf_counter(), self.clock()
        self.stats["frames received"] += 1
        dropped = self.runtime.admit(frame, now)
        if dropped is not None:
            self.stats[dropped] += 1
            return
        batch.append((frame, t_recv, now))

    def _run_batch(self, batch: list, pub: _Publisher) -> None:
        """The admitted frames of one receive, in arrival order: with ``answer="newest"`` each
        source's newest is answered and its older ones only ingested (``stats["stale frames
        dropped"]``), so a frame of one source never makes another's stale; else each answered.
        A frame's processing time includes the ingests after its receive."""
        last = {f.source: i for i, (f, _, _) in enumerate(batch)} if self.cfg.answer == "newest" else None
        for i, (frame, t_recv, now) in enumerate(batch):
            if last is not None and last[frame.source] != i:
                self.stats["stale frames dropped"] += 1
                self.runtime.ingest(frame, now)
            else:
                self._answer(frame, t_recv, pub, now)

    def _answer(self, frame, t_start: float, pub: _Publisher, now: float | None = None) -> None:
        pred, diag = self.runtime.process(frame, t_start, now)
        pub.put((pred, diag) if self.send_diagnostics else (pred,))
        self.diagnostics.append(diag)
        self.processing_ms.append(diag.processing_time_ms)
        self.stats["frames answered"] += 1
        self.stats["objects received"] += diag.received
        self.stats["objects predicted"] += diag.predicted
        if not diag.is_processing_in_time:
            self.stats["deadline misses"] += 1
        if self.on_answer is not None:
            self.on_answer(pred, diag)
