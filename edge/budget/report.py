"""Budget harness results: statistics, the verdict, and the JSON / Markdown / PNG report.

Per released frame k (``frames.npz`` from ``edge.budget.child``, perf-counter seconds):

- ``e2e`` = published - due: from the instant the frame was due (its release time on the
  paced schedule) to the moment its answer (prediction frame and diagnostics) was encoded
  by the sink. Checked against ``deadline_ms``. A frame never answered (skipped as stale:
  the loop answers the newest) or whose answer was dropped (slow sink) misses its deadline.
- ``service`` = published - pickup: from the moment the loop took the frame off the channel
  to its answer being published -- our share of the cycle, checked against ``budget_ms``.
- stages, ms, in pipeline order, summing to ``service``: ``decode`` (wire bytes -> frame),
  ``buffering``, ``featurize``, ``infer``, ``output`` (``EdgeRuntime.last_stages``),
  ``other`` (the rest of pickup -> queued: ingesting stale frames, loop bookkeeping, waiting
  for the GIL or a throttled CPU), ``publish`` (queued -> encoded by the publisher thread).
- also ``queue`` (put -> pickup: waiting in the input channel) and ``feeder_late`` (due ->
  put: the paced feeder's own lateness, which counts against e2e).

- ``steal``: hypervisor steal measured during the frame on the loop thread (its decode, the
  poll for newer frames, processing, the hand-over to the publisher) plus the publisher thread
  (its send), ms (``edge.budget.steal``; a part the thread blocked in is
  unknown and counts 0, so the figure never overstates). A frame over budget whose
  ``service - steal`` is within budget was over *only* because the host took the CPU away:
  reported apart (``budget_over_by_host_steal``) and, unless ``count_host_steal``, not a miss.
  The emulated NPU-class target has no hypervisor; the raw figures stay in the report.
  Under a SCHED_FIFO background load (the preemptive presets) the host can also steal the
  *load's* vCPU across the end of its busy slice; the measured thread then waits longer than
  the load's schedule says, and that time is its wait, not its steal. ``indirect_steal`` adds
  it back, conservatively: per frame, the smaller of (a) the thread's wait beyond the load's
  schedule and (b) the lateness that *every* loaded CPU showed at the same slice ends within
  the frame (a thread can run wherever one load has let go).

A frame over budget is attributed to the stage during which its cumulative time crossed
``budget_ms`` (``blown_by``). Statistics per series: p50, p90, p99, p99.9, max, mean and
jitter (standard deviation), ms. The verdict passes only if every frame was answered within
``deadline_ms`` and within ``budget_ms``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import NamedTuple

import numpy as np

STAGES = ("decode", "buffering", "featurize", "infer", "output", "other", "publish")
#: per-frame measured steal, ms, by thread segment (``edge.budget.child``)
STEAL_PARTS = ("steal_decode_ms", "steal_poll_ms", "steal_loop_ms", "steal_handover_ms", "steal_publish_ms")
PERCENTILES = (50, 90, 99, 99.9)


def series_stats(x: np.ndarray) -> dict:
    """p50/p90/p99/p99.9/max/mean/jitter (std) of the finite values of ``x`` (ms), and n."""
    x = np.asarray(x, np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {"n": 0}
    p = np.percentile(x, PERCENTILES)
    return {"n": int(x.size), "p50": float(p[0]), "p90": float(p[1]), "p99": float(p[2]), "p99.9": float(p[3]),
            "max": float(x.max()), "mean": float(x.mean()), "jitter": float(x.std())}


def derive(a: dict, load_late: dict | None = None, load_period_s: float = 0.0, load_busy_s: float = 0.0
           ) -> dict[str, np.ndarray]:
    """Per-frame derived series, ms (module docstring); NaN where a frame was not answered.
    ``load_late``: ``BackgroundLoad.lateness()`` of a SCHED_FIFO load with that period and
    busy time (for ``indirect_steal``)."""
    ms = 1e3
    out = {"e2e": (a["t_published"] - a["t_due"]) * ms, "service": (a["t_published"] - a["t_pick"]) * ms,
           "queue": (a["t_pick"] - a["t_put"]) * ms, "feeder_late": (a["t_put"] - a["t_due"]) * ms,
           "decode": a["decode_ms"], "buffering": a["buffering_ms"], "featurize": a["featurize_ms"],
           "infer": a["infer_ms"], "output": a["output_ms"], "publish": (a["t_published"] - a["t_queued"]) * ms,
           "processing": a["processing_ms"]}
    parts = [a[k] for k in STEAL_PARTS if k in a]
    n = a["t_due"].shape[0]
    out["steal_direct"] = sum((np.nan_to_num(x, nan=0.0) for x in parts), np.zeros(n))
    out["steal_indirect"] = indirect_steal(a, load_late or {}, load_period_s, load_busy_s)
    out["steal"] = out["steal_direct"] + out["steal_indirect"]
    out["steal_unknown"] = np.any([np.isnan(x) for x in parts], axis=0) if parts else np.ones(n, bool)
    runtime = out["buffering"] + out["featurize"] + out["infer"] + out["output"]
    out["other"] = np.maximum((a["t_queued"] - a["t_pick"]) * ms - out["decode"] - runtime, 0.0)
    return out


def schedule_wait_ms(t0: np.ndarray, t1: np.ndarray, period_s: float, busy_s: float) -> np.ndarray:
    """Per interval [t0, t1] (CLOCK_MONOTONIC s), the time inside the load's busy slices
    [k P, k P + busy) -- what a thread below the load waits by schedule -- ms."""
    def covered(t):                      # busy time in [0, t)
        k = np.floor(t / period_s)
        return k * busy_s + np.minimum(t - k * period_s, busy_s)
    return (covered(t1) - covered(t0)) * 1e3


def indirect_steal(a: dict, load_late: dict, period_s: float, busy_s: float) -> np.ndarray:
    """Per frame, ms: host steal that reached the loop thread through the preemptive load
    (module docstring): min(wait beyond the load's schedule, sum over the slice ends inside the
    processing interval of the lateness every loaded CPU showed there). 0 where not measured."""
    n = a["t_due"].shape[0]
    if not load_late or "t_proc0" not in a or "loop_wait_ms" not in a:
        return np.zeros(n)
    t0, t1, wait = a["t_proc0"], a["t_proc1"], a["loop_wait_ms"]
    ok = np.isfinite(t0) & np.isfinite(t1) & np.isfinite(wait)
    excess = np.zeros(n)
    excess[ok] = np.maximum(wait[ok] - schedule_wait_ms(t0[ok], t1[ok], period_s, busy_s), 0.0)
    per_cpu = []                                        # slice index -> lateness, s, per CPU
    for rows in load_late.values():
        per_cpu.append({round((t - busy_s) / period_s): d for t, d in rows})
    if not per_cpu:
        return np.zeros(n)
    common = set.intersection(*(set(c) for c in per_cpu))
    idx = np.array(sorted(common), np.int64)
    both = np.array([min(c[i] for c in per_cpu) for i in idx], np.float64)
    ends = idx * period_s + busy_s
    cum = np.concatenate([[0.0], np.cumsum(both)])
    out = np.zeros(n)
    lo, hi = np.searchsorted(ends, t0[ok]), np.searchsorted(ends, t1[ok])
    out[ok] = np.minimum(excess[ok], (cum[hi] - cum[lo]) * 1e3)
    return out


def blown_by(d: dict[str, np.ndarray], budget_ms: float) -> list[str | None]:
    """Per frame: the stage during which cumulative time crossed ``budget_ms`` (None if it
    did not, or the frame was not answered)."""
    stack = np.stack([np.nan_to_num(d[s], nan=0.0) for s in STAGES], axis=1)   # (n, S)
    cum = np.cumsum(stack, axis=1)
    out: list[str | None] = []
    for k in range(stack.shape[0]):
        if not np.isfinite(d["service"][k]) or d["service"][k] <= budget_ms:
            out.append(None)
            continue
        over = np.nonzero(cum[k] > budget_ms)[0]
        out.append(STAGES[int(over[0])] if over.size else "other")
    return out


class _Misses(NamedTuple):
    """Per-frame (n,) bool masks of a run: published, answered, deadline missed, over budget,
    over budget only by host steal, and the budget misses that count."""

    published: np.ndarray
    answered: np.ndarray
    deadline: np.ndarray
    over: np.ndarray
    by_steal: np.ndarray
    budget: np.ndarray


def build_report(spec: dict, arrays: dict, child: dict, parent: dict) -> dict:
    """The report dict (JSON-ready): spec, limits applied and read back, cold start, per-stage
    and end-to-end statistics, misses, overload, RSS, verdict."""
    deadline, budget = float(spec["deadline_ms"]), float(spec["budget_ms"])
    d = _derive_for(spec, arrays, parent)
    n = int(arrays["t_due"].shape[0])
    miss = _misses(spec, arrays, d, deadline, budget)
    e2e, service = d["e2e"], d["service"]
    blame = blown_by(d, budget)
    blame_counts = _blame_counts(blame, miss.budget)
    worst = _worst_frame(d, miss.published, blame)
    r = child.get("ready", {})
    cold = _cold_start(r, parent, e2e)
    received = int(arrays["received"][miss.answered].sum())
    overload = _overload_summary(spec, arrays, miss.answered, budget, r, child)
    mem = _memory_summary(parent, child)
    loop = child.get("loop_stats", {})
    n_pub = int(miss.published.sum())
    host_rep = host_summary(parent.get("host", []), arrays, service, budget, miss.published)
    host_rep["per_frame_steal"] = _per_frame_steal(r, arrays, d, miss.published, parent)
    verdict = _verdict(spec, d, miss, n, n_pub, loop, deadline, budget, blame_counts, worst,
                       parent.get("not_applied", []))
    return {
        "spec": spec, "verdict": verdict,
        "end_to_end_ms": series_stats(e2e), "service_ms": series_stats(service),
        "stages_ms": {s: series_stats(d[s]) for s in STAGES},
        "runtime_processing_ms": series_stats(d["processing"]),
        "input_queue_ms": series_stats(d["queue"]), "feeder_lateness_ms": series_stats(d["feeder_late"]),
        "publish_interval_ms": series_stats(_publish_intervals_ms(arrays, miss.published)),
        "objects_per_frame": series_stats(arrays["received"][miss.answered].astype(float)),
        "objects_received": received,
        "overload": overload, "cold_start": cold, "memory": mem, "host": host_rep,
        "limits": parent.get("limits", {}), "notes": parent.get("notes", []),
        "loop_stats": loop, "runtime_stats": child.get("runtime_stats", {}),
        "track_restarts": child.get("restarts", {}), "run_s": child.get("run_s"),
        "gc": child.get("gc"),
    }


def _derive_for(spec: dict, arrays: dict, parent: dict) -> dict[str, np.ndarray]:
    """``derive`` of the run's arrays, with the SCHED_FIFO background load's lateness (period
    and busy time from ``spec``) when the run had one: per-frame series, ms."""
    fifo_load = bool(spec.get("background_fifo")) and float(spec.get("background_load") or 0) > 0
    period = float(spec.get("background_period_us") or 0) / 1e6
    return derive(arrays, parent.get("load_late") if fifo_load else None, period,
                  period * float(spec.get("background_load") or 0))


def _misses(spec: dict, arrays: dict, d: dict, deadline: float, budget: float) -> _Misses:
    """Which frames were published, answered, late (e2e past ``deadline`` ms or unpublished),
    over ``budget`` ms of service, over only by host steal, and the budget misses that count
    (steal included with ``count_host_steal``)."""
    published = np.isfinite(arrays["t_published"])
    answered = arrays["answered"].astype(bool)
    e2e, service = d["e2e"], d["service"]
    deadline_miss = ~published | (np.nan_to_num(e2e, nan=np.inf) > deadline)
    over = published & (np.nan_to_num(service, nan=0.0) > budget)
    by_steal = over & (np.nan_to_num(service, nan=0.0) - d["steal"] <= budget)
    budget_miss = over & ~by_steal if not spec.get("count_host_steal") else over
    return _Misses(published, answered, deadline_miss, over, by_steal, budget_miss)


def _blame_counts(blame: list[str | None], budget_miss: np.ndarray) -> dict[str, int]:
    """Budget misses per stage that blew the budget (``blown_by``), in order of first miss."""
    blame_counts: dict[str, int] = {}
    for k in np.nonzero(budget_miss)[0]:
        blame_counts[blame[k]] = blame_counts.get(blame[k], 0) + 1
    return blame_counts


def _worst_frame(d: dict, published: np.ndarray, blame: list[str | None]) -> dict | None:
    """The published frame with the longest service time: its ms figures and stages (None if
    nothing was published)."""
    if not published.any():
        return None
    service, e2e = d["service"], d["e2e"]
    k = int(np.nanargmax(np.where(published, service, -np.inf)))
    return {"frame": k, "service_ms": float(service[k]), "e2e_ms": float(e2e[k]), "blown_by": blame[k],
            "host_steal_ms": float(d["steal"][k]), "host_steal_through_load_ms": float(d["steal_indirect"][k]),
            "stages_ms": {s: float(np.nan_to_num(d[s][k])) for s in STAGES}}


def _cold_start(r: dict, parent: dict, e2e: np.ndarray) -> dict:
    """Cold start and warm-up, ms, from the child's ready clocks ``r`` and the parent's spawn
    time (monotonic s), with the first five frames' e2e and the numba cache state."""
    t_spawn = parent["t_spawn"]
    return {"process_start_and_imports_ms": (r["t_imports"] - t_spawn) * 1e3,
            "runtime_build_ms": (r["t_built"] - r["t_imports"]) * 1e3,
            "cold_start_ms": (r["t_built"] - t_spawn) * 1e3,
            "jit_warmup_ms": (r["t_warm"] - r["t_built"]) * 1e3,
            "load_prepare_ms": (r["t_load"] - r["t_warm"]) * 1e3,
            "memory_lock_ms": (r.get("t_locked", r["t_load"]) - r["t_load"]) * 1e3,
            "first_frames_e2e_ms": [float(x) for x in e2e[:5]],
            "numba_cache_dir": parent.get("numba_cache_dir"),
            "numba_cache_files_before": parent.get("numba_cache_files_before")}


