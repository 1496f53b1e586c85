"""scripts/compare_runs.py: the ±3 % reproduction check (worst horizon, exit code)."""
import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "compare_runs.py"
spec = importlib.util.spec_from_file_location("compare_runs", SCRIPT)
compare_runs = importlib.util.module_from_spec(spec)
spec.loader.exec_module(compare_runs)


def _run(root: Path, rmse: dict[str, list[float]]) -> Path:
    root.mkdir(parents=True)
    res = {m: {f"rmse_{t}s": v for t, v in zip((1, 2, 3, 4, 5), vals)} for m, vals in rmse.items()}
    sets = {d: {"results": res} for d in ("us101", "sim")}
    (root / "test-report.json").write_text(json.dumps({"test_sets": sets}))
    return root


@pytest.mark.parametrize("b5, ok", [(5.14, True), (5.16, False), (4.86, True), (4.84, False)])
def test_worst_horizon_decides(tmp_path, b5, ok):
    a = _run(tmp_path / "a", {"hit": [0.5, 1.0, 2.0, 3.0, 5.0], "only_a": [1, 1, 1, 1, 1]})
    b = _run(tmp_path / "b", {"hit": [0.5, 1.01, 2.0, 3.0, b5]})
    rows = compare_runs.worst_changes(a, b)
    assert [(m, t) for _, m, _, t in rows] == [("hit", 5), ("hit", 5)]       # models in both runs only
    assert rows[0][2] == pytest.approx(100 * (b5 / 5.0 - 1))
    assert compare_runs.main([str(a), str(b)]) == (0 if ok else 1)


def test_missing_run_is_an_error(tmp_path, capsys):
    assert compare_runs.main([str(tmp_path / "nope"), str(tmp_path / "nope2")]) == 2
    assert "error" in capsys.readouterr().err
