"""The training recipe's SUMO scene plan holds a layout family out, and the shipped models never saw it."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from scripts.scene_plan import PLAN, load_plan  # noqa: E402

from hit.paths import WEIGHTS_DIR  # noqa: E402


def test_the_held_out_family_only_tests():
    plan = load_plan()
    held = plan.held_out_family
    assert plan.of("test") and all(s.family == held for s in plan.of("test"))
    assert all(s.family != held for s in plan.of("train") + plan.of("val"))
    # validation scenes are other seeds of the training families
    assert {s.family for s in plan.of("val")} <= {s.family for s in plan.of("train")}


def test_a_plan_that_trains_on_the_held_out_family_is_refused(tmp_path):
    text = PLAN.read_text().replace('split = "train"\nfamily = "weave"', 'split = "train"\nfamily = "merge"', 1)
    assert text != PLAN.read_text()
    bad = tmp_path / "scenes.toml"
    bad.write_text(text)
    with pytest.raises(ValueError, match="held-out family"):
        load_plan(bad)


@pytest.mark.parametrize("name", ["hit-s.pt", "hit-s-ba.pt", "vlstm.pt", "hit-s-scene.pt", "hit-s-scene-strided.pt"])
def test_shipped_models_never_trained_on_the_held_out_family_or_a_test_period(name):
    from hit.checkpoint import load_checkpoint

    tcfg = load_checkpoint(WEIGHTS_DIR / name)[1]["extra"]["train_config"]
    sources = tcfg["train_sources"]
    plan = load_plan()
    held = {s.source for s in plan.of("test")}
    names = {str(k).split(":", 1)[-1] for k in sources}
    assert names and not names & held
    assert {s.source for s in plan.of("train")} <= names  # it did train on the plan's training scenes