def _overload_summary(spec: dict, arrays: dict, answered: np.ndarray, budget: float, r: dict, child: dict) -> dict:
    """The overload policy's work over the answered frames: objects moved to CV (by the policy,
    by aborted calls), model / CV counts, sheds, and the cost model at start and end."""
    model = int(arrays["model"][answered].sum())
    cv = int(arrays["cv"][answered].sum())
    ov = int(arrays["overload_cv"][answered].sum())
    ab = int(arrays["aborted_cv"][answered].sum()) if "aborted_cv" in arrays else 0
    return {"frame_budget_ms": budget if spec.get("overload", True) else None,
            "margin": spec.get("overload_margin"),
            "objects_to_cv_by_overload": ov, "abort_margin": spec.get("abort_margin"),
            "objects_to_cv_by_aborted_calls": ab,
            "frames_with_aborted_calls": int((arrays["aborted_cv"][answered] > 0).sum()) if ab else 0,
            "frames_with_overload": int((arrays["overload_cv"][answered] > 0).sum()),
            "model_predictions": model, "cv_predictions": cv,
            "model_share": model / max(model + cv, 1),
            "target_budget_shed": int(arrays["target_shed"][answered].sum()),
            "object_capacity_shed": int(arrays["capacity_shed"][answered].sum()),
            "invalid": int(arrays["invalid"][answered].sum()),
            "cost_model_start": r.get("cost_model"), "cost_model_end": child.get("cost_model_end"),
            "grid_phases": child.get("grid_phases")}


