"""Train HiT (S), its -BA ablation or V-LSTM on paper-protocol windows (paper §5.1).

  hit-edge train WINDOWS.npz... --out DIR [--model hit|hit-ba|vlstm] [--epochs 12] ...
  hit-edge train --init CHECKPOINT.pt WINDOWS.npz... --out DIR [--lr 1e-4] [--epochs 4] ...   (fine-tune)

WINDOWS.npz are files written by ``hit-edge data windows`` (``hit.data.windows``).
From every file the windows of split 0 train and split 1 validate; split 2 (test) is
never read here. The behavior features are computed by the numba featurizer
(``featurizer.api.featurize_windows``) in this process (nothing is cached on disk), with the
score criteria of ``--criteria`` (``FeaturizerConfig.criteria``: "centrality", the paper's
centrality derivatives, or "kinematic", ``featurizer.kernels_kinematic``); the choice is stored in
every checkpoint (``extra.train_config.criteria``) and ``hit-edge eval`` featurizes with it.

Recipe (paper §5.1 "Training and Implementation Details", App. F): Adam, learning rate
1e-3 annealed to 1e-5 by CosineAnnealingWarmRestarts (stepped per batch, restart every
``--restart-epochs``), batch 128, gradient-norm clipping, loss = Kendall-weighted
bivariate NLL + MSE + maneuver CE (``hit.losses``), a fixed seed. After every epoch the
validation split is scored (RMSE at 1-5 s of the most likely *predicted* mode); the best
epoch is kept as DIR/best.pt, the latest full state (model, optimiser, scheduler, loss
weights, history) as DIR/last.pt, which ``--resume`` continues from.

Stopping. Early stopping is checked **only at the end of a CAWR cycle** (epochs
``restart_epochs``, 2·``restart_epochs``, ...), where the learning rate is at its floor:
epochs right after a restart run at the full rate and are expected to score worse (the
first shipped HiT stopped at epoch 10, two epochs after a restart, with patience 3 and
its best at epoch 7). Training stops at a cycle end when the last ``--patience`` epochs
brought no improvement (default = one cycle). ``--time-limit-min`` is a safety net: the
epoch is cut short, validated and saved to last.pt (a resume starts the next one), but a
cut epoch is never taken as best.pt, because where it was cut depends on the machine's
speed; so best.pt, and the shipped numbers, depend only on the seed and the data.

Step budget: ``--epoch-windows W`` makes an epoch a fresh seeded draw of W training windows
(without replacement) instead of a full pass, so the number of optimiser steps, and the
wall time, is fixed and small while every window is still drawn across the epochs
(``scripts/train_all.sh`` uses it to stay within its 60 min on a shared 2-core machine).

Loss: ``hit.losses.HiTLoss`` with ``--selected-weight`` (NLL + MSE also on the model's own
most likely mode, the one evaluation reports; see ``hit.losses``).

Batches are trimmed to the largest number of nodes present in them (absent slots are
trailing); the model's output does not depend on absent slots (tests/test_model.py),
so this is exact and saves most of the cost on sparse data (US-101: ~2 nodes of 25).

Fine-tuning (``--init CHECKPOINT``, docs/finetune.md): training starts from a trained checkpoint's
weights instead of a seeded initialisation. The model is the checkpoint's own (kind and config,
pruned sizes included; ``--model``, if given, must name the same architecture, else ConfigError),
and so are its featurizer criteria (``--criteria`` must agree). Kept from the checkpoint as well:

* its behavior-input statistics (``HiT.beh_mean``/``beh_std``, the log1p(BIE|BFE) standardisation),
  not refitted on the new windows: every layer after the standardisation was fit to them, so
  refitting would move every behavior input before the first step and fine-tuning would not
  start from the checkpoint's function; a user's few recordings also give noisier statistics
  than the training corpus. The export bakes whatever the checkpoint holds into the ONNX graph
  (``quant.export.ExportBehavior``), so the deployed graph matches the fine-tuned checkpoint;
* its loss weights (``loss_state``, the Kendall log-variances): the first steps balance NLL and
  MSE as the checkpoint converged to, instead of restarting both weights at 1.

The optimiser and the CAWR schedule start fresh, with fine-tuning defaults ``FINETUNE_DEFAULTS``
(learning rate 1e-4, 4 epochs = one CAWR cycle) unless ``--lr``/``--epochs`` are given. Before the
first step the checkpoint is scored on the new validation split (``init_val`` in history.json and
the log), so a run shows whether fine-tuning helped at all.

What trained a checkpoint: ``extra.train_config`` holds ``TrainConfig`` as a dict plus
``TRAIN_RECORD_KEYS``: ``init`` (None, or ``{"path", "sha256"}`` of the ``--init`` checkpoint) and
``train_sources`` (source name -> number of training windows (split 0) of that recording, sorted by
name: the scenes and recordings a model saw; every other source it never trained on). history.json
has both beside its ``train_config`` (which stays a pure ``TrainConfig`` dict).
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from featurizer.config import (
    CRITERIA as FEATURIZER_CRITERIA,  # numpy only (the kernels import numba)
)
from hit.config_checks import bad, check_fields, checked
from hit.errors import ConfigError, DataFormatError, ModelLoadError
from hit.paths import file_sha256
from hit.losses import HiTLoss, LossTerms, loss_config_for
from hit.checkpoint import MODELS, build_model, load_checkpoint, save_checkpoint
from hit.model import (
    HiT,
    behavior_stats,
    model_inputs,
    most_likely,
)

# HiT (S) starts its behavior gate at 1 (HiTConfig.beh_gate_init: 2-3 % better on SUMO than PyTorch's
# default init, docs/behavior-check.md; "hit-init0" keeps the default init, to reproduce weights trained with it);
# the scene-level variants keep the default init their shipped weights were trained with.
MODEL_CHOICES = {
    "hit": ("hit", {"beh_gate_init": 1.0}),
    "hit-init0": ("hit", {}),
    "hit-ba": ("hit", {"use_behavior": False}),
    "hit-scene": ("hit", {"scene_level": True}),
    "hit-scene-strided": ("hit", {"scene_level": True, "enc_stride": 4, "dec_stride": 5}),
    "vlstm": ("vlstm", {}),
}
SPLIT_NAMES = {"train": 0, "val": 1, "test": 2}
CRITERIA_CHOICES = tuple(FEATURIZER_CRITERIA)  # FeaturizerConfig.criteria values
#: ``--init`` runs: the defaults of the options the user did not give (a 10x lower rate than from
#: scratch, one CAWR cycle); the floor ``lr_min`` is min(1e-5, lr) unless given
FINETUNE_DEFAULTS = {"lr": 1e-4, "epochs": 4}
#: model config fields that only shape the initial weights: irrelevant once weights are loaded
INIT_ONLY_FIELDS = ("beh_gate_init",)
#: keys of a checkpoint's ``extra.train_config`` beyond the ``TrainConfig`` fields (module docstring)
TRAIN_RECORD_KEYS = ("init", "train_sources")


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run (stored in every checkpoint)."""

    model: str = checked("hit", choices=tuple(MODEL_CHOICES))  # a MODEL_CHOICES key
    epochs: int = checked(12, integer=True, ge=1)  # paper: 12 on NGSIM/highD
    batch_size: int = checked(128, integer=True, ge=1)  # paper: 128
    lr: float = checked(1e-3, gt=0)
    lr_min: float = checked(1e-5, gt=0)  # <= lr
    restart_epochs: int = checked(4, integer=True, ge=1)  # CAWR T_0, epochs; early stopping is checked at cycle ends only
    grad_clip: float = checked(5.0, gt=0)  # max global gradient norm
    seed: int = 0
    patience: int = checked(4, integer=True, ge=1)  # epochs without validation improvement before stopping (checked at cycle ends)
    max_train_windows: int = checked(0, integer=True, ge=0)  # 0 = all; else a seeded random subset
    epoch_windows: int = checked(0, integer=True, ge=0)  # windows per epoch, a new seeded draw without replacement each epoch; 0 = all
    max_val_windows: int = checked(5000, integer=True, ge=0)
    threads: int = checked(2, integer=True, ge=1)  # torch and numba threads
    time_limit_min: float = 0.0  # 0 = none
    selected_weight: float = checked(1.0, ge=0)  # hit.losses.LossConfig.selected_weight (0 = CS-LSTM's ground-truth mode only)
    criteria: str = checked("centrality", choices=CRITERIA_CHOICES)  # featurizer score criteria (FeaturizerConfig.criteria)

    def __post_init__(self):
        check_fields(self)
        if not self.lr_min <= self.lr:
            bad(self, "lr_min", f"must be <= lr={self.lr}")


