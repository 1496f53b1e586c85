"""`hit-edge supervise`: run `hit-edge run` as a child process and restart it when it dies.

    hit-edge supervise [--max-restarts N] [--backoff-s S] [--backoff-max-s S] [--reset-after-s S]
                       [--status FILE.json] -- run --source zenoh --sink zenoh ...

Why a separate supervising process (and not a restart loop inside `hit-edge run`): the faults
worth restarting for are the ones a process cannot catch itself -- a native crash in ONNX
Runtime or numba code (SIGSEGV, SIGABRT), the kernel's OOM killer, a SIGKILL, a wedged
interpreter that a watchdog kills. Only another process outlives them. The supervisor is
small and does no model work, so it is unlikely to die of the same cause; where it runs
under systemd (``deploy/systemd/hit-edge.service``, docs/supervise.md) systemd restarts the
supervisor itself if it ever gives up.

What counts as a crash (restarted): any exit of the child other than

- exit code 0 (a clean end: a finite replay played out, ``--max-frames``, ``--idle-timeout``);
- death by SIGTERM or SIGINT (someone stopped it on purpose);
- exit code 2 (``FINAL_EXIT_CODES``: a usage error, the command line is wrong and a restart
  cannot fix it);
- any exit after the supervisor itself was asked to stop.

Everything else -- exit code 1 (a ``HitEdgeError``, e.g. a lost disk or a broken model file),
death by SIGKILL / SIGSEGV / SIGABRT, ... -- is restarted after a backoff: ``backoff_s`` for the
first restart, times ``backoff_factor`` for each further one, at most ``backoff_max_s``
(bounded exponential backoff). A child that ran at least ``reset_after_s`` before it died is
taken as having been healthy: the backoff and the count of restarts in a row start afresh.
After ``max_restarts`` restarts in a row (None: no limit) the supervisor gives up and exits 1
(under systemd, ``Restart=on-failure`` then restarts the whole unit after ``RestartSec``).

Signals: SIGTERM and SIGINT to the supervisor are forwarded to the child (started in its own
session, so a terminal's Ctrl-C reaches it once, through the supervisor); the supervisor then
waits up to ``stop_timeout_s`` for it to end, SIGKILLs it after that, and exits 0. A signal
during a backoff ends the supervisor without starting another child. On Linux the child also
gets SIGTERM if the supervisor dies (``PR_SET_PDEATHSIG``), so no orphan keeps running.

Counting and logging: every start, exit (code or signal, uptime in s) and restart (its
backoff, restarts in a row, restarts in total) is one line on stderr (``hit-edge supervise:
...``); ``--status FILE`` also keeps a JSON file of the current state (rewritten atomically
at each event): ``state``, ``child_pid``, ``starts``, ``restarts``, ``restarts_in_a_row``,
``last_exit`` and the newest ``HISTORY_KEPT`` child runs. The child's stdout and stderr are
the supervisor's (its summary line lands in the same log).

A restarted runtime starts from nothing: its track buffers are empty, so every object is
answered by constant velocity (``cv_fallback``) until 3 s of history (T = 16 steps at 5 Hz)
are in, then by the model. Nothing is replayed: frames published while no child was
subscribed are not answered (the fault scenario ``runtime_crash_restart`` of
``reliability.faults`` measures both).
"""
from __future__ import annotations

import argparse
import ctypes
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from hit.config_checks import bad, check_fields, checked
from hit.errors import ConfigError

#: child exit codes that end the supervisor instead of a restart (2: a usage error)
FINAL_EXIT_CODES = (2,)
#: child runs kept in the status file's ``history``
HISTORY_KEPT = 50
#: signals that stop the supervisor (forwarded to the child) and, as the child's cause of death, are no crash
STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)
_PR_SET_PDEATHSIG = 1


@dataclass(frozen=True)
class SuperviseConfig:
    """Restart policy (module docstring).

    max_restarts: restarts in a row before giving up (None: never give up); backoff_s: s
    before the first restart; backoff_factor: the backoff's growth per further restart in a
    row; backoff_max_s: s, the backoff's bound; reset_after_s: s, a child that ran this long
    resets the backoff and the restarts in a row; stop_timeout_s: s a stopped child gets to
    end after the forwarded signal before it is SIGKILLed.
    """

    max_restarts: int | None = checked(10, integer=True, ge=0, optional=True)
    backoff_s: float = checked(1.0, gt=0, le=3600, unit="s")
    backoff_factor: float = checked(2.0, ge=1, le=100)
    backoff_max_s: float = checked(30.0, gt=0, le=3600, unit="s")
    reset_after_s: float = checked(60.0, gt=0, unit="s")
    stop_timeout_s: float = checked(10.0, gt=0, le=600, unit="s")

    def __post_init__(self) -> None:
        check_fields(self)
        if self.backoff_max_s < self.backoff_s:
            bad(self, "backoff_max_s", f"must be >= backoff_s = {self.backoff_s}")

    def backoff(self, in_a_row: int) -> float:
        """s to wait before restart number ``in_a_row`` (1-based) of a row of restarts."""
        return min(self.backoff_max_s, self.backoff_s * self.backoff_factor ** max(0, in_a_row - 1))