def _memory_summary(parent: dict, child: dict) -> dict:
    """RSS of the measured process, MiB (start, max, end, growth over the parent's samples),
    and its VmHWM, KiB."""
    rss = parent.get("rss", [])
    rss_mib = [m for _, m in rss]
    return {"samples": len(rss), "start_mib": rss_mib[0] if rss_mib else None,
            "max_mib": max(rss_mib) if rss_mib else None, "end_mib": rss_mib[-1] if rss_mib else None,
            "growth_mib": (rss_mib[-1] - rss_mib[0]) if rss_mib else None, "vm_hwm": child.get("vm_hwm_kib")}


def _per_frame_steal(r: dict, arrays: dict, d: dict, published: np.ndarray, parent: dict) -> dict:
    """Host steal measured per published frame (``edge.budget.steal``), ms: whether it was
    measured, frames stolen from, totals direct and through the load, late load slices per CPU."""
    stolen = published & (d["steal"] > 0.0)
    return {
        "measured": r.get("steal_clock_error") is None and "steal_loop_ms" in arrays,
        "why_not": r.get("steal_clock_error"),
        "frames_stolen_from": int(stolen.sum()), "frames_partly_unknown": int((published & d["steal_unknown"]).sum()),
        "ms_total": float(d["steal"][published].sum()), "ms_per_stolen_frame": series_stats(d["steal"][stolen]),
        "ms_direct": float(d["steal_direct"][published].sum()), "ms_through_load": float(d["steal_indirect"][published].sum()),
        "load_late_slices": {str(c): len(v) for c, v in (parent.get("load_late") or {}).items()}}