def checkpoint_criteria(payload: dict) -> str:
    """The featurizer criteria a checkpoint was trained with (``extra.train_config.criteria``);
    checkpoints written before the option existed mean "centrality"."""
    crit = payload.get("extra", {}).get("train_config", {}).get("criteria", "centrality")
    if crit not in CRITERIA_CHOICES:
        raise ModelLoadError(f"checkpoint train_config.criteria={crit!r}: choose from {list(CRITERIA_CHOICES)}")
    return crit



def _architecture_fields(kind: str) -> tuple[str, ...]:
    """The model config fields that tell the ``MODEL_CHOICES`` of ``kind`` apart, init-only ones excluded."""
    keys = {k for kd, over in MODEL_CHOICES.values() if kd == kind for k in over}
    return tuple(sorted(keys - set(INIT_ONLY_FIELDS)))


def model_choice_differences(choice: str, kind: str, config: dict) -> list[str]:
    """How the architecture ``MODEL_CHOICES[choice]`` differs from a checkpoint's (``kind``, model
    ``config`` dict): ``"field=choice value vs the checkpoint's value"`` lines, [] when it is the same
    architecture. Pruned sizes and init-only fields (``INIT_ONLY_FIELDS``) are not compared."""
    want_kind, over = MODEL_CHOICES[choice]
    if want_kind != kind:
        return [f"kind={want_kind!r} vs the checkpoint's {kind!r}"]
    default = asdict(MODELS[kind][0]())
    out = []
    for k in _architecture_fields(kind):
        want, have = over.get(k, default[k]), config.get(k, default[k])
        if want != have:
            out.append(f"{k}={want!r} vs the checkpoint's {have!r}")
    return out


