"""The model card's numbers were produced from the shipped files.

``hit/weights/card-metrics.json`` (written with MODEL_CARD.md by ``scripts/model_card.py card``) holds
every number of the card and the sha256 of every file it scored. This test fails when a shipped
model file changed after the card was written, when a shipped model file was never scored, when
the card's tables are not the ones the JSON renders to, or when the files in hit/weights no longer
give the card's fingerprint: RMSE at 1-5 s on the first 128 windows of the US-101 temporal test
period, recomputed here from the shipped extract.
"""
from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from scripts.model_card import metrics_tables, scored_files  # noqa: E402

from calibration.card_eval import FINGERPRINT_WINDOWS, sha256  # noqa: E402
from hit.paths import WEIGHTS_DIR, us101_extract  # noqa: E402

CARD = WEIGHTS_DIR / "MODEL_CARD.md"
METRICS = json.loads((WEIGHTS_DIR / "card-metrics.json").read_text())


def test_every_shipped_model_file_was_scored_as_it_is_now():
    files = scored_files(WEIGHTS_DIR)
    assert set(files) == set(METRICS["sha256"]), "scored files differ from the shipped ones: rerun model_card.py card"
    for name, path in files.items():
        assert sha256(path) == METRICS["sha256"][name], f"{name} changed after the card was written"


def test_card_tables_are_the_json_rendered():
    text = CARD.read_text()
    for key, ts in METRICS["test_sets"].items():
        assert metrics_tables(ts) in text, key
        assert set(ts["results"]) >= {"CV", "CA", *METRICS["sha256"]}


@pytest.fixture(scope="module")
def fingerprint_windows():
    """The first FINGERPRINT_WINDOWS test windows of the extract, cut as scripts/train_all.sh cuts them."""
    from hit.data.loaders import load
    from hit.data.windows import WindowConfig, make_windows
    from hit.train import WindowData, featurize

    w = make_windows(load(us101_extract())[0], WindowConfig(), progress=False)
    w = w.take(np.flatnonzero(w.split == 2)[:FINGERPRINT_WINDOWS])
    hist, mask = w.hist, w.hist_mask
    return WindowData(hist, mask, w.fut, w.lat.astype(np.int64), w.lon.astype(np.int64),
                      featurize(hist, mask, 1, progress=False), np.array(w.sources)[w.source], w.node_ids)


@pytest.mark.parametrize("name", sorted(METRICS["fingerprint"]))
def test_shipped_file_reproduces_the_card_fingerprint(name, fingerprint_windows):
    from hit.metrics import rmse_at

    path = WEIGHTS_DIR / name
    data = fingerprint_windows
    if path.suffix == ".onnx":
        from calibration.profile_eval import onnx_predict

        traj, logp = onnx_predict(path, data, threads=1)
        logp = np.where(np.isfinite(traj[:, :, 0, 0]), logp, -np.inf)  # 3-mode graphs: decoded modes only
    else:
        from hit.checkpoint import load_checkpoint
        from hit.model import HiT
        from hit.train import predict

        model, _ = load_checkpoint(path)
        d = data if isinstance(model, HiT) else replace(data, features=None)
        traj, logp, _, _ = predict(model, d)
    ml = traj[np.arange(len(traj)), logp.argmax(axis=1), :, :2]
    got = list(rmse_at(ml, data.fut).values())
    assert np.allclose(got, METRICS["fingerprint"][name], rtol=1e-4, atol=1e-5), (name, got)