def _verdict(spec: dict, d: dict, miss: _Misses, n: int, n_pub: int, loop: dict, deadline: float, budget: float,
             blame_counts: dict[str, int], worst: dict | None, not_applied: list[str] = ()) -> dict:
    """The verdict: passed only if every requested limit was applied (``not_applied`` empty: a
    run under limits it did not get says nothing about them) and all ``n`` frames were published
    within ``deadline`` ms and ``budget`` ms; the counts behind it, the frames over only by host
    steal, and the reasons."""
    service = d["service"]
    verdict = {"passed": bool(n_pub == n and not miss.deadline.any() and not miss.budget.any() and not not_applied),
               "limits_not_applied": list(not_applied),
               "frames_released": n, "frames_answered": int(miss.answered.sum()), "frames_published": n_pub,
               "stale_frames_skipped": int(loop.get("stale frames dropped", 0)),
               "answers_dropped_sink_slow": int(loop.get("answers dropped: sink slow", 0)),
               "deadline_ms": deadline, "deadline_misses": int(miss.deadline.sum()),
               "budget_ms": budget, "budget_misses": int(miss.budget.sum()), "budget_blown_by": blame_counts,
               "frames_over_budget": int(miss.over.sum()), "budget_over_by_host_steal": int(miss.by_steal.sum()),
               "host_steal_counted": bool(spec.get("count_host_steal")),
               "over_by_host_steal_frames": [{"frame": int(k), "service_ms": float(service[k]),
                                               "host_steal_ms": float(d["steal"][k]),
                                               "through_load_ms": float(d["steal_indirect"][k])}
                                              for k in np.nonzero(miss.by_steal)[0][:50]],
               "worst_frame": worst}
    reasons = [f"a requested limit was not applied: {x}" for x in not_applied]
    reasons += _fail_reasons(d, miss, n, n_pub, deadline, budget, blame_counts)
    if miss.by_steal.any():
        verdict["host_steal_note"] = _host_steal_note(spec, d, miss.by_steal, budget)
    verdict["reasons"] = reasons
    return verdict


