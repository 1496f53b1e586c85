"""What one budget run is: limits, load, verdict thresholds and the runtime -- and the named
presets (``edge/budget_presets.toml``).

A preset sets the *limits* (``cpus``, ``cpu_quota``, ``threads``, ``sched_fifo``,
``background_load``, and optionally ``overload_margin``); command-line options override any
field. ``load_presets()`` reads the file, ``spec_from(preset, **overrides)`` builds the spec.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

from hit.errors import ConfigError

from .config import read_config_file

PRESETS_FILE = Path(__file__).resolve().parent / "budget_presets.toml"
PRESET_KEYS = ("description", "cpus", "cpu_quota", "cgroup_period_us", "threads", "featurizer_threads", "sched_fifo", "mlock",
               "background_load", "background_period_us", "background_fifo", "overload_margin", "overload_chunk",
               "abort_margin", "gil_switch_interval_ms", "grid_phases")


@dataclass(frozen=True)
class BudgetSpec:
    """One run of the budget harness.

    Limits -- cpus: CPU ids the measured process may use (None: as inherited); cpu_quota:
    CPU share per core through a cgroup (None: no quota), period ``cgroup_period_us``;
    threads: ONNX Runtime intra-op threads and the numba / BLAS / OpenMP pool caps (inter-op
    is 1); featurizer_threads: threads of the streaming featurizer (<= threads);
    sched_fifo: SCHED_FIFO priority 1..99 (None: normal scheduling); mlock: lock the measured
    process's memory (mlockall) after warm-up; background_load: share of each core a
    co-located busy process burns (0: none), duty-cycled every ``background_period_us``, under
    SCHED_FIFO ``background_fifo`` (None: normal scheduling; above ``sched_fifo`` it preempts
    the measured process: a finer-grained slowdown than a cgroup budget, ``edge.cpulimits.BackgroundLoad``).
    Load -- load: "synthetic" or "us101" (``edge.budget_load``); objects per frame; frames;
    rate_hz: frames released per wall-clock second (paced); sensor_hz: the data's rate (its
    time step is 1 / sensor_hz; a rate_hz above it replays the data faster); seed.
    Verdict -- deadline_ms: each frame's end-to-end deadline (release -> answer published);
    budget_ms: our share of it (pickup -> answer published), also the runtime's overload
    budget; count_host_steal: a frame over budget only because the hypervisor stole CPU from
    it (measured per frame, ``edge.steal``) counts as a miss too (default: reported apart, not
    counted; ``edge.budget_report``). overload: run the overload policy (``BudgetConfig.frame_budget_ms = budget_ms``,
    ``overload_margin``, ``overload_chunk`` targets per model call; ``abort_margin``: a model
    call still running at that share of the budget is aborted, ``BudgetConfig.abort_margin``;
    ``gil_switch_interval_ms``: ``LoopConfig.gil_switch_interval_ms``; ``grid_phases``:
    ``GridConfig.phases``, None = the config's).
    Runtime -- model: ONNX file (None: the shipped runtime default hit/weights/hit-s-scene-strided-int8.onnx); cv: constant
    velocity only; config: an ``edge.config`` JSON file (budget/grid/cv/loop parts).
    """

    profile: str | None = None
    cpus: tuple[int, ...] | None = None
    cpu_quota: float | None = None
    cgroup_period_us: int = 10_000
    threads: int = 1
    featurizer_threads: int = 1
    sched_fifo: int | None = None
    mlock: bool = False
    background_load: float = 0.0
    background_period_us: int = 10_000
    background_fifo: int | None = None
    overload_margin: float = 0.8
    overload_chunk: int = 8
    abort_margin: float | None = None
    gil_switch_interval_ms: float | None = None
    grid_phases: int | None = None
    load: str = "synthetic"
    objects: int = 64
    frames: int = 600
    rate_hz: float = 10.0
    sensor_hz: float = 10.0
    seed: int = 0
    deadline_ms: float = 100.0
    budget_ms: float = 20.0
    overload: bool = True
    count_host_steal: bool = False
    model: str | None = None
    cv: bool = False
    config: str | None = None

    def __post_init__(self) -> None:
        if self.cpus is not None:
            object.__setattr__(self, "cpus", tuple(int(c) for c in self.cpus))
        if self.cpu_quota is not None and not 0.0 < self.cpu_quota <= 1.0:
            raise ConfigError(f"cpu_quota={self.cpu_quota}: a share of each core in (0, 1], or none")
        if int(self.threads) < 1:
            raise ConfigError(f"threads={self.threads}: must be >= 1")
        if self.grid_phases is not None and int(self.grid_phases) < 1:
            raise ConfigError(f"grid_phases={self.grid_phases}: must be >= 1")
        if not 1 <= int(self.featurizer_threads) <= int(self.threads):
            raise ConfigError(f"featurizer_threads={self.featurizer_threads}: must be in 1..threads={self.threads}")
        if self.sched_fifo is not None and not 1 <= int(self.sched_fifo) <= 99:
            raise ConfigError(f"sched_fifo={self.sched_fifo}: a SCHED_FIFO priority in 1..99, or none")
        if not 0.0 <= self.background_load <= 1.0:
            raise ConfigError(f"background_load={self.background_load}: a share of each core in [0, 1]")
        if not 100 <= int(self.background_period_us) <= 1_000_000:
            raise ConfigError(f"background_period_us={self.background_period_us}: must be in 100..1000000 us")
        if self.background_fifo is not None and not 1 <= int(self.background_fifo) <= 99:
            raise ConfigError(f"background_fifo={self.background_fifo}: a SCHED_FIFO priority in 1..99, or none")
        for name in ("rate_hz", "deadline_ms", "budget_ms"):
            if not float(getattr(self, name)) > 0:
                raise ConfigError(f"{name}={getattr(self, name)}: must be > 0")
        if not self.sensor_hz > 0:
            raise ConfigError(f"sensor_hz={self.sensor_hz}: must be > 0")
        if int(self.frames) < 1 or int(self.objects) < 1:
            raise ConfigError(f"frames={self.frames}, objects={self.objects}: must be >= 1")
        if not 0.0 < self.overload_margin <= 1.0:
            raise ConfigError(f"overload_margin={self.overload_margin}: must be in (0, 1]")
        if int(self.overload_chunk) < 1:
            raise ConfigError(f"overload_chunk={self.overload_chunk}: must be >= 1")
        if self.abort_margin is not None and not self.overload_margin <= self.abort_margin <= 1.0:
            raise ConfigError(f"abort_margin={self.abort_margin}: must be in [overload_margin="
                              f"{self.overload_margin}, 1], or none")

    @property
    def data_hz(self) -> float:
        return float(self.sensor_hz)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["cpus"] = list(self.cpus) if self.cpus is not None else None
        return d

    @classmethod
    def from_dict(klass, d: dict) -> BudgetSpec:
        known = {f.name for f in fields(klass)}
        bad = set(d) - known
        if bad:
            raise ConfigError(f"budget spec: unknown fields {sorted(bad)}; known: {sorted(known)}")
        return klass(**d)


def load_presets(path: Path | str = PRESETS_FILE) -> dict[str, dict]:
    """Preset name -> its fields (``PRESET_KEYS``), from a TOML file of ``[name]`` tables."""
    path = Path(path)
    data = read_config_file(path, "budget presets", fmt="TOML")
    for name, table in data.items():
        if not isinstance(table, dict):
            raise ConfigError(f"{path}: preset {name!r} must be a [table]")
        bad = set(table) - set(PRESET_KEYS)
        if bad:
            raise ConfigError(f"{path}: preset {name!r} has unknown keys {sorted(bad)}; known: {list(PRESET_KEYS)}")
    return data


def spec_from(profile: str | None, presets: dict[str, dict] | None = None, **overrides) -> BudgetSpec:
    """The spec of preset ``profile`` (None: no limits) with ``overrides`` (None values are
    ignored) on top."""
    base = BudgetSpec(profile=profile)
    if profile is not None:
        presets = load_presets() if presets is None else presets
        if profile not in presets:
            raise ConfigError(f"unknown budget profile {profile!r}; presets in {PRESETS_FILE.name}: "
                              f"{sorted(presets)}")
        table = {k: v for k, v in presets[profile].items() if k != "description"}
        if table.get("cpu_quota") == 0:
            table["cpu_quota"] = None
        if table.get("sched_fifo") == 0:
            table["sched_fifo"] = None
        if table.get("abort_margin") == 0:
            table["abort_margin"] = None
        base = replace(base, **table)
    over = {k: v for k, v in overrides.items() if v is not None}
    return replace(base, **over)
