"""`hit-edge train --init`: fine-tuning starts from the checkpoint's weights, statistics and loss
weights, refuses another architecture or criteria, and records where it came from and what it saw."""
from __future__ import annotations

import argparse
import hashlib
import json

import numpy as np
import pytest
import torch

from hit.checkpoint import load_checkpoint
from hit.errors import ConfigError, ModelLoadError
from test_model_overfit import save_synthetic_windows

torch.set_num_threads(1)
QUIET = dict(progress=False, log=lambda *_: None)


def _renamed(src, dst, source_name):
    """A copy of the windows file ``src`` whose only recording is called ``source_name``."""
    from hit.data.windows import Windows, load_windows, save_windows

    w = load_windows(src)
    return save_windows(dst, Windows(**w.arrays(), sources=(source_name,)))


@pytest.fixture(scope="module")
def init_run(tmp_path_factory):
    """A tiny trained HiT (S) checkpoint (the init) and a different recording to fine-tune on."""
    from hit.train import TrainConfig, train_main

    d = tmp_path_factory.mktemp("ft")
    base = save_synthetic_windows(d / "base.npz", B=96, seed=3)
    train_main(TrainConfig(model="hit", epochs=1, batch_size=16, threads=1), [base], d / "init", **QUIET)
    mine = _renamed(save_synthetic_windows(d / "raw.npz", B=96, seed=11), d / "mine.npz", "my-recording")
    return d / "init" / "best.pt", mine


def _state(path):
    return load_checkpoint(path)[0].state_dict()


def test_finetune_starts_from_the_init_weights(init_run, tmp_path):
    """At a vanishing learning rate the fine-tuned weights stay the init's (within 1e-9; a fresh
    model of the same seed is far away), and the init's validation score, taken before the
    first step, is the init model's own on these windows."""
    from hit.losses import HiTLoss, loss_config_for
    from hit.train import TrainConfig, load_window_data, train_main, validate

    ck, mine = init_run
    cfg = TrainConfig(model="hit", epochs=1, batch_size=16, threads=1, lr=1e-12, lr_min=1e-12)
    res = train_main(cfg, [mine], tmp_path / "ft", init=ck, **QUIET)
    init, tuned = _state(ck), _state(tmp_path / "ft" / "last.pt")
    assert max(float((init[k].float() - tuned[k].float()).abs().max()) for k in init) < 1e-9
    train_main(TrainConfig(model="hit", epochs=1, batch_size=16, threads=1, lr=1e-12, lr_min=1e-12), [mine],
               tmp_path / "scratch", **QUIET)
    scratch = _state(tmp_path / "scratch" / "last.pt")
    assert max(float((init[k].float() - scratch[k].float()).abs().max()) for k in init) > 1e-2

    model, payload = load_checkpoint(ck)
    loss_fn = HiTLoss(loss_config_for(model.cfg))
    loss_fn.load_state_dict(payload["extra"]["loss_state"])
    ref = validate(model, loss_fn, load_window_data([mine], 1, 5000, cfg.seed + 1, threads=1, progress=False))
    for k, v in ref.items():
        assert res["init_val"][k] == pytest.approx(v, rel=1e-6), k
        assert res["history"][0][k] == pytest.approx(v, rel=1e-5), k  # one epoch at lr 1e-12 changed nothing