def _fail_reasons(d: dict, miss: _Misses, n: int, n_pub: int, deadline: float, budget: float,
                  blame_counts: dict[str, int]) -> list[str]:
    """Why the run failed, one sentence each: unpublished frames, deadline misses (with the
    e2e max, ms), budget misses (with the stage that blew it most often)."""
    reasons = []
    if n_pub < n:
        reasons.append(f"{n - n_pub} of {n} frames got no published answer (skipped as stale or dropped)")
    if miss.deadline[miss.published].any():
        reasons.append(f"{int(miss.deadline[miss.published].sum())} answered frames exceeded the {deadline:g} ms "
                       f"deadline (e2e max {np.nanmax(d['e2e']):.2f} ms)")
    if miss.budget.any():
        top = max(blame_counts, key=blame_counts.get)
        reasons.append(f"{int(miss.budget.sum())} frames exceeded the {budget:g} ms budget; the stage that blew it: "
                       f"{top} ({blame_counts[top]} frames; all: {blame_counts})")
    return reasons


def _host_steal_note(spec: dict, d: dict, by_steal: np.ndarray, budget: float) -> str:
    """The note on the frames over ``budget`` ms only by host steal: how many, their steal and
    service ranges, ms, and whether they were counted as misses."""
    service = d["service"]
    k = np.nonzero(by_steal)[0]
    return (
        f"{int(by_steal.sum())} frames were over the {budget:g} ms budget only by time the hypervisor stole "
        f"from them (measured per frame: {d['steal'][k].min():.2f}-{d['steal'][k].max():.2f} ms; service "
        f"{service[k].min():.2f}-{service[k].max():.2f} ms, without the steal at most "
        f"{(service[k] - d['steal'][k]).max():.2f} ms): "
        + ("counted as misses (--count-host-steal)" if spec.get("count_host_steal") else
           "not counted (the emulated target has no hypervisor; --count-host-steal counts them)"))


def _publish_intervals_ms(arrays: dict, published: np.ndarray) -> np.ndarray:
    """Intervals between consecutive published answers, ms (empty for fewer than two)."""
    pub_t = arrays["t_published"][published]
    return np.diff(np.sort(pub_t)) * 1e3 if pub_t.size > 1 else np.array([])