def describe_exit(returncode: int) -> str:
    """``exit code N`` or ``killed by SIGNAME`` for a ``Popen.returncode``."""
    if returncode < 0:
        try:
            return f"killed by {signal.Signals(-returncode).name}"
        except ValueError:
            return f"killed by signal {-returncode}"
    return f"exit code {returncode}"


def is_crash(returncode: int) -> bool:
    """True if a child that ended with ``returncode`` (``Popen``: < 0 = killed by that signal)
    is restarted (module docstring): not 0, not SIGTERM / SIGINT, not a ``FINAL_EXIT_CODES`` code."""
    if returncode == 0 or returncode in FINAL_EXIT_CODES:
        return False
    return not (returncode < 0 and -returncode in STOP_SIGNALS)


def _die_with_parent() -> None:  # pragma: no cover - runs in the forked child
    """Linux: ask the kernel to SIGTERM this (child) process when its parent dies."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        pass


class Supervisor:
    """Runs ``command`` (argv list) as a child and restarts it per ``cfg`` (module docstring).
    ``status_path``: the JSON status file (None: none); ``log``: one line -> somewhere
    (default: stderr with the ``hit-edge supervise:`` prefix); ``clock``: s, monotonic."""

    def __init__(self, command: list[str], cfg: SuperviseConfig | None = None, status_path=None,
                 log=None, clock=time.monotonic):
        if not command:
            raise ConfigError("supervise: no command to run")
        self.command = list(command)
        self.cfg = cfg or SuperviseConfig()
        self.status_path = Path(status_path) if status_path is not None else None
        self.log = log or (lambda line: print(f"hit-edge supervise: {line}", file=sys.stderr, flush=True))
        self.clock = clock
        self.proc: subprocess.Popen | None = None
        self.starts = 0
        self.restarts = 0
        self.in_a_row = 0
        self.state = "starting"
        self.history: list[dict] = []
        self.stop_signal: int | None = None

    # ---- signals ------------------------------------------------------------------------------
    def _on_signal(self, signum, _frame) -> None:
        first = self.stop_signal is None
        self.stop_signal = signum
        forwarded = False
        if self.proc is not None and self.proc.poll() is None:
            try:
                self.proc.send_signal(signum)
                forwarded = True
            except ProcessLookupError:
                pass
        if first:
            self.state = "stopping"
            self.log(f"{signal.Signals(signum).name} received: stopping"
                     + (f", forwarded to child pid {self.proc.pid}" if forwarded else ""))

    # ---- status -------------------------------------------------------------------------------
    def status(self) -> dict:
        """The current state as a JSON-able dict (what ``--status`` writes)."""
        alive = self.proc is not None and self.proc.poll() is None
        return {"state": self.state, "supervisor_pid": os.getpid(), "child_pid": self.proc.pid if alive else None,
                "command": self.command, "starts": self.starts, "restarts": self.restarts,
                "restarts_in_a_row": self.in_a_row, "last_exit": self.history[-1] if self.history else None,
                "history": self.history[-HISTORY_KEPT:],
                "updated_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}

    def _write_status(self) -> None:
        if self.status_path is None:
            return
        tmp = self.status_path.with_name(self.status_path.name + ".tmp")
        tmp.write_text(json.dumps(self.status(), indent=1) + "\n")
        os.replace(tmp, self.status_path)

    # ---- the loop -----------------------------------------------------------------------------
    def _start(self) -> None:
        self.proc = subprocess.Popen(self.command, start_new_session=True,
                                     preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
        self.starts += 1
        self.state = "running"
        self.log(f"child pid {self.proc.pid} started (start {self.starts}, restarts so far {self.restarts})")
        self._write_status()

    def _wait_child(self) -> int:
        """Wait for the child; after a stop signal, SIGKILL it past ``stop_timeout_s``."""
        killed_at = None
        while True:
            try:
                return self.proc.wait(timeout=0.2)
            except subprocess.TimeoutExpired:
                pass
            if self.stop_signal is not None:
                now = self.clock()
                killed_at = killed_at or now
                if now - killed_at > self.cfg.stop_timeout_s:
                    self.log(f"child pid {self.proc.pid} still running {self.cfg.stop_timeout_s:g} s after "
                             f"{signal.Signals(self.stop_signal).name}: SIGKILL")
                    self.proc.kill()
                    return self.proc.wait()

    def _sleep(self, seconds: float) -> None:
        """Sleep ``seconds`` unless a stop signal comes first."""
        end = self.clock() + seconds
        while self.stop_signal is None and self.clock() < end:
            time.sleep(min(0.05, max(0.0, end - self.clock())))

    def run(self) -> int:
        """Supervise until a clean end, a stop signal or giving up; returns the exit code: 0
        (clean end / stopped), the child's code for a ``FINAL_EXIT_CODES`` exit, 1 (gave up)."""
        old = {s: signal.signal(s, self._on_signal) for s in STOP_SIGNALS}
        try:
            while True:
                self._start()
                t0 = self.clock()
                code = self._wait_child()
                uptime = self.clock() - t0
                run = {"start": self.starts, "pid": self.proc.pid, "exit": describe_exit(code), "returncode": code,
                       "uptime_s": round(uptime, 3), "ended_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
                self.history.append(run)
                del self.history[:-HISTORY_KEPT]
                self.log(f"child pid {self.proc.pid} ended: {run['exit']} after {uptime:.1f} s")
                if self.stop_signal is not None:
                    self.state = "stopped"
                    self._write_status()
                    return 0
                if not is_crash(code):
                    self.state = "ended"
                    self._write_status()
                    self.log("not restarted (" + ("clean end" if code == 0 else "stopped by a signal" if code < 0
                                                  else f"exit code {code}: a usage error, see above") + ")")
                    return code if code in FINAL_EXIT_CODES else 0
                if uptime >= self.cfg.reset_after_s:
                    self.in_a_row = 0
                cap = self.cfg.max_restarts
                if cap is not None and self.in_a_row >= cap:
                    self.state = "gave up"
                    self._write_status()
                    self.log(f"gave up: {self.in_a_row} restarts in a row (max_restarts {cap}), "
                             f"{self.restarts} in total; last: {run['exit']}")
                    return 1
                self.in_a_row += 1
                self.restarts += 1
                delay = self.cfg.backoff(self.in_a_row)
                run["restart_in_s"] = round(delay, 3)
                self.state = "backoff"
                self._write_status()
                self.log(f"crash ({run['exit']}): restart {self.restarts} (in a row {self.in_a_row}"
                         f"{'' if cap is None else f' of at most {cap}'}) in {delay:.2f} s")
                self._sleep(delay)
                if self.stop_signal is not None:
                    self.state = "stopped"
                    self._write_status()
                    return 0
        finally:
            for s, h in old.items():
                signal.signal(s, h)


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = SuperviseConfig()
    p.add_argument("--max-restarts", type=int, default=d.max_restarts, metavar="N",
                   help="give up (exit 1) after N restarts in a row; -1: never (default: %(default)s)")
    p.add_argument("--backoff-s", type=float, default=d.backoff_s, metavar="S",
                   help="wait before the first restart, s (default: %(default)s)")
    p.add_argument("--backoff-factor", type=float, default=d.backoff_factor,
                   help="backoff growth per further restart in a row (default: %(default)s)")
    p.add_argument("--backoff-max-s", type=float, default=d.backoff_max_s, metavar="S",
                   help="the backoff's bound, s (default: %(default)s)")
    p.add_argument("--reset-after-s", type=float, default=d.reset_after_s, metavar="S",
                   help="a child that ran this long resets the backoff and the restarts in a row (default: %(default)s)")
    p.add_argument("--stop-timeout-s", type=float, default=d.stop_timeout_s, metavar="S",
                   help="after forwarding SIGTERM/SIGINT, SIGKILL the child past this, s (default: %(default)s)")
    p.add_argument("--status", default=None, metavar="FILE.json",
                   help="keep the supervisor's state (child pid, starts, restarts, exits) in this JSON file")
    p.add_argument("command", nargs=argparse.REMAINDER, metavar="-- run ...",
                   help="the supervised command: `run` and its options (see `hit-edge run --help`)")


def child_command(words: list[str]) -> list[str]:
    """The child's argv for ``-- run ARGS`` (``words`` after the supervisor's own options):
    this interpreter running ``hit.cli``. The run options are parsed here first, so a usage
    error stops the supervisor at once (exit 2) instead of starting a child that cannot run."""
    if words and words[0] == "--":
        words = words[1:]
    if not words or words[0] != "run":
        raise ConfigError(f"supervise: the command must be `-- run OPTIONS...`, got {' '.join(words) or 'nothing'!r}")
    from . import cli as run_cli

    check = argparse.ArgumentParser(prog="hit-edge run")
    run_cli.add_arguments(check)
    check.parse_args(words[1:])
    return [sys.executable, "-m", "hit.cli", *words]


def run(args) -> int:
    cfg = SuperviseConfig(max_restarts=None if args.max_restarts == -1 else args.max_restarts,
                          backoff_s=args.backoff_s, backoff_factor=args.backoff_factor,
                          backoff_max_s=args.backoff_max_s, reset_after_s=args.reset_after_s,
                          stop_timeout_s=args.stop_timeout_s)
    return Supervisor(child_command(args.command), cfg, status_path=args.status).run()