def test_finetune_changes_weights_keeps_statistics_and_records_its_origin(init_run, tmp_path):
    from hit.model import behavior_stats
    from hit.train import TrainConfig, load_window_data, train_main

    ck, mine = init_run
    cfg = TrainConfig(model="hit", epochs=1, batch_size=16, threads=1, lr=1e-3)
    res = train_main(cfg, [mine], tmp_path / "ft", init=ck, **QUIET)
    init_model, _ = load_checkpoint(ck)
    tuned, payload = load_checkpoint(tmp_path / "ft" / "best.pt")
    init = init_model.state_dict()
    assert any(not torch.equal(init[k], v) for k, v in tuned.state_dict().items() if k not in ("beh_mean", "beh_std"))
    # the behavior statistics are the init's, although these windows' own would differ
    assert torch.equal(tuned.beh_mean, init_model.beh_mean) and torch.equal(tuned.beh_std, init_model.beh_std)
    train = load_window_data([mine], 0, threads=1, progress=False)
    own_mean, _ = behavior_stats(train.features["bie"], train.features["bfe"], train.hist_mask)
    assert not np.allclose(own_mean, init_model.beh_mean.numpy(), atol=1e-4)

    sha = hashlib.sha256(ck.read_bytes()).hexdigest()
    for path in ("best.pt", "last.pt"):
        tc = load_checkpoint(tmp_path / "ft" / path)[1]["extra"]["train_config"]
        assert tc["init"] == {"path": str(ck), "sha256": sha}
        assert tc["train_sources"] == {"my-recording": 32}  # split 0 of mine only: the init's recording is not in it
        assert tc["model"] == "hit" and tc["criteria"] == "centrality"
    hist = json.loads((tmp_path / "ft" / "history.json").read_text())
    assert hist["init"]["sha256"] == sha and hist["train_sources"] == {"my-recording": 32}
    assert set(hist["init_val"]) >= {f"val_rmse_{h}s" for h in range(1, 6)}
    TrainConfig(**hist["train_config"])  # history.json's train_config stays a TrainConfig (behavior_oracle reads it)
    assert res["init"] == {"path": str(ck), "sha256": sha}

    # a resume must continue the same fine-tune: without --init (or from another checkpoint) it refuses
    with pytest.raises(ModelLoadError, match="init"):
        train_main(TrainConfig(model="hit", epochs=2, batch_size=16, threads=1, lr=1e-3), [mine], tmp_path / "ft",
                   resume=True, **QUIET)


def test_finetune_refuses_another_model_or_criteria(init_run, tmp_path, capsys):
    from hit.cli import main
    from hit.train import TrainConfig, read_init, train_main

    ck, mine = init_run
    rc = main(["train", "--init", str(ck), str(mine), "--model", "hit-ba", "--out", str(tmp_path / "x"),
               "--threads", "1", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and "--model hit-ba disagrees with --init" in err and "use_behavior=False" in err
    assert not (tmp_path / "x" / "last.pt").exists()
    for bad in ("hit-scene", "hit-scene-strided", "vlstm"):
        with pytest.raises(ConfigError, match=f"--model {bad} disagrees"):
            read_init(ck, bad)
    with pytest.raises(ConfigError, match="criteria"):
        read_init(ck, criteria="kinematic")
    with pytest.raises(ConfigError, match="disagrees"):  # the library path checks too
        train_main(TrainConfig(model="hit-ba", epochs=1, batch_size=16, threads=1), [mine], tmp_path / "y",
                   init=ck, **QUIET)
    assert read_init(ck).model == "hit" and read_init(ck, "hit-init0").model == "hit-init0"  # same architecture


def test_finetune_cli_defaults():
    from hit.train import FINETUNE_DEFAULTS, TrainConfig, add_arguments, config_from_args
    from hit.paths import REPO_ROOT

    p = argparse.ArgumentParser()
    add_arguments(p)
    shipped = str(REPO_ROOT / "hit" / "weights" / "hit-s-scene-strided.pt")
    cfg, init = config_from_args(p.parse_args(["w.npz", "--out", "o", "--init", shipped]))
    assert (cfg.lr, cfg.epochs) == (FINETUNE_DEFAULTS["lr"], FINETUNE_DEFAULTS["epochs"])
    assert cfg.model == "hit-scene-strided"
    assert init.sha256 == hashlib.sha256(open(shipped, "rb").read()).hexdigest()
    cfg, _ = config_from_args(p.parse_args(["w.npz", "--out", "o", "--init", shipped, "--lr", "5e-6", "--epochs", "2"]))
    assert (cfg.lr, cfg.lr_min, cfg.epochs) == (5e-6, 5e-6, 2)  # the floor follows a rate below it
    cfg, init = config_from_args(p.parse_args(["w.npz", "--out", "o"]))
    d = TrainConfig()
    assert init is None and (cfg.lr, cfg.lr_min, cfg.epochs, cfg.model) == (d.lr, d.lr_min, d.epochs, d.model)