def steal_series(host: list) -> tuple[np.ndarray, np.ndarray]:
    """(times, steal ms per sample interval) from the parent's /proc/stat samples: time the
    hypervisor gave this VM's CPUs to something else (all CPUs summed; 1 tick = 10 ms)."""
    if len(host) < 2:
        return np.zeros(0), np.zeros(0)
    t = np.array([a for a, _ in host])
    st = np.array([b.get("steal", 0) for _, b in host], np.float64) * 10.0
    return t[1:], np.diff(st)


def host_summary(host: list, arrays: dict, service: np.ndarray, budget: float, published: np.ndarray) -> dict:
    """Host context of the run: CPU busy share, total hypervisor steal, the largest steal in
    one sample interval, and how many budget misses fell within 0.5 s of a steal sample."""
    if len(host) < 2:
        return {"samples": len(host)}
    a, b = host[0][1], host[-1][1]
    tot = {k: b[k] - a[k] for k in b}
    busy = sum(v for k, v in tot.items() if k not in ("idle", "iowait"))
    t, steal = steal_series(host)
    miss_t = arrays["t_due"][published & (np.nan_to_num(service, nan=0.0) > budget)]
    near = 0
    if steal.size and miss_t.size:
        st_t = t[steal > 0]
        near = int(sum(bool(np.any(np.abs(st_t - x) < 0.5)) for x in miss_t))
    return {"samples": len(host), "busy_share": busy / max(busy + tot.get("idle", 0) + tot.get("iowait", 0), 1),
            "steal_ms_total": float(steal.sum()), "steal_ms_max_interval": float(steal.max()) if steal.size else 0.0,
            "budget_misses_near_steal": near, "budget_misses": int(miss_t.size)}


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 100 else f"{v:.1f}"
    return str(v)