@dataclass(frozen=True)
class InitCheckpoint:
    """What fine-tuning takes from ``path`` (``read_init``): model = its ``MODEL_CHOICES`` key,
    criteria = its featurizer criteria, sha256 of the file (recorded in ``train_config.init``)."""

    path: str
    sha256: str
    model: str
    criteria: str

    def record(self) -> dict[str, str]:
        return {"path": self.path, "sha256": self.sha256}


def read_init(path, model: str | None = None, criteria: str | None = None) -> InitCheckpoint:
    """The checkpoint ``path`` as a fine-tuning start (``hit-edge train --init``).

    ``model`` / ``criteria``: what the user asked for (None = take the checkpoint's). The model
    label is the checkpoint's ``train_config.model`` (else the ``MODEL_CHOICES`` key whose
    architecture it has). ConfigError when ``model`` names another architecture
    (``model_choice_differences``) or ``criteria`` differs from the checkpoint's; ModelLoadError
    for an unreadable checkpoint or one made for another protocol (``load_checkpoint``)."""
    _, payload = load_checkpoint(path)
    kind, config = payload["kind"], payload["config"]
    label = payload.get("extra", {}).get("train_config", {}).get("model")
    if label not in MODEL_CHOICES or model_choice_differences(label, kind, config):
        fits = sorted((c for c in MODEL_CHOICES if not model_choice_differences(c, kind, config)),
                      key=lambda c: -len(MODEL_CHOICES[c][1]))
        if not fits:
            raise ModelLoadError(f"{path}: its {kind} architecture matches no --model choice "
                                 f"({', '.join(MODEL_CHOICES)})")
        label = fits[0]
    if model is not None:
        diff = model_choice_differences(model, kind, config)
        if diff:
            raise ConfigError(f"--model {model} disagrees with --init {path}, a {label} checkpoint ("
                              + "; ".join(diff) + "): fine-tuning keeps the checkpoint's model; "
                              f"leave --model out or pass --model {label}")
    crit = checkpoint_criteria(payload)
    if criteria is not None and criteria != crit:
        raise ConfigError(f"--criteria {criteria} disagrees with --init {path}, trained with criteria {crit}: "
                          "its behavior inputs mean what that criteria computes; leave --criteria out")
    return InitCheckpoint(str(path), file_sha256(path), model if model is not None else label, crit)


# ------------------------------------------------------------------------------ data

@dataclass
class WindowData:
    """Windows + featurizer outputs as numpy arrays, one row per window (W).

    hist (W,T,N,6) float32, hist_mask (W,T,N) bool, fut (W,F,2) float32 m, lat/lon (W,) int64,
    features: dict polar/bie/bfe/H (float32) or None (models that ignore them),
    source (W,) str: the source file and recording of each window; node_ids (W,N) int64: track id
    of each node (-1 absent; ``hit.data.windows``), None when not loaded from windows files.
    """

    hist: np.ndarray
    hist_mask: np.ndarray
    fut: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    features: dict[str, np.ndarray] | None
    source: np.ndarray
    node_ids: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.hist.shape[0])

    def batch(self, idx: np.ndarray, trim: bool = True):
        """(inputs dict for the model, fut, lat, lon) tensors of windows ``idx``; nodes trimmed to the present ones."""
        n = self.hist.shape[2]
        if trim:
            present = self.hist_mask[idx].any(axis=1)  # (b,N)
            cols = np.flatnonzero(present.any(axis=0))
            n = int(cols[-1]) + 1 if cols.size else 1
        win = {"hist": self.hist[idx, :, :n], "hist_mask": self.hist_mask[idx, :, :n]}
        feats = None
        if self.features is not None:
            feats = {k: (v[idx, :n] if k == "H" else v[idx, :, :n]) for k, v in self.features.items()}
        return (model_inputs(win, feats), torch.from_numpy(self.fut[idx]),
                torch.from_numpy(self.lat[idx]), torch.from_numpy(self.lon[idx]))


