"""`hit-edge budget`: does the real runtime hold its deadline under NPU-class CPU limits?

    hit-edge budget --profile 2core-50pct --objects 64 --frames 3000 --deadline-ms 100 --budget-ms 20

Runs ``edge.runtime.EdgeRuntime`` inside ``edge.loop.StreamingLoop`` (the code path of
``hit-edge run``) in a child process the harness limits itself (``edge.budget.cpulimits``): CPU
affinity, thread caps (ONNX Runtime intra-op threads, numba, OpenMP/BLAS), an optional CPU
quota through a cgroup with a short period (default 10 ms, the SCHED_FIFO presets 2 ms;
``--cpu-quota`` share per core; if cgroups are not writable it says so and runs without), optional SCHED_FIFO, optional co-located background
load. The child joins the cgroup itself before starting any thread; the parent reads the
limits back from the OS (sched_getaffinity, /proc/PID/status and every thread's
Cpus_allowed_list, the cgroup files and cgroup.procs, the scheduler policy, the ONNX Runtime
session options) and samples the child's RSS, then removes the cgroup.

Load: a synthetic lane scene or the US-101 extract (tiled to the object count), released at
``--rate`` Hz on a fixed schedule (paced, so deadlines mean something). The runtime answers
the newest frame (stale ones are ingested, not answered) and runs its overload policy with
``--budget-ms`` as the frame budget (farthest targets to constant velocity).

Verdict: every frame's answer published within ``--deadline-ms`` of its release, and within
``--budget-ms`` of being picked up. Exit 0 only then; 1 otherwise (or on an error). Hypervisor
steal is measured per frame and thread (``edge.budget.steal``): a frame over budget only by the CPU time
the host stole from it is reported apart, not counted (``--count-host-steal`` counts it). Writes
report.json, report.md, latency_hist.png, latency_timeline.png to ``--out`` (default
runs/budget/<profile>-<objects>obj-<time>). Presets: ``edge/budget/presets.toml``
(``--list-profiles``); docs/budget.md explains every figure.
"""
from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import threading
import time
import typing
from dataclasses import fields, replace
from pathlib import Path

import numpy as np

from hit import paths
from hit.errors import ConfigError, HitEdgeError

from . import report
from .cpulimits import (
    BackgroundLoad,
    CpuQuota,
    host_cpu_ticks,
    parse_cpus,
    readback,
    rss_mib,
    thread_env,
)
from .spec import VERDICT, ZERO_IS_NONE, BudgetSpec, help_text, load_presets, option_of, spec_from


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``hit-edge budget``'s options: one per ``BudgetSpec`` field with a flag (from its
    ``spec.Option``, in field order and ``--help`` group), ``--list-profiles`` and ``--out``.
    Every option defaults to None ("not given"), so the preset's or the spec's default holds."""
    groups: dict[str, argparse._ArgumentGroup] = {}
    hints = typing.get_type_hints(BudgetSpec)
    for f in fields(BudgetSpec):
        opt = option_of(f)
        if opt.flag is None:
            continue
        if opt.group not in groups:
            groups[opt.group] = p.add_argument_group(opt.group)
        g = groups[opt.group]
        help_ = help_text(f)
        if hints[f.name] is bool:
            flag = opt.flag or ("--no-" if f.default else "--") + f.name.replace("_", "-")
            g.add_argument(flag, dest=f.name, action="store_false" if f.default else "store_true", default=None,
                           help=help_)
            if opt.no_flag is not None:
                g.add_argument(opt.no_flag[0], dest=f.name, action="store_false", default=None, help=opt.no_flag[1])
        else:
            g.add_argument(opt.flag or "--" + f.name.replace("_", "-"), dest=f.name, default=None,
                           type=opt.type or _cli_type(hints[f.name]), metavar=opt.metavar, choices=opt.choices,
                           help=help_)
        if f.name == "profile":
            g.add_argument("--list-profiles", action="store_true", help="print the presets and exit")
    groups[VERDICT].add_argument("--out", metavar="DIR", help="report directory")


def _cli_type(hint) -> type:
    """The command-line type of a field annotated ``hint`` (``int | None`` -> int)."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    (base,) = args if args else (hint,)
    return base


def spec_from_args(args) -> BudgetSpec:
    """The run's spec: the preset (if any) with every option that was given on top.
    0 for a field marked ``zero_is_none`` (``--cpu-quota 0``, ``--sched-fifo 0``,
    ``--background-fifo 0``, ``--abort-margin 0``) switches the preset's value off."""
    over = {f.name: getattr(args, f.name) for f in fields(BudgetSpec)
            if option_of(f).flag is not None and f.name != "profile"}
    if over["cpus"]:
        over["cpus"] = parse_cpus(over["cpus"])
    off = {k: None for k in ZERO_IS_NONE if over.get(k) == 0}
    over.update(off)
    spec = replace(spec_from(args.profile, **over), **off)
    if spec.cpus is not None:
        parse_cpus(list(spec.cpus))          # the preset's CPUs must exist here
    return spec