def markdown(rep: dict) -> str:
    """The report as Markdown (what a person reads first)."""
    v, sp = rep["verdict"], rep["spec"]
    lines = [f"# hit-edge budget: {'PASSED' if v['passed'] else 'FAILED'}", ""]
    lines.append(f"profile `{sp.get('profile')}`, load `{sp['load']}` {sp['objects']} objects, {v['frames_released']} "
                 f"frames at {sp['rate_hz']:g} Hz (data {sp.get('sensor_hz') or sp['rate_hz']:g} Hz), deadline "
                 f"{v['deadline_ms']:g} ms, budget {v['budget_ms']:g} ms, model `{rep['limits'].get('model')}`")
    lines.append("")
    for r in v["reasons"]:
        lines.append(f"- **{r}**")
    if v.get("host_steal_note"):
        lines.append(f"- {v['host_steal_note']}")
    lines += ["", "| | count |", "|---|---|"]
    for k in ("frames_released", "frames_answered", "frames_published", "stale_frames_skipped",
              "answers_dropped_sink_slow", "deadline_misses", "frames_over_budget", "budget_over_by_host_steal",
              "budget_misses"):
        lines.append(f"| {k.replace('_', ' ')} | {v[k]} |")
    lines.append(f"| budget blown by (stage: frames) | {v['budget_blown_by'] or '-'} |")
    lines += ["", "## Latency, ms", "", "| series | n | p50 | p90 | p99 | p99.9 | max | mean | jitter (std) |",
              "|---|---|---|---|---|---|---|---|---|"]
    rows = [("end to end (due -> published)", rep["end_to_end_ms"]), ("service (pickup -> published)", rep["service_ms"])]
    rows += [(f"stage: {s}", rep["stages_ms"][s]) for s in STAGES]
    hs = rep.get("host", {}).get("per_frame_steal", {})
    if hs.get("measured"):
        rows.append(("host steal, frames stolen from", hs["ms_per_stolen_frame"]))
    rows += [("runtime processing_time_ms", rep["runtime_processing_ms"]), ("input queue wait", rep["input_queue_ms"]),
             ("feeder lateness", rep["feeder_lateness_ms"]), ("publish interval", rep["publish_interval_ms"])]
    for name, s in rows:
        lines.append(f"| {name} | {s.get('n', 0)} | " + " | ".join(_fmt(s.get(k)) for k in
                                                                  ("p50", "p90", "p99", "p99.9", "max", "mean", "jitter")) + " |")
    if v.get("worst_frame"):
        w = v["worst_frame"]
        lines += ["", f"Worst frame {w['frame']}: service {w['service_ms']:.2f} ms, e2e {w['e2e_ms']:.2f} ms, "
                  f"blown by {w['blown_by']}; stages " + ", ".join(f"{k} {x:.2f}" for k, x in w["stages_ms"].items())]
    o = rep["overload"]
    lines += ["", "## Overload policy", "",
              (f"- objects moved to constant velocity by the overload policy: **{o['objects_to_cv_by_overload']}** "
               f"in {o['frames_with_overload']} frames (farthest first; budget {o['frame_budget_ms']} ms x margin "
               f"{o['margin']})"),
              (f"- model calls aborted at {o['abort_margin']} x the budget (edge.watchdog): "
               f"{o['frames_with_aborted_calls']} frames, {o['objects_to_cv_by_aborted_calls']} objects to constant "
               f"velocity" if o.get("abort_margin") else "- model calls are never aborted (no abort_margin)"),
              (f"- predictions: model {o['model_predictions']}, constant velocity {o['cv_predictions']} "
               f"(model share {o['model_share']:.1%}); target-budget shed {o['target_budget_shed']}, object-capacity "
               f"shed {o['object_capacity_shed']}, invalid {o['invalid']}; grid phases "
               f"{o.get('grid_phases', '?')} (GridConfig.phases)"),
              f"- cost model start {o['cost_model_start']}, end {o['cost_model_end']}"]
    c = rep["cold_start"]
    lines += ["", "## Cold start and warm-up", "",
              (f"- cold start (spawn -> runtime built) {c['cold_start_ms']:.0f} ms = process start + imports "
               f"{c['process_start_and_imports_ms']:.0f} ms + runtime/ONNX session {c['runtime_build_ms']:.0f} ms"),
              (f"- JIT warm-up (numba kernels, first ONNX run, cost calibration) {c['jit_warmup_ms']:.0f} ms "
               f"(numba cache {c['numba_cache_dir']}, {c['numba_cache_files_before']} files before)"),
              f"- first frames e2e ms: {', '.join(f'{x:.2f}' for x in c['first_frames_e2e_ms'])}"]
    m = rep["memory"]
    lines += ["", "## Memory (RSS of the measured process)", "",
              (f"- start {_fmt(m['start_mib'])} MiB, max {_fmt(m['max_mib'])} MiB, end {_fmt(m['end_mib'])} MiB "
               f"(growth {_fmt(m['growth_mib'])} MiB, {m['samples']} samples), VmHWM {m['vm_hwm']}")]
    g = rep.get("gc")
    if g:
        lines.append(f"- Python cyclic GC in the run: {g['frozen_objects']} objects frozen after warm-up "
                     f"(LoopConfig.gc_freeze); collections by generation {g['collections']}, "
                     f"{g['total_ms']:.1f} ms in all, longest {g['max_ms']:.2f} ms")
    h = rep.get("host", {})
    if h.get("samples", 0) >= 2:
        lines += ["", "## Host during the run", "",
                  (f"- CPUs busy {h['busy_share']:.0%} (all jobs on the host); hypervisor steal {h['steal_ms_total']:.0f} ms "
                   f"in total, at most {h['steal_ms_max_interval']:.0f} ms in one 0.2 s sample; "
                   f"{h['budget_misses_near_steal']} of {h['budget_misses']} frames over budget within 0.5 s of steal")]
        ps = h.get("per_frame_steal", {})
        lines.append(f"- per frame (loop + publisher threads, edge.budget.steal): {ps['frames_stolen_from']} frames stolen "
                     f"from, {ps['ms_total']:.1f} ms in all ({ps['ms_direct']:.1f} ms from the threads themselves, "
                     f"{ps['ms_through_load']:.1f} ms through late ends of the load's slices: "
                     f"{ps['load_late_slices'] or 'none logged'}); {ps['frames_partly_unknown']} frames with a part "
                     f"not measurable (the thread blocked)" if ps.get("measured") else
                     f"- per-frame steal NOT measured: {ps.get('why_not') or 'no per-frame steal in frames.npz'}")
    lim = rep["limits"]
    lines += ["", "## Limits: requested and read back from the OS", ""]
    for k, val in lim.items():
        lines.append(f"- {k}: `{json.dumps(val, default=str)}`")
    if rep["notes"]:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in rep["notes"]]
    lines += ["", "Plots: `latency_hist.png`, `latency_timeline.png`.", ""]
    return "\n".join(lines)


