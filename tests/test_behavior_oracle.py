"""calibration.behavior_oracle: the oracle channel holds each node's generator aggressiveness, the
training run really sees it, and the report compares the three models on the same windows."""
import json

import numpy as np
import pytest

from calibration.behavior_oracle import (
    NEUTRAL,
    ORACLE_CHANNEL,
    markdown,
    node_aggressiveness,
    oracle_features,
    run_oracle,
    scene_drivers,
    with_oracle,
)


def test_node_aggressiveness_looks_up_each_node_and_falls_back_to_neutral():
    drivers = {"sumo-a": {3: 0.9, 4: 0.1}, "sumo-b": {3: 0.4}}
    node_ids = np.array([[3, 4, -1], [3, 7, 4], [3, 4, 3]])
    source = np.array(["w.npz:sumo-a", "w.npz:sumo-b", "x.npz:us101"])
    got = node_aggressiveness(node_ids, source, drivers)
    want = np.array([[0.9, 0.1, NEUTRAL],            # -1 (absent): no record
                     [0.4, NEUTRAL, NEUTRAL],        # same id 3, other scene; 7 and 4 unknown there
                     [NEUTRAL] * 3], np.float32)     # a source without drivers (US-101)
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, want)


def test_oracle_features_replace_one_channel_at_every_step_and_nothing_else():
    rng = np.random.default_rng(0)
    W, T, N = 4, 16, 5
    feats = {"bie": rng.random((W, T, N, 3), dtype=np.float32), "bfe": rng.random((W, T, N, 3), dtype=np.float32),
             "polar": rng.random((W, T, N, 4), dtype=np.float32), "H": rng.random((W, N, 3), dtype=np.float32)}
    before = {k: v.copy() for k, v in feats.items()}
    aggr = rng.random((W, N)).astype(np.float32)
    out = oracle_features(feats, aggr)
    for k in feats:
        np.testing.assert_array_equal(feats[k], before[k])  # input untouched
    for k in ("bie", "bfe"):
        np.testing.assert_allclose(np.log1p(out[k][..., ORACLE_CHANNEL]), 2 * np.broadcast_to(aggr[:, None], (W, T, N)),
                                   rtol=1e-6)
        others = [c for c in range(3) if c != ORACLE_CHANNEL]
        np.testing.assert_array_equal(out[k][..., others], feats[k][..., others])
    np.testing.assert_array_equal(out["polar"], feats["polar"])
    np.testing.assert_array_equal(out["H"], feats["H"])


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A miniature scripts/train_all.sh directory: one 1-minute SUMO scene, its windows as every
    windows file, hit and hit-ba trained for one short epoch."""
    from hit.data.store import load_tracks
    from hit.data.windows import WindowConfig, make_windows, save_windows
    from hit.sim.generate import generate_scene
    from hit.sim.scenario import SceneConfig
    from hit.train import TrainConfig, train_main

    d = tmp_path_factory.mktemp("run")
    generate_scene(SceneConfig(minutes=1.0, warmup_s=30.0, seed=5), d / "sim" / "us101-s5", progress=False)
    # a 1-minute scene is too short for a time split with 8 s guards: split by vehicle
    w = make_windows(load_tracks(d / "sim" / "us101-s5" / "tracks.npz"), WindowConfig(stride=5, split_by="vehicle"),
                     progress=False)
    for name in ("w-sim-train", "w-us101", "w-sim-test"):
        save_windows(d / f"{name}.npz", w)
    for model in ("hit", "hit-ba"):
        train_main(TrainConfig(model=model, epochs=1, batch_size=16, threads=1, epoch_windows=32, max_val_windows=32),
                   [d / "w-sim-train.npz"], d / model, progress=False, log=lambda *_: None)
    return d


def test_scene_drivers_are_keyed_by_the_windows_source_names(run_dir):
    from hit.data.windows import load_windows

    drivers = scene_drivers(run_dir / "sim")
    w = load_windows(run_dir / "w-sim-test.npz")
    assert set(drivers) == set(w.sources)
    table = drivers[w.sources[0]]
    present = w.node_ids[w.node_ids >= 0]
    assert np.isin(present, list(table)).mean() > 0.95  # observed vehicles have a record
    assert all(0.0 <= a <= 1.0 for a in table.values())


def test_the_hook_aligns_node_ids_with_a_seeded_subset(run_dir):
    """load_window_data's node_ids follow its split filter and seeded subset, so the oracle value of
    node n of window i is the driver of that node's track."""
    from hit.data.windows import load_windows
    from hit.train import load_window_data

    w = load_windows(run_dir / "w-sim-train.npz")
    data = load_window_data([run_dir / "w-sim-train.npz"], 0, max_windows=20, seed=4, threads=1, progress=False)
    drivers = scene_drivers(run_dir / "sim")
    got = with_oracle(drivers)(data)
    table = drivers[w.sources[0]]
    for i in range(len(data)):
        j = int(np.flatnonzero((w.hist == data.hist[i]).all(axis=(1, 2, 3)))[0])  # the same window in the file
        np.testing.assert_array_equal(data.node_ids[i], w.node_ids[j])
        for n, tid in enumerate(w.node_ids[j]):
            if tid >= 0 and data.hist_mask[i, -1, n]:
                assert np.log1p(got.features["bie"][i, -1, n, ORACLE_CHANNEL]) == pytest.approx(
                    2 * table.get(int(tid), NEUTRAL), rel=1e-5)


def test_run_oracle_trains_on_the_oracle_and_reports_three_models(run_dir, tmp_path):
    report = run_oracle(run_dir, tmp_path, epochs=1, epoch_windows=32, progress=False)
    assert list(report["results"]) == ["hit-ba", "hit", "oracle"]
    assert report["train_config"]["epochs"] == 1 and report["train_config"]["model"] == "hit"
    saved = json.loads((tmp_path / "oracle.json").read_text())
    assert saved["windows"] == report["windows"] > 0
    assert (tmp_path / "oracle.md").read_text() == markdown(report)
    # the training data carried the oracle: the fitted log1p mean of the channel is 2·mean(aggressiveness)
    from hit.train import load_window_data
    data = load_window_data([run_dir / "w-sim-train.npz"], 0, threads=1, progress=False)
    aggr = node_aggressiveness(data.node_ids, data.source, scene_drivers(run_dir / "sim"))
    want = 2 * np.broadcast_to(aggr[:, None], data.hist_mask.shape)[data.hist_mask].mean()
    from hit.checkpoint import load_checkpoint
    mean = load_checkpoint(tmp_path / "oracle" / "best.pt")[0].beh_mean
    assert float(mean[ORACLE_CHANNEL]) == pytest.approx(want, rel=1e-4)
    assert float(mean[3 + ORACLE_CHANNEL]) == pytest.approx(want, rel=1e-4)
