"""The SUMO scene plan of the training recipe (``scripts/scenes.toml``).

    python scripts/scene_plan.py [PLAN]         one line per scene: SPLIT FAMILY SEED MINUTES NAME

``load_plan`` checks the plan before any simulation runs: every family is one ``hit-edge sim``
knows, no seed appears twice, the held-out family has test scenes and no train or val scene,
and every other family has no test scene. Scene NAME is ``<family>-s<seed>``; its tracks'
source name is ``sumo-<family>-seed<seed>``.
"""
from __future__ import annotations

import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

PLAN = Path(__file__).resolve().parent / "scenes.toml"
SPLITS = ("train", "val", "test")


@dataclass(frozen=True)
class Scene:
    split: str
    family: str
    seed: int
    minutes: float

    @property
    def name(self) -> str:
        return f"{self.family}-s{self.seed}"

    @property
    def source(self) -> str:
        """The source name of the scene's tracks and windows."""
        return f"sumo-{self.family}-seed{self.seed}"


@dataclass(frozen=True)
class Plan:
    held_out_family: str
    stride: int
    scenes: tuple[Scene, ...]

    def of(self, split: str) -> tuple[Scene, ...]:
        return tuple(s for s in self.scenes if s.split == split)


def load_plan(path: Path = PLAN) -> Plan:
    """Read and check ``path`` (see the module doc); raises ValueError naming the problem."""
    from hit.sim.families import FAMILIES  # noqa: PLC0415

    raw = tomllib.loads(Path(path).read_text())
    held = raw["held_out_family"]
    scenes = []
    for block in raw["scene"]:
        if block["split"] not in SPLITS:
            raise ValueError(f"{path}: split {block['split']!r}: choose from {SPLITS}")
        if block["family"] not in FAMILIES:
            raise ValueError(f"{path}: family {block['family']!r}: choose from {FAMILIES}")
        scenes += [Scene(block["split"], block["family"], int(s), float(block["minutes"])) for s in block["seeds"]]
    seeds = [s.seed for s in scenes]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"{path}: a seed appears twice: {sorted(seeds)}")
    for s in scenes:
        if (s.family == held) != (s.split == "test"):
            raise ValueError(f"{path}: {s.name} is a {s.split} scene: only the held-out family {held!r} "
                             f"tests, and it never trains or validates")
    plan = Plan(held, int(raw.get("stride", 5)), tuple(scenes))
    for split in SPLITS:
        if not plan.of(split):
            raise ValueError(f"{path}: no {split} scene")
    return plan


if __name__ == "__main__":
    for s in load_plan(Path(sys.argv[1]) if len(sys.argv) > 1 else PLAN).scenes:
        print(s.split, s.family, s.seed, f"{s.minutes:g}", s.name)