class _Lines:
    """Reads a pipe's lines in a thread so the parent can wait with a timeout."""

    def __init__(self, stream):
        self.q: queue.Queue = queue.Queue()
        self._t = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self._t.start()

    def _run(self, stream):
        for line in stream:
            self.q.put(line)
        self.q.put(None)

    def get(self, timeout: float) -> str | None:
        try:
            return self.q.get(timeout=timeout)
        except queue.Empty:
            return None


def _wait_json(lines: _Lines, key: str, timeout: float, proc) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = lines.get(0.5)
        if line is None:
            if proc.poll() is not None:
                raise HitEdgeError(f"hit-edge budget: the measured process exited with {proc.returncode} before "
                                   f"{key!r} (its error is above)")
            continue
        try:
            msg = json.loads(line)
        except json.JSONDecodeError:
            print(line, end="", file=sys.stderr)        # stray output of the child
            continue
        if isinstance(msg, dict) and key in msg:
            return msg[key]
    raise HitEdgeError(f"hit-edge budget: no {key!r} from the measured process within {timeout:.0f} s")


def run_budget(spec: BudgetSpec, out_dir: Path, log=print) -> dict:
    """One harness run (module docstring); returns the report dict (also written to ``out_dir``)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    not_applied: list[str] = []  # requested limits that did not take: each one fails the verdict
    cpus = spec.cpus if spec.cpus is not None else tuple(sorted(os.sched_getaffinity(0)))
    quota = _apply_quota(spec, cpus, notes, not_applied, log)
    bg = None
    spec_path = _write_child_spec(spec, quota, out_dir)
    env, cache, cache_files = _child_env(spec)
    rss: list[tuple[float, float]] = []
    host: list[tuple[float, dict]] = []          # (monotonic s, /proc/stat ticks) while running
    limits: dict = {}
    proc = None
    try:
        if spec.background_load > 0:
            bg = BackgroundLoad(cpus, spec.background_load, period_s=spec.background_period_us / 1e6,
                                priority=spec.background_fifo or 0, late_dir=out_dir).start()
            limits["background_load_pids"] = [p.pid for p in bg.procs]
        t_spawn = time.monotonic()
        proc = subprocess.Popen([sys.executable, "-m", "edge.budget.child", str(spec_path), str(out_dir)],
                                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
        lines = _Lines(proc.stdout)
        ready = _wait_json(lines, "ready", 600.0, proc)
        _note_ready(spec, proc.pid, ready, quota, bg, limits, notes, not_applied, log)
        stat0 = quota.stat() if quota is not None else {}
        log(f"hit-edge budget: measured process {proc.pid} ready (cold start "
            f"{(ready['t_built'] - t_spawn) * 1e3:.0f} ms, warm-up {(ready['t_warm'] - ready['t_built']) * 1e3:.0f} ms); "
            f"{spec.frames} frames at {spec.rate_hz:g} Hz = {spec.frames / spec.rate_hz:.0f} s")
        _run_child(spec, proc, lines, rss, host, limits)
        proc.stdin.close()
        proc.wait(30)
        if quota is not None and quota.path is not None:
            stat1 = quota.stat()
            limits["cgroup_cpu_stat_delta"] = {k: stat1.get(k, 0) - stat0.get(k, 0) for k in stat1}
    finally:
        _tear_down(proc, bg, quota, limits, notes)
    child, arrays = _read_child_results(out_dir)
    parent = {"t_spawn": t_spawn, "rss": rss, "host": host, "limits": limits, "notes": notes,
              "not_applied": not_applied,
              "load_late": bg.lateness() if bg is not None else {},
              "numba_cache_dir": str(cache), "numba_cache_files_before": cache_files}
    return _write_report(spec, out_dir, arrays, child, parent)


def _apply_quota(spec: BudgetSpec, cpus: tuple[int, ...], notes: list[str], not_applied: list[str],
                 log) -> CpuQuota | None:
    """The cgroup CPU quota of ``spec.cpu_quota`` per core over ``cpus`` (None: not asked for);
    one that could not be applied is noted (``notes``, ``not_applied``, ``log``) and the run goes
    on without it, to a FAILED verdict."""
    quota = None
    if spec.cpu_quota is not None:
        quota = CpuQuota(spec.cpu_quota, len(cpus), spec.cgroup_period_us, rt=spec.sched_fifo is not None)
        if not quota.apply():
            notes.append(f"CPU quota NOT applied: {quota.error}; continuing without a quota")
            not_applied.append(f"CPU quota {spec.cpu_quota:g} per core: {quota.error}")
            log(f"hit-edge budget: {notes[-1]}")
    return quota


def _write_child_spec(spec: BudgetSpec, quota: CpuQuota | None, out_dir: Path) -> Path:
    """``out_dir/spec.json``: the spec for the child, with the ``cgroup.procs`` file it joins
    (``_cgroup_procs``, None without a cgroup); returns its path."""
    raw = spec.to_dict()
    raw["_cgroup_procs"] = str(quota.path / "cgroup.procs") if quota is not None and quota.path else None
    spec_path = out_dir / "spec.json"
    spec_path.write_text(json.dumps(raw, indent=1))
    return spec_path


def _child_env(spec: BudgetSpec) -> tuple[dict, Path, int]:
    """The child's environment (thread caps, the user numba cache), the cache directory and how
    many ``*.nbi`` index files it held before the run."""
    env = dict(os.environ, **thread_env(spec.threads))
    env["NUMBA_CACHE_DIR"] = str(paths.use_user_numba_cache())
    cache = Path(env["NUMBA_CACHE_DIR"])
    cache_files = sum(1 for _ in cache.rglob("*.nbi")) if cache.is_dir() else 0
    return env, cache, cache_files


def _note_ready(spec: BudgetSpec, pid: int, ready: dict, quota: CpuQuota | None, bg: BackgroundLoad | None,
                limits: dict, notes: list[str], not_applied: list[str], log) -> None:
    """Once the child is ready: read its limits back into ``limits`` (and the background load's),
    and note (``notes``, ``not_applied``, ``log``) every requested limit that did not take: a
    background load not under SCHED_FIFO, the child's cgroup / FIFO / mlock errors."""
    limits.update(_limits_readback(spec, pid, ready, quota))
    if bg is not None:
        limits["background_load_readback"] = bg.readback()
        if spec.background_fifo and any(r["sched_policy"] != "SCHED_FIFO"
                                        for r in limits["background_load_readback"]):
            notes.append(f"background load NOT under SCHED_FIFO {spec.background_fifo} (refused: no "
                         "CAP_SYS_NICE?); it runs at normal priority and does not preempt the runtime")
            not_applied.append(f"background load under SCHED_FIFO {spec.background_fifo}: refused")
            log(f"hit-edge budget: {notes[-1]}")
    for key in ("cgroup_error", "fifo_error", "mlock_error"):
        if ready.get(key):
            notes.append(ready[key])
            not_applied.append(ready[key])
            log(f"hit-edge budget: {ready[key]}")


def _run_child(spec: BudgetSpec, proc, lines: _Lines, rss: list, host: list, limits: dict) -> None:
    """Send ``go`` and, until the child reports done, sample its RSS (``rss``: (monotonic s,
    MiB)) and the host's CPU ticks (``host``) every ~0.2 s, reading its limits back once while
    it runs (``limits["readback_running"]``). ``HitEdgeError`` if it exits first or takes more
    than the run time + 120 s."""
    proc.stdin.write("go\n")
    proc.stdin.flush()
    t_go = time.monotonic()
    running_checked = False
    limit_s = spec.frames / spec.rate_hz + 120.0
    done = None
    while done is None:
        m = rss_mib(proc.pid)
        now = time.monotonic()
        if m is not None:
            rss.append((now, m))
        host.append((now, host_cpu_ticks()))
        if not running_checked and time.monotonic() - t_go > 0.25 and proc.poll() is None:
            try:
                limits["readback_running"] = readback(proc.pid)
            except OSError:
                pass
            running_checked = True
        line = lines.get(0.2)
        if line is not None:
            try:
                msg = json.loads(line)
                done = msg.get("done") if isinstance(msg, dict) else None
            except json.JSONDecodeError:
                print(line, end="", file=sys.stderr)
        if done is None and proc.poll() is not None:
            raise HitEdgeError(f"hit-edge budget: the measured process exited with {proc.returncode} "
                               "during the run (its error is above)")
        if time.monotonic() - t_go > limit_s:
            raise HitEdgeError(f"hit-edge budget: run did not finish within {limit_s:.0f} s")


def _tear_down(proc, bg: BackgroundLoad | None, quota: CpuQuota | None, limits: dict, notes: list[str]) -> None:
    """Whatever happened: kill the child if it still runs, stop the background load, remove
    the cgroup (``limits["cgroup_removed"]``; a cleanup error is noted)."""
    if proc is not None and proc.poll() is None:
        proc.kill()
        proc.wait(10)
    if bg is not None:
        bg.stop()
    if quota is not None and quota.path is not None:
        quota.close()
        limits["cgroup_removed"] = quota.removed
        if quota.cleanup_error:
            notes.append(quota.cleanup_error)


def _read_child_results(out_dir: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """The child's ``child.json`` (run totals) and ``frames.npz`` (per-frame arrays, one row
    per released frame) from ``out_dir``."""
    child = json.loads((out_dir / "child.json").read_text())
    with np.load(out_dir / "frames.npz") as z:
        arrays = {k: z[k] for k in z.files}
    return child, arrays


def _write_report(spec: BudgetSpec, out_dir: Path, arrays: dict, child: dict, parent: dict) -> dict:
    """The report (``report.build_report``) of the child's results and the parent's records,
    written to ``out_dir`` (report.json, report.md, the plots); returns it."""
    rep = report.build_report(spec.to_dict(), arrays, child, parent)
    rep["outputs"] = {k: str(v) for k, v in report.write(rep, arrays, parent["rss"], out_dir, parent["host"]).items()}
    (out_dir / "report.json").write_text(json.dumps(report._clean(rep), indent=1,
                                                    default=report._json_default, allow_nan=False))
    return rep


def _limits_readback(spec: BudgetSpec, pid: int, ready: dict, quota: CpuQuota | None) -> dict:
    """Requested limits beside what the OS and the libraries report for the child."""
    rb = readback(pid)
    out = {"model": ready.get("model"),
           "requested": {"cpus": list(spec.cpus) if spec.cpus else None, "cpu_quota_per_core": spec.cpu_quota,
                         "cgroup_period_us": spec.cgroup_period_us, "threads": spec.threads,
                         "sched_fifo": spec.sched_fifo, "mlock": spec.mlock,
                         "background_load": spec.background_load,
                         "background_period_us": spec.background_period_us,
                         "background_fifo": spec.background_fifo},
           "readback_ready": rb, "child_affinity_self": ready.get("affinity"),
           "onnxruntime_session": ready.get("ort"), "numba_threads": ready.get("numba_threads"),
           "numba_max_threads": ready.get("numba_max_threads"), "thread_env": ready.get("thread_env")}
    if quota is not None:
        out["cgroup"] = {"version": quota.version, "path": str(quota.path) if quota.path else None,
                         "files": quota.files, "quota_us": quota.quota_us, "error": quota.error,
                         "child_in_cgroup_procs": pid in quota.members()}
    return out


def run(args) -> int:
    if args.list_profiles:
        for name, table in load_presets().items():
            print(f"{name:<14} {table.get('description', '')}\n{'':<14} "
                  f"{ {k: v for k, v in table.items() if k != 'description'} }")
        return 0
    spec = spec_from_args(args)
    if spec.cv and spec.model:
        raise ConfigError("--cv and --model exclude each other")
    stamp = time.strftime("%Y%m%d-%H%M%S")
    out = Path(args.out) if args.out else Path("runs") / "budget" / f"{spec.profile or 'custom'}-{spec.objects}obj-{stamp}"
    rep = run_budget(spec, out, log=lambda m: print(m, file=sys.stderr))
    v = rep["verdict"]
    e, s = rep["end_to_end_ms"], rep["service_ms"]
    print(f"hit-edge budget: {'PASSED' if v['passed'] else 'FAILED'}: {v['frames_published']}/{v['frames_released']} "
          f"frames answered; e2e p50 {e.get('p50', float('nan')):.2f} p99 {e.get('p99', float('nan')):.2f} "
          f"p99.9 {e.get('p99.9', float('nan')):.2f} max {e.get('max', float('nan')):.2f} ms "
          f"(deadline {v['deadline_ms']:g}, misses {v['deadline_misses']}); service p99 "
          f"{s.get('p99', float('nan')):.2f} max {s.get('max', float('nan')):.2f} ms (budget {v['budget_ms']:g}, "
          f"misses {v['budget_misses']}, blown by {v['budget_blown_by'] or '-'}); overload moved "
          f"{rep['overload']['objects_to_cv_by_overload']} objects to CV")
    for r in v["reasons"]:
        print(f"hit-edge budget: {r}")
    if v.get("host_steal_note"):
        print(f"hit-edge budget: {v['host_steal_note']}")
    if not rep["host"].get("per_frame_steal", {}).get("measured"):
        print(f"hit-edge budget: per-frame host steal not measured "
              f"({rep['host'].get('per_frame_steal', {}).get('why_not') or 'unavailable'}): every frame over "
              "budget counts")
    print(f"hit-edge budget: report {out / 'report.md'}")
    return 0 if v["passed"] else 1