def plots(rep: dict, arrays: dict, rss: list, out_dir: Path, host: list | None = None) -> list[Path]:
    """latency_hist.png (e2e / service / stage histograms) and latency_timeline.png (latency,
    model vs CV counts and RSS over the run)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = derive(arrays)
    deadline, budget = rep["verdict"]["deadline_ms"], rep["verdict"]["budget_ms"]
    out_dir = Path(out_dir)
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    ax = axes[0]
    for name, col in (("e2e", "C0"), ("service", "C1")):
        x = d[name][np.isfinite(d[name])]
        if x.size:
            ax.hist(x, bins=80, alpha=0.6, color=col, label=f"{name} (p99 {np.percentile(x, 99):.2f} ms)")
    ax.axvline(deadline, color="C3", ls="--", label=f"deadline {deadline:g} ms")
    ax.axvline(budget, color="C2", ls=":", label=f"budget {budget:g} ms")
    ax.set_yscale("log")
    ax.set_xlabel("latency, ms")
    ax.set_ylabel("frames")
    ax.set_title("end to end and service latency")
    ax.legend(fontsize=8)
    ax = axes[1]
    data = [np.nan_to_num(d[s][np.isfinite(d[s])]) for s in STAGES]
    ax.boxplot([x if x.size else np.zeros(1) for x in data], whis=(0, 99.9), showfliers=False)
    ax.set_xticks(range(1, len(STAGES) + 1), STAGES, rotation=30)
    ax.set_ylabel("ms (box: quartiles, whiskers: min / p99.9)")
    ax.set_title("per-stage time")
    p1 = _save(plt, fig, out_dir / "latency_hist.png")

    t0 = np.nanmin(arrays["t_due"])
    t = arrays["t_due"] - t0
    fig, axes = plt.subplots(4, 1, figsize=(12, 10), sharex=True)
    ax = axes[0]
    ax.plot(t, d["e2e"], ".", ms=2, label="e2e")
    ax.plot(t, d["service"], ".", ms=2, label="service")
    missing = ~np.isfinite(arrays["t_published"])
    if missing.any():
        ax.plot(t[missing], np.full(missing.sum(), deadline), "x", color="C3", label="no answer (stale)")
    ax.axhline(deadline, color="C3", ls="--", lw=0.8)
    ax.axhline(budget, color="C2", ls=":", lw=0.8)
    ax.set_ylabel("ms")
    ax.set_yscale("log")
    ax.legend(fontsize=8, loc="upper right")
    ax.set_title("latency per frame")
    ax = axes[1]
    ans = arrays["answered"].astype(bool)
    ax.plot(t[ans], arrays["model"][ans], lw=0.8, label="model")
    ax.plot(t[ans], arrays["cv"][ans], lw=0.8, label="constant velocity (all)")
    ax.plot(t[ans], arrays["overload_cv"][ans], lw=0.8, label="CV by overload policy")
    ax.set_ylabel("objects")
    ax.legend(fontsize=8, loc="upper right")
    ax = axes[2]
    if rss:
        rt = np.array([a for a, _ in rss]) - t0
        ax.plot(rt, [m for _, m in rss], lw=1)
    ax.set_ylabel("RSS, MiB")
    ax = axes[3]
    ht, steal = steal_series(host or [])
    if ht.size:
        ax.plot(ht - t0, steal, lw=0.8, color="C4")
    ax.set_ylabel("host steal, ms / 0.2 s")
    ax.set_xlabel("run time, s")
    return [p1, _save(plt, fig, out_dir / "latency_timeline.png")]


def _save(plt, fig, path: Path) -> Path:
    """Lay out, write (110 dpi) and close a figure; returns ``path``."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write(rep: dict, arrays: dict, rss: list, out_dir: Path, host: list | None = None) -> dict[str, Path]:
    """report.json, report.md and the two PNGs into ``out_dir``."""
    out_dir = Path(out_dir)
    paths = {"json": out_dir / "report.json", "md": out_dir / "report.md"}
    paths["json"].write_text(json.dumps(_clean(rep), indent=1, default=_json_default, allow_nan=False))
    paths["md"].write_text(markdown(rep))
    p1, p2 = plots(rep, arrays, rss, out_dir, host)
    paths["hist"], paths["timeline"] = p1, p2
    return paths


def _clean(o):
    """NaN / inf -> None, recursively (strict JSON)."""
    if isinstance(o, dict):
        return {k: _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return None if not math.isfinite(float(o)) else float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