FEATURE_KEYS = ("polar", "bie", "bfe", "H")


def featurize(hist: np.ndarray, hist_mask: np.ndarray, threads: int, chunk: int = 8192,
              progress: bool = True, criteria: str = "centrality") -> dict[str, np.ndarray]:
    """Featurizer outputs the model reads (``FEATURE_KEYS``), computed in chunks to bound memory.

    ``criteria``: ``FeaturizerConfig.criteria`` (with that criteria's default calibration)."""
    from featurizer.api import featurize_windows  # numba; imported only when needed
    from featurizer.config import FeaturizerConfig

    fcfg = FeaturizerConfig(criteria=criteria)
    W = hist.shape[0]
    out: dict[str, np.ndarray] = {}
    for s in tqdm(range(0, W, chunk), desc="featurize", unit="chunk", disable=not progress or W <= chunk):
        f = featurize_windows(hist[s:s + chunk], hist_mask[s:s + chunk], fcfg, n_threads=threads)
        for k in FEATURE_KEYS:
            v = getattr(f, k)
            if k not in out:
                out[k] = np.empty((W,) + v.shape[1:], np.float32)
            out[k][s:s + chunk] = v
    return out


def load_window_data(paths, split: int | None, max_windows: int = 0, seed: int = 0, with_features: bool = True,
                     threads: int = 2, progress: bool = True, criteria: str = "centrality") -> WindowData:
    """Windows of ``split`` (None = all) from every file, optionally a seeded subset, with features
    (featurizer ``criteria``, see :func:`featurize`)."""
    from hit.data.windows import load_windows  # numpy only

    parts = []
    for p in paths:
        w = load_windows(p)
        sel = np.flatnonzero(w.split == split) if split is not None else np.arange(len(w))
        names = np.array([f"{Path(p).name}:{s}" for s in w.sources])
        parts.append((w.hist[sel], w.hist_mask[sel], w.fut[sel], w.lat[sel], w.lon[sel], names[w.source[sel]],
                      w.node_ids[sel]))
    if not parts:
        raise ConfigError("no windows files given")
    cols = [np.concatenate([p[i] for p in parts]) for i in range(len(parts[0]))]
    if len(cols[0]) == 0:
        raise DataFormatError(", ".join(map(str, paths)), f"no windows of split {split}")
    if max_windows and len(cols[0]) > max_windows:
        keep = np.sort(np.random.default_rng(seed).choice(len(cols[0]), max_windows, replace=False))
        cols = [c[keep] for c in cols]
    hist, mask, fut, lat, lon, source, node_ids = cols
    feats = featurize(hist, mask, threads, progress=progress, criteria=criteria) if with_features else None
    return WindowData(hist, mask, fut, lat.astype(np.int64), lon.astype(np.int64), feats, source, node_ids)


def train_sources(data: WindowData, paths) -> dict[str, int]:
    """Windows of ``data`` per recording, sorted by name: the source names the windows files carry
    (``Windows.sources``, without the ``FILE:`` prefix of ``WindowData.source``), summed over files."""
    prefixes = sorted({f"{Path(p).name}:" for p in paths}, key=len, reverse=True)
    out: dict[str, int] = {}
    labels, counts = np.unique(data.source, return_counts=True)
    for label, n in zip(labels.tolist(), counts.tolist()):
        pre = next((p for p in prefixes if label.startswith(p)), "")
        out[label[len(pre):]] = out.get(label[len(pre):], 0) + int(n)
    return dict(sorted(out.items()))


# ------------------------------------------------------------------------------ scoring

@torch.no_grad()
def predict(model, data: WindowData, batch_size: int = 256, progress: bool = False, desc: str = "predict"):
    """Run ``model`` over ``data``: (traj (W,M,F,5), mode_logp (W,M), lat_logits (W,3)|None, lon_logits|None) numpy."""
    model.eval()
    trajs, logps, lats, lons = [], [], [], []
    for s in tqdm(range(0, len(data), batch_size), desc=desc, unit="batch", disable=not progress):
        inp, _, _, _ = data.batch(np.arange(s, min(s + batch_size, len(data))))
        out = model(**inp)
        trajs.append(out.traj.numpy())
        logps.append(out.mode_logp.numpy())
        if out.lat_logits is not None:
            lats.append(out.lat_logits.numpy())
            lons.append(out.lon_logits.numpy())
    cat = np.concatenate
    return cat(trajs), cat(logps), (cat(lats) if lats else None), (cat(lons) if lons else None)


