"""``hit-edge reliability-table``: regenerate ``docs/reliability.md`` from the JSON results in
``docs/reliability/`` -- inputs tried per category, faults survived, frames lost (must be
0), the soak figures. Nothing in the page is typed by hand; rerun the producing command and
then this one.

Inputs (every ``*.json`` of ``--results``, default ``docs/reliability/``), recognised by content:

- fuzz reports, ``fuzz-DECODER[-ENGINE].json`` (``hit-edge fuzz --out docs/reliability``):
  ``decoder``, ``engine``, ``inputs``, ``decoded``, ``rejected``, ``escapes``,
  ``oracle_failures``, ``reasons``;
- ``faults.json`` (``hit-edge faults``): ``{"kind": "faults", NAME: {"fault", "survived",
  "frames_lost", ...}}``;
- soak results (``hit-edge soak``): ``{"kind": "soak", ...}`` (``reliability.soak``), any
  number (``soak.json``: the one-hour real-pace run; ``soak-accelerated.json``: the
  accelerated one); real-pace runs are listed first;
- ``failover.json`` (``python benchmarks/bench_failover.py``): ``{"kind": "failover", "model",
  "takeover", "router_restart_in_takeover", "throughput"}`` (``edge.failover``, docs/scale-out.md);
- bad-input category files: ``{"kind": "inputs", "title": str, "categories": [{"category":
  str, "inputs": int, "detected": int, "frames_lost": int, "note": str}]}`` (optional).

``--check`` regenerates in memory and exits 1 if the page on disk differs (stale), without
writing. ``--plot`` (default on) also draws each soak's RSS samples to
``docs/reliability/<result file stem>-rss.png``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from hit.errors import DataFormatError
# relative to the working directory (the checkout, where the page is committed)
DEFAULT_RESULTS = Path("docs") / "reliability"
DEFAULT_PAGE = Path("docs") / "reliability.md"
#: ``StreamingLoop``'s default ``keep_diagnostics`` (edge.loop; not imported: this page needs no runtime),
#: stated on the page; tests/test_soak.py checks that the two agree
LOOP_KEEP_DIAGNOSTICS = 1_000


def load_results(results_dir: Path) -> dict:
    """{"fuzz": [report...], "faults": {name: result}, "soaks": [result...] (real pace first, each
    with its file's ``stem``), "inputs": [doc...]} from the JSON files of ``results_dir``
    (sorted by name). Raises DataFormatError for a file that is not JSON or not one of the
    known kinds."""
    out: dict = {"fuzz": [], "faults": {}, "soaks": [], "inputs": [], "failover": None, "files": []}
    for path in sorted(Path(results_dir).glob("*.json")):
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise DataFormatError(path, f"not readable JSON: {exc}") from exc
        if not isinstance(doc, dict):
            raise DataFormatError(path, "a reliability result must be a JSON object")
        kind = doc.get("kind")
        if kind is None and {"decoder", "engine", "inputs", "escapes"} <= doc.keys():
            out["fuzz"].append(doc)
        elif kind == "faults":
            out["faults"].update({k: v for k, v in doc.items() if k != "kind"})
        elif kind == "soak":
            out["soaks"].append({**doc, "stem": path.stem})
        elif kind == "inputs":
            out["inputs"].append(doc)
        elif kind == "failover":
            out["failover"] = doc
        else:
            raise DataFormatError(path, f"unknown reliability result (kind {kind!r}); expected a fuzz report "
                                        "or kind 'faults' / 'soak' / 'inputs' / 'failover'")
        out["files"].append(path.name)
    out["soaks"].sort(key=lambda d: _pace(d) != "real")
    return out


def _pace(s: dict) -> str:
    """"real" or "fast" (results written before the pace was recorded were accelerated)."""
    return s["config"].get("pace", "fast")


def _model(s: dict) -> str:
    """The model of a result: `file` (sha256 first 12 hex digits), or the predictor's name."""
    name = Path(s["model_file"]).name if s.get("model_file") else None
    if name is None:
        return s["config"].get("predictor", "?")
    sha = s.get("model_sha256")
    return f"`{name}` (sha256 {sha[:12]})" if sha else f"`{name}` (sha256 not recorded)"


def _misses(s: dict) -> str:
    """Deadline misses of a soak: the count, and how many fell in sample intervals whose host
    steal covers the overrun (processing time - deadline)."""
    n = int(s.get("deadline_misses", 0))
    listed = s.get("deadline_misses_listed")
    if n == 0 or not listed:
        return f"{_n(n)}"
    d = float(s.get("deadline_ms", 100.0))
    by_steal = sum(1 for m in listed if m.get("host_steal_ms") is not None
                   and m["host_steal_ms"] >= m["processing_ms"] - d)
    return f"{_n(n)} ({by_steal} of the {len(listed)} listed within host steal)"


def _n(v) -> str:
    return f"{v:,}" if isinstance(v, int) else str(v)


def _ok(flag: bool) -> str:
    return "yes" if flag else "**NO**"


def _fault_line(name: str, r: dict) -> str:
    """What happened in one fault scenario, in a few words (from its figures)."""
    if name == "zenoh":
        g = r.get("gaps") or [{}]
        return (f"router down {r['router_down_s']:.1f} s; reconnected by Zenoh (link outage "
                f"{', '.join(f'{s:.1f}' for s in r['link_outages_s'])} s); gap reported: "
                f"{r['frames_missed_in_gaps']} frames missed, {g[0].get('frame_time_gap_s', float('nan')):.1f} s "
                f"by frame time; {r['frames_received']} + {r['frames_missed_in_gaps']} = "
                f"{r['frames_published']} published ({'all accounted' if r['accounted'] else 'NOT accounted'}); "
                f"{r['predictions_after_gap']} answers after the gap")
    if name == "can":
        o = r.get("outages") or [{}]
        return (f"pty down {r['pty_down_s']:.1f} s; bus lost {r['bus_lost']}x, reopened {r['bus_reconnected']}x "
                f"after {o[0].get('failed_attempts', '?')} failed tries ({o[0].get('duration_s', float('nan')):.1f} s); "
                f"{r['frames_after_reconnect']} frames after reconnecting"
                + (f"; radar cycles missed, by the 0x60A measurement counter: "
                   f"{r['measurement_counter'].get('cycles missed (measurement counter)', 0)}"
                   if r.get("measurement_counter") else ""))
    if name == "model":
        cases = r.get("cases", {})
        bad = [k for k, c in cases.items() if not (c.get("error") == "ModelLoadError" and c.get("names_file"))]
        return (f"{len(cases)} broken files ({', '.join(cases)}): start-up refused with ModelLoadError naming "
                f"the file{'' if not bad else '; FAILED: ' + ', '.join(bad)}; `hit-edge run` exits 1")
    if name == "inference":
        return (f"{r['failures_injected']} failing model calls of {r['model_calls']} (raise / non-finite) over "
                f"{r['frames']} frames: {r['targets_answered_by_cv']} targets answered by CV and counted, "
                f"{r['frames_answered']} of {r['frames']} frames answered"
                + (f"; NaN inputs whose non-finite model output was refused {r['nan_refused_by_session']} of {r['nan_calls']}"
                   if "nan_calls" in r else ""))
    if name == "crash":
        return (f"child SIGKILLed after {r['answers_before_kill']} answers; supervisor restarts counted: "
                f"{r['restarts_counted']} ({', '.join(r['child_exits'])}); kill -> first answer "
                f"{r['kill_to_first_answer_s']:.1f} s, -> model answers {r['kill_to_model_answer_s']:.1f} s "
                f"({r['frames_cv_only_after_restart']} frames by CV first: empty buffers); "
                f"{r['frames_unanswered_in_outage']} of {r['frames_published']} frames unanswered, all in the "
                f"outage; answered twice under one (source, seq): {r['answered_twice']}")
    if name == "clock":
        b, a = r["back"], r["ahead"]
        return (f"back {r['step_s']:g} s: 1 frame by CV (suspect), clock reset {r['clock_resets']}x, model again "
                f"after {b['frames_to_model_answer']} frames; ahead {r['step_s']:g} s: "
                f"{r['track_restarts_by_gap_after_step_ahead']} tracks restarted (gap), model again after "
                f"{a['frames_to_model_answer']} frames; {r['frames_answered']} of {r['frames']} frames answered")
    if name == "stall":
        pin, pout = r["processing_ms_in_stall"], r["processing_ms_outside"]
        return (f"subscriber blocked {r['stall_s']:.1f} s; {r['answers_in_stall_window']} answers meanwhile, "
                f"deadline misses in the stall {r['deadline_misses_in_stall']} (total {r['deadline_misses_total']}); "
                f"processing ms max {pin['max']} in / {pout['max']} outside; publish queue drops "
                f"{r['answers_dropped_publish_queue']}, stale frames {r['stale_frames_dropped']}; healthy "
                f"subscriber got {r['healthy_subscriber_received']}, the stalled one {r['stalled_subscriber_received']}")
    if name == "disk":
        return (f"{r['policy']}: `{r['cli_stderr']}`; failed writes counted {sum(r['sink_dropped'].values())}, "
                f"answers not written {r.get('answers_not_written', '?')} (the run stopped on the first); control "
                f"run into a file: {r['control_messages_read_back']} messages written and read back")
    return r.get("note", "")


def _summary(res: dict) -> list[str]:
    """The summary table (one row per fuzz report, bad-input category, fault and the soak) and
    the totals line."""
    L: list[str] = []
    w = L.append
    w("## Summary")
    w("")
    w("| category | tried | outcome | frames lost |")
    w("|---|---|---|---|")
    total_lost = 0
    for f in res["fuzz"]:
        ok = f["escapes"] == 0 and f.get("oracle_failures", 0) == 0
        w(f"| fuzz `{f['decoder']}` ({f['engine']}) | {_n(f['inputs'])} inputs | "
          f"{_n(f['escapes'])} escapes, {_n(f.get('oracle_failures', 0))} oracle failures "
          f"({_n(f['rejected'])} rejected, {_n(f['decoded'])} decoded) -- {'pass' if ok else '**FAIL**'} | - |")
    for doc in res["inputs"]:
        for c in doc.get("categories", []):
            lost = int(c.get("frames_lost", 0))
            total_lost += lost
            w(f"| {doc.get('title', 'bad input')}: {c['category']} | {_n(c['inputs'])} inputs | "
              f"{_n(c.get('detected', '?'))} detected and counted{'; ' + c['note'] if c.get('note') else ''} | {lost} |")
    n_faults = len(res["faults"])
    survived = sum(bool(r.get("survived")) for r in res["faults"].values())
    for r in res["faults"].values():
        lost = int(r.get("frames_lost", 0))
        total_lost += lost
        model = f", `{r['model_file']}` ({r.get('model_sha256', '?')[:12]})" if r.get("model_file") else ""
        w(f"| fault: {r['fault']}{model} | 1 run | survived: {_ok(bool(r.get('survived')))} | {lost} |")
    for s in res["soaks"]:
        c, rss = s["config"], s["rss_mb"]
        total_lost += int(s["frames_lost"])
        pace = "real 10 Hz pace" if _pace(s) == "real" else "accelerated"
        w(f"| soak ({pace}): {_n(s['frames_sent'])} frames x {c['objects']} objects, {_model(s)} | 1 run, "
          f"{s['wall_s'] / 60:.0f} min | every frame answered: {_ok(s['frames_lost'] == 0 and s['answers_dropped'] == 0)}; "
          f"deadline misses: {_misses(s)}; "
          f"RSS growth after warm-up {rss['growth']:+.1f} MB (max {rss['max_growth']:+.1f}; bar < 10 MB: "
          f"{_ok(rss['max_growth'] < 10.0)}) | {s['frames_lost']} |")
    fo = res.get("failover")
    if fo is not None:
        t, r = fo["takeover"], fo["router_restart_in_takeover"]
        m = fo["model"]
        w(f"| failover: active runtime SIGKILLed, the standby takes over (`{m['file']}`, sha256 {m['sha256'][:12]}) | "
          f"{len(t['kills'])} kills | first answer after the kill: median {t['first_answer_s']['median'] * 1e3:.0f} ms, "
          f"max {t['first_answer_s']['max'] * 1e3:.0f} ms (bar 500 ms: {_ok(t['first_answer_s']['max'] <= 0.5)}); "
          f"frames unanswered per kill max {t['unanswered_per_kill']['max']} (bar 5: "
          f"{_ok(t['unanswered_per_kill']['max'] <= 5)}); answered twice per kill max "
          f"{t['answered_twice_per_kill']['max']} | 0 |")
        w(f"| failover: the router SIGKILLed and restarted during a takeover | 1 run | one active runtime at the end: "
          f"{_ok(r['one_active'])}; {r['unanswered']} frames unanswered between the runtime's kill and the first answer "
          f"through the restarted router, {r['first_answer_after_router_up_s']:.2f} s after it was back | - |")
    w("")
    w(f"Faults survived: **{survived} of {n_faults}**. Frames lost over all runs: **{total_lost}**.")
    w("")
    return L


def _fuzz_section(fuzz: list[dict]) -> list[str]:
    """The decoder fuzzing section: one row per fuzz report, then each report's most frequent rejections."""
    L: list[str] = []
    w = L.append
    w("## Bad wire input: fuzzing the decoders")
    w("")
    if not fuzz:
        w("No fuzz reports in `docs/reliability/` (run `hit-edge fuzz --out docs/reliability`).")
    else:
        w("*Escape*: an exception other than `DecodeError` out of a decoder; *oracle failure*: a decoded "
          "frame that does not re-encode unchanged / an emitted radar cycle that is not a valid frame "
          "(`reliability.fuzz`).")
        w("")
        w("| decoder | engine | seed | inputs | decoded | rejected | escapes | oracle failures | wall s |")
        w("|---|---|---|---|---|---|---|---|---|")
        for f in fuzz:
            w(f"| `{f['decoder']}` | {f['engine']} | {f.get('seed', '-')} | {_n(f['inputs'])} | {_n(f['decoded'])} | "
              f"{_n(f['rejected'])} | {_n(f['escapes'])} | {_n(f.get('oracle_failures', 0))} | "
              f"{f.get('wall_s', 0):.0f} |")
        for f in fuzz:
            reasons = sorted(f.get("reasons", {}).items(), key=lambda kv: -kv[1])[:8]
            if reasons:
                w("")
                w(f"Most frequent rejections, `{f['decoder']}` ({f['engine']}): " +
                  "; ".join(f"{k} ({_n(v)})" for k, v in reasons) + ".")
    w("")
    return L


def _inputs_section(doc: dict) -> list[str]:
    """One bad-input category file (``{"kind": "inputs", ...}``) as a section with its table."""
    L: list[str] = []
    w = L.append
    w(f"## {doc.get('title', 'Bad input')}")
    w("")
    if doc.get("note"):
        w(doc["note"])
        w("")
    w("| category | inputs | detected | frames lost | note |")
    w("|---|---|---|---|---|")
    for c in doc.get("categories", []):
        w(f"| {c['category']} | {_n(c['inputs'])} | {_n(c.get('detected', '?'))} | {c.get('frames_lost', 0)} | "
          f"{c.get('note', '')} |")
    w("")
    return L


def _faults_section(faults: dict) -> list[str]:
    """The faults section: one row per fault scenario (``_fault_line`` says what happened)."""
    L: list[str] = []
    w = L.append
    w("## Faults")
    w("")
    if not faults:
        w("No fault results (run `hit-edge faults`).")
    else:
        w("Each fault injected for real on loopback (`hit-edge faults`, `reliability.faults`; the same "
          "scenarios are tests in `tests/test_reliability_faults.py`).")
        w("")
        w("| fault | model (sha256) | survived | frames received | frames answered | frames lost | what happened |")
        w("|---|---|---|---|---|---|---|")
        for name, r in faults.items():
            rec = r.get("frames_received", r.get("frames", "-"))
            ans = r.get("frames_answered", "-")
            model = f"`{r['model_file']}` ({r.get('model_sha256', '?')[:12]})" if r.get("model_file") else "-"
            w(f"| {r['fault']} | {model} | {_ok(bool(r.get('survived')))} | {_n(rec)} | {_n(ans)} | "
              f"{r.get('frames_lost', 0)} | {_fault_line(name, r)} |")
    w("")
    return L


def _soak_rows(s: dict) -> list[tuple[str, str]]:
    """(figure, value) rows of the soak table from a soak result (``reliability.soak``)."""
    c, rss, lat = s["config"], s["rss_mb"], s["latency_ms"]
    rows = [
        ("frames sent / answered / lost", f"{_n(s['frames_sent'])} / {_n(s['frames_answered'])} / {s['frames_lost']}"),
        ("answers dropped / answered twice", f"{s['answers_dropped']} / {s['frames_answered_twice']}"),
        ("objects received / predicted", f"{_n(s['objects_received'])} / {_n(s['objects_predicted'])}"),
        ("predictions by the model / by CV", f"{_n(s['model_predictions'])} / {_n(s['cv_predictions'])}"),
        ("predictor", f"{c['predictor']} {_model(s)}"
         + f", {c['threads']} thread(s), max_targets {c['max_targets'] or c['objects']}"),
        ("model sha256", f"`{s['model_sha256']}`" if s.get("model_sha256") else "-"),
        ("track ids used (id churn)", _n(s["ids_used"])),
        ("pace", "real: one frame per 0.1 s of wall time" if _pace(s) == "real"
         else "accelerated: the next frame as soon as the loop has room"),
        ("wall time", f"{s['wall_s']:.0f} s ({s['frames_per_s']:.1f} frames/s, "
                      f"{s['frames_sent'] * 0.1 / s['wall_s']:.1f}x real time)"),
        ("processing ms p50 / p99 / max", f"{lat['p50']:.1f} / {lat['p99']:.1f} / {lat['max']:.1f}"),
    ]
    if s.get("e2e_latency_ms") and s["e2e_latency_ms"].get("p50") is not None:
        e = s["e2e_latency_ms"]
        rows.append(("sent -> answer received ms p50 / p99 / max", f"{e['p50']:.1f} / {e['p99']:.1f} / {e['max']:.1f}"))
    if "deadline_misses" in s:
        rows.append((f"deadline misses (processing > {s.get('deadline_ms', 100.0):g} ms)", _misses(s)))
    if s.get("host_steal_s") is not None:
        rows.append(("host steal over the run (`/proc/stat`, all CPUs)", f"{s['host_steal_s']:.2f} s"))
    m = s.get("machine", {})
    if "nice" in m:
        rows.append(("nice / load average at start and end (1, 5, 15 min)",
                     f"{m['nice']} / {', '.join(f'{v:.2f}' for v in m['loadavg_start'])} -> "
                     f"{', '.join(f'{v:.2f}' for v in m['loadavg_end'])}"))
    rows += [
        ("RSS at warm-up end (frame " + _n(rss["warmup_frames"]) + ")", f"{rss['at_warmup']:.1f} MB"),
        ("RSS at the end / max after warm-up", f"{rss['final']:.1f} / {rss['max_after_warmup']:.1f} MB"),
        ("RSS growth after warm-up (end / max)", f"{rss['growth']:+.2f} / {rss['max_growth']:+.2f} MB (bar: < 10 MB)"),
        ("RSS trend (least squares)", f"{rss['slope_mb_per_hour']:+.2f} MB per hour of input"),
    ]
    return rows


def _soak_section(s: dict, rss_png: str | None) -> list[str]:
    """One soak's section: how it ran, its figures (``_soak_rows``), what MB and the latency
    mean, and the RSS plot if ``rss_png``."""
    L: list[str] = []
    w = L.append
    c = s["config"]
    real = _pace(s) == "real"
    w(f"## Soak, {'real 10 Hz pace' if real else 'accelerated'} (`{s['stem']}.json`)")
    w("")
    how = ("sent at the real pace, one frame per 0.1 s of wall time, as a sensor sends" if real else
           "sent as fast as the runtime answers (accelerated: frames queue, the loop never idles, so its "
           "processing times include the contention of a saturated 2-core host)")
    w(f"`{s.get('command', 'hit-edge soak')}` -- synthetic 4-lane traffic (`reliability.soak.SyntheticTraffic`), "
      f"{c['objects']} objects per frame, 10 Hz timestamps, {how}, through "
      "`EdgeRuntime` + `StreamingLoop` over the in-process transport. Finished "
      f"{s.get('finished_utc', '?')} on {s['machine']['cpus']} CPUs (shared with other work).")
    w("")
    w("| figure | value |")
    w("|---|---|")
    for k, v in _soak_rows(s):
        w(f"| {k} | {v} |")
    w("")
    listed = s.get("deadline_misses_listed") or []
    if listed:
        w("Deadline misses (frame, processing ms, host steal ms in its RSS sample interval): "
          + "; ".join(f"{m['seq']}: {m['processing_ms']:.1f} ms, steal {m['host_steal_ms']}" for m in listed[:20])
          + (f"; ... ({len(listed) - 20} more listed in the JSON)" if len(listed) > 20 else "") + ".")
        w("")
    w("MB = 2^20 bytes, `VmRSS` of `/proc/self/status`, sampled every "
      f"{c['rss_every']} frames. Processing time is the loop's, per frame (1 ONNX thread); latency budgets "
      "under CPU limits are measured by the budget harness, not here. "
      f"The loop kept its last {c['keep_diagnostics']:,} `Diagnostics` in memory (`--keep-diagnostics`); "
      f"`StreamingLoop`'s default keeps {LOOP_KEEP_DIAGNOSTICS:,} (a `Diagnostics` is ~0.5 kB). Until that "
      "deque is full it grows RSS with every frame by itself, so a node meant to run for hours should keep few.")
    if rss_png:
        w("")
        w(f"![RSS during the soak]({rss_png})")
    w("")
    return L


def render(res: dict, rss_pngs: dict | None = None) -> str:
    """The Markdown page for ``load_results`` output; ``rss_pngs``: {soak stem: its RSS plot's
    path relative to the page} (a soak not in it: no plot)."""
    L = [
        "# Reliability: bad input, faults, soak, failover",
        "",
        "Generated by `hit-edge reliability-table` from the JSON results in `docs/reliability/` "
        f"({', '.join(res['files']) or 'none'}); do not edit by hand.",
        "",
        "**Frames lost** = frames the runtime received but did not answer (must be 0). Frames that never "
        "reached it (a dead router or pty) are not \"lost\" here: they are reported as gaps, with counts.",
        "",
        "Every run that involves a model names the file and its sha256; the fuzz rows exercise the wire and "
        "CAN decoders alone (no model).",
        "",
    ]
    L += _summary(res)
    L += _fuzz_section(res["fuzz"])
    for doc in res["inputs"]:
        L += _inputs_section(doc)
    L += _faults_section(res["faults"])
    if not res["soaks"]:
        L += ["## Soak", "", "No soak result (run `hit-edge soak --frames 36000 --objects 64 --pace real`).", ""]
    for s in res["soaks"]:
        L += _soak_section(s, (rss_pngs or {}).get(s["stem"]))
    if res.get("failover") is not None:
        L += _failover_section(res["failover"])
    return "\n".join(L)


def _failover_section(fo: dict) -> list[str]:
    """The scale-out section: takeovers after SIGKILL, the router restart during one, and
    throughput with 1, 2 and 4 runtimes (``benchmarks/bench_failover.py``)."""
    t, r, m = fo["takeover"], fo["router_restart_in_takeover"], fo["model"]
    L = ["## Failover and scale-out over Zenoh", "",
         f"`{fo.get('command', 'python benchmarks/bench_failover.py')}` -- real processes on loopback (a router, a "
         f"publisher of {t['objects']} objects at {t['rate_hz']:g} Hz, an active and a standby `hit-edge run --shard`, "
         f"a subscriber), model `{m['file']}` (sha256 {m['sha256']}); docs/scale-out.md says how it works.", "",
         "| kill | takeover (token claimed) ms | first answer after the kill ms | frames unanswered | "
         "answered twice | model share, first 10 answers |", "|---|---|---|---|---|---|"]
    for k in t["kills"]:
        L.append(f"| {k['kill']} | {k['claim_s'] * 1e3:.0f} | {k['first_answer_s'] * 1e3:.0f} | {k['unanswered']} | "
                 f"{k['answered_twice']} | {k['model_share_first_10']:.2f} |")
    L += ["", f"Answered twice outside the takeovers: {t['answered_twice_outside_takeovers']} (a takeover republishes "
              "the standby's newest withheld answer if under 0.5 s old, so at most one (source, seq) is answered twice "
              "per takeover; consumers drop the repeat by (source, seq)).", "",
          f"Router restarted during a takeover: {r['unanswered']} frames unanswered (from the active runtime's kill "
          f"until answers flowed through the restarted router), {r['answered_twice']} answered twice, active tokens at the end: {len(r['active_tokens_at_end'])}, "
          f"first answer {r['first_answer_after_router_up_s']:.2f} s after the router was back.", "",
          "| runtimes | shards | frames sent / answered per s | model share | runtime CPU s per s | "
          "CPU ms per answered frame | other jobs' CPU s per s |", "|---|---|---|---|---|---|---|"]
    for row in fo["throughput"]:
        L.append(f"| {row['runtimes']} | {row['shards_published']} | {row['frames_sent_per_s']:.1f} / "
                 f"{row['frames_answered_per_s']:.1f} | {row['model_share']:.3f} | "
                 f"{sum(row['runtime_cpu_per_s']):.2f} | {row['runtime_cpu_ms_per_frame_answered']:.1f} | "
                 f"{row['other_jobs_cpu_per_s']:.2f} |")
    L += ["", "The machine has 2 cores: at 16 shards one process is CPU-bound at about one core; "
              "per answered 64-object frame a runtime costs the CPU ms in the table, so one core answers "
              "about 1000 / (10 x that) shards at 10 Hz.", ""]
    return L


def plot_rss(soak: dict, out: Path) -> Path:
    """RSS (MB) against frames of a soak result, warm-up end marked; PNG at ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fr = [a for a, _ in soak["rss_mb"]["samples"]]
    mb = [b for _, b in soak["rss_mb"]["samples"]]
    fig, ax = plt.subplots(figsize=(7, 3.2))
    ax.plot(fr, mb, lw=1)
    ax.axvline(soak["rss_mb"]["warmup_frames"], color="grey", ls="--", lw=0.8, label="warm-up end")
    ax.set_xlabel("frames answered")
    ax.set_ylabel("RSS, MB")
    pace = "real pace" if _pace(soak) == "real" else "accelerated"
    ax.set_title(f"soak ({pace}): {soak['frames_sent']:,} frames x {soak['config']['objects']} objects")
    ax.legend(loc="lower right")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--results", type=Path, default=DEFAULT_RESULTS, help="directory of the JSON results")
    p.add_argument("--out", type=Path, default=DEFAULT_PAGE, help="the page to write (default docs/reliability.md)")
    p.add_argument("--check", action="store_true", help="exit 1 if the page on disk is not what the results give")
    p.add_argument("--no-plot", action="store_true", help="do not draw the soaks' RSS plots (<stem>-rss.png)")


def run(args) -> int:
    res = load_results(args.results)
    pngs = {}
    for s in res["soaks"]:
        png = Path(args.results) / f"{s['stem']}-rss.png"
        if not args.no_plot and not args.check:
            plot_rss(s, png)
        if png.is_file():
            pngs[s["stem"]] = os.path.relpath(png, Path(args.out).parent)
    page = render(res, pngs)
    if args.check:
        current = args.out.read_text() if args.out.is_file() else ""
        if current != page:
            print(f"{args.out} is stale: rerun `hit-edge reliability-table`", file=sys.stderr)
            return 1
        print(f"{args.out} is up to date")
        return 0
    args.out.write_text(page)
    print(f"written {args.out} from {len(res['files'])} result files")
    return 0