@torch.no_grad()
def validate(model, loss_fn: HiTLoss, data: WindowData, batch_size: int = 256) -> dict[str, float]:
    """Mean loss terms and RMSE at 1..5 s (most likely predicted mode) on ``data``."""
    from hit.metrics import rmse_at

    model.eval()
    sums: dict[str, float] = {}
    preds = []
    for s in range(0, len(data), batch_size):
        idx = np.arange(s, min(s + batch_size, len(data)))
        inp, fut, lat, lon = data.batch(idx)
        out = model(**inp)
        terms = loss_fn(out, fut, lat, lon)
        for k, v in terms._asdict().items():
            sums[k] = sums.get(k, 0.0) + float(v) * len(idx)
        preds.append(most_likely(out)[..., :2].numpy())
    res = {f"val_{k}": v / len(data) for k, v in sums.items()}
    rmse = rmse_at(np.concatenate(preds), data.fut)
    res.update({f"val_rmse_{int(h)}s": v for h, v in rmse.items()})
    res["val_rmse_mean"] = float(np.mean(list(rmse.values())))
    return res


# ------------------------------------------------------------------------------ training

def _make_model(cfg: TrainConfig):
    kind, model_cfg = MODEL_CHOICES[cfg.model]
    torch.manual_seed(cfg.seed)
    return build_model(kind, model_cfg)


def _schedule(opt, cfg: TrainConfig):
    """CAWR in epoch units; ``step(epoch + fraction)`` after every batch."""
    return torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(opt, T_0=cfg.restart_epochs, eta_min=cfg.lr_min)


def _train_epoch(model, loss_fn: HiTLoss, opt, sched, train: WindowData, epoch: int, per_epoch: int,
                 steps_per_epoch: int, cfg: TrainConfig, t_start: float, progress: bool):
    """One training epoch (0-based ``epoch``): ``per_epoch`` windows of ``train`` in a seeded order,
    ``steps_per_epoch`` batches, the scheduler stepped after each. Stops early once the run has
    used ``cfg.time_limit_min`` since ``t_start`` (``time.perf_counter()``). Returns (window-weighted
    sums of the loss terms, windows seen, batches run, cut by the time limit). Raises ConfigError
    on a non-finite loss."""
    model.train()
    order = np.random.default_rng([cfg.seed, epoch]).permutation(len(train))[:per_epoch]
    torch.manual_seed(cfg.seed * 1000 + epoch)
    bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{cfg.epochs}", unit="batch",
               disable=not progress)
    sums, seen, cut = {"total": 0.0, "nll": 0.0, "mse": 0.0, "ce": 0.0}, 0, False
    for i in bar:
        idx = order[i * cfg.batch_size:(i + 1) * cfg.batch_size]
        inp, fut, lat, lon = train.batch(idx)
        terms: LossTerms = loss_fn(model(**inp), fut, lat, lon)
        opt.zero_grad(set_to_none=True)
        terms.total.backward()
        torch.nn.utils.clip_grad_norm_(list(model.parameters()) + list(loss_fn.parameters()), cfg.grad_clip)
        opt.step()
        sched.step(epoch + (i + 1) / steps_per_epoch)
        if not torch.isfinite(terms.total):
            raise ConfigError(f"training diverged at epoch {epoch + 1}, batch {i}: loss {float(terms.total)}")
        for k in sums:
            sums[k] += float(getattr(terms, k).detach()) * len(idx)
        seen += len(idx)
        if i % 20 == 0:
            bar.set_postfix(loss=f"{sums['total'] / seen:.3f}", mse=f"{sums['mse'] / seen:.2f}",
                            lr=f"{sched.get_last_lr()[0]:.1e}")
        if cfg.time_limit_min and time.perf_counter() - t_start > 60.0 * cfg.time_limit_min:
            cut = True
            break
    bar.close()
    return sums, seen, i + 1, cut


def _start_model(cfg: TrainConfig, init: InitCheckpoint | None):
    """(model, loss_state or None): the checkpoint's for a fine-tune, else a seeded fresh model.
    ConfigError when ``cfg.model`` / ``cfg.criteria`` disagree with the checkpoint."""
    if init is None:
        return _make_model(cfg), None
    model, payload = load_checkpoint(init.path)
    diff = model_choice_differences(cfg.model, payload["kind"], payload["config"])
    if diff:
        raise ConfigError(f"model {cfg.model} disagrees with the init checkpoint {init.path}: " + "; ".join(diff))
    if cfg.criteria != init.criteria:
        raise ConfigError(f"criteria {cfg.criteria} disagrees with the init checkpoint {init.path} "
                          f"(trained with {init.criteria})")
    if file_sha256(init.path) != init.sha256:
        raise ModelLoadError(f"{init.path}: changed since it was read (sha256 differs)")
    torch.manual_seed(cfg.seed)
    return model, payload.get("extra", {}).get("loss_state")


def _rmse_text(row: dict) -> str:
    return " ".join(f"{row[f'val_rmse_{h}s']:.2f}" for h in range(1, 6))


def train_main(cfg: TrainConfig, paths, out_dir, resume: bool = False, progress: bool = True,
               log=print, data_hook=None, init=None) -> dict[str, Any]:
    """Train on split 0 of ``paths``, validate on split 1; write DIR/{last,best}.pt and history.json.

    ``data_hook``: optional ``WindowData -> WindowData`` applied to the training and validation data
    after featurizing (studies that swap an input, e.g. ``calibration.behavior_oracle``); None = as loaded.
    ``init``: a checkpoint path (or ``read_init``'s result) to fine-tune from (module docstring);
    ``cfg.model`` and ``cfg.criteria`` must agree with it (``read_init`` makes a matching ``cfg``
    easy: ``TrainConfig(model=i.model, criteria=i.criteria, ...)``).

    Returns ``{"history": [...per epoch...], "best": {...}, "wall_s": float, "stopped": str,
    "init": None | {"path", "sha256"}, "init_val": None | {val_*}, "train_sources": {name: windows}, ...}``.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.threads)
    t_start = time.perf_counter()
    if init is not None and not isinstance(init, InitCheckpoint):
        init = read_init(init, cfg.model, cfg.criteria)
    model, init_loss_state = _start_model(cfg, init)
    needs_features = isinstance(model, HiT)  # polar comes from the featurizer too
    train = load_window_data(paths, SPLIT_NAMES["train"], cfg.max_train_windows, cfg.seed, needs_features,
                             cfg.threads, progress, cfg.criteria)
    val = load_window_data(paths, SPLIT_NAMES["val"], cfg.max_val_windows, cfg.seed + 1, needs_features,
                           cfg.threads, progress, cfg.criteria)
    sources = train_sources(train, paths)
    if data_hook is not None:
        train, val = data_hook(train), data_hook(val)
    log(f"train: {len(train):,} windows ({cfg.epoch_windows or len(train):,} per epoch) of {len(sources)} "
        f"recording(s), val: {len(val):,} windows, model {cfg.model}, "
        f"{sum(p.numel() for p in model.parameters()):,} parameters, criteria {cfg.criteria}")
    if needs_features and init is None:  # a fine-tune keeps the checkpoint's statistics (module docstring)
        model.set_behavior_stats(*behavior_stats(train.features["bie"], train.features["bfe"], train.hist_mask))
    loss_fn = HiTLoss(replace(loss_config_for(model.cfg), selected_weight=cfg.selected_weight))
    if init_loss_state is not None:
        loss_fn.load_state_dict(init_loss_state)
    record = {**asdict(cfg), "init": init.record() if init is not None else None, "train_sources": sources}
    opt = torch.optim.Adam(list(model.parameters()) + list(loss_fn.parameters()), lr=cfg.lr)
    per_epoch = min(cfg.epoch_windows, len(train)) if cfg.epoch_windows else len(train)
    steps_per_epoch = (per_epoch + cfg.batch_size - 1) // cfg.batch_size
    sched = _schedule(opt, cfg)
    history: list[dict] = []
    best = {"val_rmse_mean": float("inf"), "epoch": -1}
    start_epoch, bad_epochs, init_val = 0, 0, None
    last_path, best_path = out_dir / "last.pt", out_dir / "best.pt"
    if resume and last_path.exists():
        start_epoch, history, best, bad_epochs, init_val = _restore(last_path, record, model, loss_fn, opt, sched)
        log(f"resumed from {last_path} after epoch {start_epoch}")
    elif init is not None:
        init_val = validate(model, loss_fn, val)
        log(f"fine-tuning from {init.path} (sha256 {init.sha256[:12]}..., {init.model}): its weights, behavior "
            f"statistics and loss weights; fresh Adam + CAWR from lr {cfg.lr:g}. The init model on this "
            f"validation split: RMSE 1-5 s {_rmse_text(init_val)} m, NLL {init_val['val_nll']:.2f}")

    def extra(**kw):
        return {"train_config": record, "init_val": init_val, "loss_state": loss_fn.state_dict(), **kw}

    stopped = "epochs"
    for epoch in range(start_epoch, cfg.epochs):
        if _should_stop(epoch, bad_epochs, cfg):  # after a resume
            stopped = "early stop"
            break
        t_epoch = time.perf_counter()
        sums, seen, batches, cut = _train_epoch(model, loss_fn, opt, sched, train, epoch, per_epoch,
                                                steps_per_epoch, cfg, t_start, progress)
        row = {"epoch": epoch + 1, "batches": batches, "train_s": time.perf_counter() - t_epoch,
               **{f"train_{k}": v / max(seen, 1) for k, v in sums.items()},
               "lr": sched.get_last_lr()[0], **validate(model, loss_fn, val)}
        history.append(row)
        row["cut"] = cut
        improved = not cut and row["val_rmse_mean"] < best["val_rmse_mean"]  # a cut epoch is never best
        if improved:
            best = {"epoch": epoch + 1, **{k: v for k, v in row.items() if k.startswith("val_")}}
            bad_epochs = 0
            save_checkpoint(best_path, model, extra=extra(best=best))
        else:
            bad_epochs += 1
        save_checkpoint(last_path, model, extra=extra(
            epoch=epoch + 1, history=history, best=best, bad_epochs=bad_epochs, optimizer=opt.state_dict(),
            scheduler=sched.state_dict()))
        log(f"epoch {epoch + 1}: train loss {row['train_total']:.3f} | val RMSE 1-5 s {_rmse_text(row)}"
            f" m, val NLL {row['val_nll']:.2f}{' (best)' if improved else ''}")
        if cut:
            stopped = "time limit"
            break
        if _should_stop(epoch + 1, bad_epochs, cfg):
            stopped = "early stop"
            break
    if best["epoch"] < 0 and history:  # only a cut epoch ran: keep it rather than nothing, and say so
        best = {"epoch": history[-1]["epoch"], "cut": True,
                **{k: v for k, v in history[-1].items() if k.startswith("val_")}}
        save_checkpoint(best_path, model, extra=extra(best=best))
    wall = time.perf_counter() - t_start
    result = {"history": history, "best": best, "wall_s": wall, "stopped": stopped, "train_config": asdict(cfg),
              "init": record["init"], "init_val": init_val, "train_sources": sources,
              "train_windows": len(train), "val_windows": len(val), "paths": [str(p) for p in paths]}
    (out_dir / "history.json").write_text(json.dumps(result, indent=1) + "\n")
    log(f"done ({stopped}) in {wall / 60:.1f} min; best epoch {best['epoch']} "
        f"val RMSE mean {best['val_rmse_mean']:.3f} m -> {best_path}")
    if init_val is not None and best["val_rmse_mean"] >= init_val["val_rmse_mean"]:
        log(f"note: no fine-tuned epoch beat the init checkpoint on validation (mean RMSE "
            f"{best['val_rmse_mean']:.3f} vs {init_val['val_rmse_mean']:.3f} m): keep {init.path}, "
            "or try a lower --lr")
    return result


def _should_stop(epochs_done: int, bad_epochs: int, cfg: TrainConfig) -> bool:
    """Early stop: only at the end of a CAWR cycle (``epochs_done`` a multiple of ``restart_epochs``)
    and only when the last ``patience`` epochs brought no improvement."""
    return epochs_done > 0 and epochs_done % cfg.restart_epochs == 0 and bad_epochs >= cfg.patience


#: train_config keys a resume may change (budgets, not the run's identity)
RESUMABLE_CHANGES = ("epochs", "time_limit_min", "patience", "threads")


def _restore(path, record: dict, model, loss_fn, opt, sched):
    """Load ``path`` (last.pt) into the live objects; ModelLoadError when its ``train_config``
    differs from ``record`` (this run's ``train_config``) other than in ``RESUMABLE_CHANGES``: the
    init checkpoint compared by sha256, the training sources only if the old run recorded them.
    Returns (epochs done, history, best, bad epochs, init_val)."""
    loaded, payload = load_checkpoint(path)
    extra = payload["extra"]
    old = {"criteria": "centrality", "init": None, **extra.get("train_config", {})}  # older checkpoints

    def comparable(d):
        out = {k: v for k, v in d.items() if k not in RESUMABLE_CHANGES and (k != "train_sources" or k in old)}
        out["init"] = (d.get("init") or {}).get("sha256")
        return out

    same, now = comparable(old), comparable(record)
    keys = sorted(set(same) | set(now))
    diff = [k for k in keys if same.get(k) != now.get(k)]
    if diff:
        raise ModelLoadError(f"{path}: cannot resume, training config differs: "
                             + ", ".join(f"{k} {same.get(k)!r} -> {now.get(k)!r}" for k in diff))
    model.load_state_dict(loaded.state_dict())
    loss_fn.load_state_dict(extra["loss_state"])
    opt.load_state_dict(extra["optimizer"])
    sched.load_state_dict(extra["scheduler"])
    return (int(extra["epoch"]), list(extra["history"]), dict(extra["best"]), int(extra["bad_epochs"]),
            extra.get("init_val"))


# ------------------------------------------------------------------------------ CLI

def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = TrainConfig()
    parser.add_argument("paths", nargs="+", type=Path, metavar="WINDOWS.npz",
                        help="windows files (hit-edge data windows); split 0 trains, split 1 validates")
    parser.add_argument("--out", type=Path, required=True, help="output directory (last.pt, best.pt, history.json)")
    parser.add_argument("--init", type=Path, default=None, metavar="CHECKPOINT.pt",
                        help="fine-tune: start from this trained checkpoint's weights, model, behavior statistics, "
                             "loss weights and featurizer criteria, with a fresh optimiser and schedule and the "
                             f"fine-tuning defaults lr {FINETUNE_DEFAULTS['lr']:g}, {FINETUNE_DEFAULTS['epochs']} "
                             "epochs (docs/finetune.md), e.g. hit/weights/hit-s-scene-strided.pt")
    parser.add_argument("--model", choices=sorted(MODEL_CHOICES), default=None,
                        help=f"(default {d.model}; with --init: the checkpoint's, and a different architecture is an "
                             "error) hit = HiT (S); hit-ba = without the behavior module; hit-scene = the scene-level "
                             "variant (each agent encoded once per frame); hit-scene-strided = the scene-level "
                             "variant with 4 history steps per encoder GRU step and 5 points per decoder GRU step "
                             "(4 + 5 sequential steps instead of 16 + 25, for the runtime); vlstm = target-only LSTM; "
                             "hit's behavior gate starts at 1 (HiTConfig.beh_gate_init: the decoder starts as -BA's); "
                             "hit-init0 = HiT (S) with PyTorch's default init of that gate")
    parser.add_argument("--epochs", type=int, default=None,
                        help=f"(default {d.epochs}; with --init {FINETUNE_DEFAULTS['epochs']})")
    parser.add_argument("--batch-size", type=int, default=d.batch_size)
    parser.add_argument("--lr", type=float, default=None,
                        help=f"initial learning rate (default {d.lr:g}; with --init {FINETUNE_DEFAULTS['lr']:g})")
    parser.add_argument("--lr-min", type=float, default=None,
                        help=f"CAWR floor (default min({d.lr_min:g}, --lr))")
    parser.add_argument("--restart-epochs", type=int, default=d.restart_epochs, help="CAWR period in epochs")
    parser.add_argument("--clip", type=float, default=d.grad_clip, help="max gradient norm (default %(default)s)")
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--patience", type=int, default=d.patience,
                        help="early stop at a CAWR cycle end when the last N epochs did not improve (default %(default)s)")
    parser.add_argument("--selected-weight", type=float, default=d.selected_weight,
                        help="weight of NLL + MSE on the model's own most likely mode (0 = ground-truth mode only; "
                             "default %(default)s)")
    parser.add_argument("--max-train-windows", type=int, default=d.max_train_windows,
                        help="train on a fixed seeded subset of this many windows, 0 = all")
    parser.add_argument("--epoch-windows", type=int, default=d.epoch_windows,
                        help="windows per epoch, a new seeded draw from all training windows each epoch "
                             "(a fixed step budget that still sees all data); 0 = all (default)")
    parser.add_argument("--max-val-windows", type=int, default=d.max_val_windows)
    parser.add_argument("--threads", type=int, default=d.threads, help="torch + numba threads")
    parser.add_argument("--criteria", choices=CRITERIA_CHOICES, default=None,
                        help="criteria of the featurizer's aggressiveness score (BIE/BFE inputs): centrality = the "
                             "paper's centrality derivatives; kinematic = level and rate of inverse time headway, "
                             "speed above the neighbours and |lateral speed| (featurizer.kernels_kinematic). Stored "
                             "in the checkpoint; hit-edge eval featurizes with it (default centrality; with --init the "
                             "checkpoint's, and another one is an error)")
    parser.add_argument("--time-limit-min", type=float, default=d.time_limit_min, help="wall-time budget, 0 = none")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def config_from_args(args: argparse.Namespace) -> tuple[TrainConfig, InitCheckpoint | None]:
    """The run's TrainConfig and, with ``--init``, the checkpoint it starts from (``read_init``:
    model and criteria from the checkpoint, ConfigError if ``--model``/``--criteria`` disagree)."""
    d = TrainConfig()
    init = read_init(args.init, args.model, args.criteria) if args.init is not None else None
    base = FINETUNE_DEFAULTS if init is not None else {"lr": d.lr, "epochs": d.epochs}
    lr = args.lr if args.lr is not None else base["lr"]
    cfg = TrainConfig(model=init.model if init else (args.model or d.model),
                      epochs=args.epochs if args.epochs is not None else base["epochs"], batch_size=args.batch_size,
                      lr=lr, lr_min=args.lr_min if args.lr_min is not None else min(d.lr_min, lr),
                      restart_epochs=args.restart_epochs, grad_clip=args.clip, seed=args.seed,
                      patience=args.patience, max_train_windows=args.max_train_windows,
                      selected_weight=args.selected_weight, epoch_windows=args.epoch_windows,
                      max_val_windows=args.max_val_windows, threads=args.threads, time_limit_min=args.time_limit_min,
                      criteria=init.criteria if init else (args.criteria or d.criteria))
    return cfg, init


def run(args: argparse.Namespace) -> int:
    cfg, init = config_from_args(args)
    train_main(cfg, args.paths, args.out, resume=args.resume, progress=not args.no_progress, init=init)
    return 0
