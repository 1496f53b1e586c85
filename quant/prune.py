"""Structured pruning of HiT (S): remove whole GRU hidden units and attention heads, then fine-tune briefly.

  python -m quant.prune hit/weights/hit-s.pt --ratio 0.25 --out hit/weights/hit-s-p25.pt
  hit-edge prune hit/weights/hit-s.pt --ratio 0.5 --out hit/weights/hit-s-p50.pt

What is pruned (``ratio`` r of each group; ``n_keep = n - round(r·n)``, at least 1):

* **encoder GRU units** (``interaction.gru``, 64). A unit is a row in each of the three gate
  blocks (r, z, n) of ``weight_ih`` / ``weight_hh`` / ``bias_ih`` / ``bias_hh`` and a column
  of ``weight_hh``. Its output feeds O_tok (d = 64 channels), which is added to the
  positional encoding and read by W_q/W_k/W_v, the residual and the gate. Choice: *only the
  GRU shrinks*; its kept units write their original channels of O_tok through a fixed 0/1
  ``(units, d)`` MatMul (``HiTConfig.enc_units`` / ``enc_channels``) and pruned channels
  are exactly 0. Cutting the d channels themselves would change the PE and LayerNorms
  (not exact); a zero channel is exactly what a removed unit leaves behind.
* **decoder GRU units** (``decoder.gru``, 64): the same gate rows, recurrent columns and
  biases, and the input columns of ``decoder.out`` (``HiTConfig.dec_units``).
* **attention heads** (4 of d_k = 16): the head's output rows (and biases) of W_q, W_k, W_v
  and its input columns of W_o (``HiTConfig.n_heads``, ``head_dim`` = 16 kept, so the
  1/sqrt(d_k) scale is unchanged).

Exactness: a GRU unit whose gate rows and biases are all zero has r = z = 1/2 and
n = tanh(0) = 0, so from h0 = 0 its state stays exactly 0 and its recurrent column
multiplies zeros; a head whose W_o columns are zero adds exactly nothing. Hence
"zero the unit in the full model" and "slice it out" give the same outputs up to float
summation order (tests/test_quant_prune.py checks <= 1e-5), and the criterion below
measures exactly what pruning does.

Importance criterion (``--criterion``):

* ``ablation`` (default): leave-one-out loss increase. On ``--score-windows`` windows of
  the *train* split (seeded, never the val/test split), each unit / head is zeroed alone
  and the increase of the training loss (``hit.losses.HiTLoss`` with the checkpoint's
  Kendall weights: NLL + MSE + maneuver CE) is its importance; the lowest are removed, all
  of one group at once (one-shot, no re-scoring). 64 + 64 + 4 forward passes.
* ``l2``: data-free weight magnitude: the L2 norm of a unit's incoming gate rows, its
  recurrent column and its outgoing weights (encoder: the W_q/W_k/W_v columns of its
  channel; decoder: its ``out`` column); a head's W_q/W_k/W_v rows and W_o columns.

Fine-tune: Adam (``--lr`` cosine to ``lr_min`` over ``--steps`` batches of 128, gradient
clipping 5, the checkpoint's Kendall loss weights trained along) on a seeded subset of the
train split (split 0) of the windows files (``hit.train.load_window_data``), validated on
the val split (split 1) before the first step and every ``--val-every`` steps; the weights
with the lowest mean validation RMSE over 1-5 s (``hit.train.validate``, most likely
predicted mode) are saved, whichever step they come from, including step 0. One torch
thread by default. The checkpoint's ``extra["prune"]`` records source (path, sha256),
ratio, criterion, kept indices, importance scores, parameters and the validation history.

The output uses plain ``nn.GRU`` / ``nn.Linear`` modules, loads with
``hit.checkpoint.load_checkpoint`` and has the same ``forward`` signature as HiT (S).
"""
from __future__ import annotations

import argparse
import copy
import math
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from hit.config_checks import bad, check_fields, checked
from hit.errors import ConfigError, ModelLoadError
from hit.losses import HiTLoss, loss_config_for
from hit.paths import file_sha256
from hit.checkpoint import load_checkpoint, save_checkpoint
from hit.model import HiT

GROUPS = ("enc", "dec", "heads")  # encoder GRU units, decoder GRU units, attention heads
CRITERIA = ("ablation", "l2")
DEFAULT_TRAIN = ("runs/train/w-sim-train.npz", "runs/train/w-sim-val.npz", "runs/train/w-us101.npz")


@dataclass(frozen=True)
class PruneConfig:
    """Everything that decides a pruning run (stored in the pruned checkpoint)."""

    ratio: float = checked(0.25, ge=0.0, lt=1.0)  # fraction of encoder units, decoder units and heads removed
    criterion: str = checked("ablation", choices=CRITERIA)
    score_windows: int = checked(512, integer=True, ge=1)  # train windows the ablation criterion is measured on
    steps: int = checked(600, integer=True, ge=0)  # fine-tune batches (0 = none)
    batch_size: int = checked(128, integer=True, ge=1)
    lr: float = checked(3e-4, gt=0)
    lr_min: float = checked(1e-5, gt=0)  # <= lr
    grad_clip: float = checked(5.0, gt=0)
    val_every: int = checked(100, integer=True, ge=1)  # steps between validations
    max_train_windows: int = checked(30000, integer=True, ge=0)  # seeded subset of split 0 (featurizing costs ~2 ms/window)
    max_val_windows: int = checked(3000, integer=True, ge=0)
    time_limit_min: float = checked(6.0, ge=0, unit="min")  # fine-tune wall-time cap; 0 = none
    seed: int = 0
    threads: int = checked(1, integer=True, ge=1)

    def __post_init__(self):
        check_fields(self)
        if not self.lr_min <= self.lr:
            bad(self, "lr_min", f"must be <= lr={self.lr}")


@dataclass(frozen=True)
class Keep:
    """Indices kept per group, ascending: encoder GRU units, decoder GRU units, heads."""

    enc: tuple[int, ...]
    dec: tuple[int, ...]
    heads: tuple[int, ...]


# ------------------------------------------------------------------------------ shapes

def group_sizes(model: HiT) -> dict[str, int]:
    """Current number of encoder units, decoder units and heads of ``model``."""
    cfg = model.cfg
    return {"enc": cfg.enc_hidden, "dec": cfg.dec_hidden, "heads": cfg.n_heads}


def n_keep(n: int, ratio: float) -> int:
    """Members kept when pruning ``ratio`` of ``n``: n - round(ratio·n), at least 1."""
    return max(1, n - round(ratio * n))


def gate_rows(units, hidden: int) -> torch.Tensor:
    """Row indices of ``units`` in the stacked (r, z, n) gate blocks of a GRU weight (3·hidden rows)."""
    u = torch.as_tensor(units, dtype=torch.long)
    return torch.cat([u, u + hidden, u + 2 * hidden])


def head_channels(heads, dk: int) -> torch.Tensor:
    """Channel indices (of n_heads·dk) of ``heads``: head i owns channels i·dk .. i·dk+dk-1."""
    return torch.cat([torch.arange(h * dk, (h + 1) * dk) for h in heads])


def _check_prunable(model) -> None:
    if not isinstance(model, HiT):
        raise ConfigError(f"quant.prune: only HiT models can be pruned, got {type(model).__name__}")
    if model.cfg.enc_layers != 1:
        raise ConfigError(f"quant.prune: enc_layers={model.cfg.enc_layers}; only a 1-layer encoder GRU is supported")
    for name, gru in (("interaction.gru", model.interaction.gru), ("decoder.gru", model.decoder.gru)):
        if gru.bidirectional or gru.num_layers != 1 or not gru.bias:
            raise ConfigError(f"quant.prune: {name} must be a 1-layer unidirectional GRU with biases")


def _check_keep(model: HiT, keep: Keep) -> None:
    for g, n in group_sizes(model).items():
        idx = getattr(keep, g)
        if not idx or list(idx) != sorted(set(idx)) or idx[0] < 0 or idx[-1] >= n:
            raise ConfigError(f"quant.prune: keep.{g} must be ascending distinct indices in 0..{n - 1}, got {list(idx)}")


def pruned_config(model: HiT, keep: Keep):
    """The HiTConfig of ``model`` with only ``keep`` left (composes with an already pruned model)."""
    cfg = model.cfg
    d = cfg.d_model
    old_ch = cfg.enc_channels or tuple(range(cfg.enc_hidden))
    enc_ch = tuple(old_ch[i] for i in keep.enc)
    full_enc = enc_ch == tuple(range(d))
    return replace(cfg, enc_units=0 if full_enc else len(keep.enc), enc_channels=() if full_enc else enc_ch,
                   n_heads=len(keep.heads), head_dim=cfg.d_k if len(keep.heads) * cfg.d_k != d else cfg.head_dim,
                   dec_units=0 if len(keep.dec) == d else len(keep.dec))


def _slice_gru_state(sd: dict, prefix: str, keep, hidden: int) -> None:
    rows, cols = gate_rows(keep, hidden), torch.as_tensor(keep, dtype=torch.long)
    sd[f"{prefix}.weight_ih_l0"] = sd[f"{prefix}.weight_ih_l0"][rows]
    sd[f"{prefix}.weight_hh_l0"] = sd[f"{prefix}.weight_hh_l0"][rows][:, cols]
    sd[f"{prefix}.bias_ih_l0"] = sd[f"{prefix}.bias_ih_l0"][rows]
    sd[f"{prefix}.bias_hh_l0"] = sd[f"{prefix}.bias_hh_l0"][rows]


def prune_model(model: HiT, keep: Keep) -> HiT:
    """A new, smaller HiT holding exactly the ``keep`` units and heads of ``model`` (eval mode).

    Encoder GRU: gate rows + recurrent columns + biases sliced; its units keep writing their
    original O_tok channels (``enc_channels``). Decoder GRU: the same, plus ``out``'s input
    columns. Heads: W_q/W_k/W_v output rows and biases, W_o input columns. Every other
    tensor (incl. the behavior statistics buffers) is copied unchanged.
    """
    _check_prunable(model)
    _check_keep(model, keep)
    cfg = model.cfg
    sd = {k: v.detach().clone() for k, v in model.state_dict().items()}
    _slice_gru_state(sd, "interaction.gru", keep.enc, cfg.enc_hidden)
    _slice_gru_state(sd, "decoder.gru", keep.dec, cfg.dec_hidden)
    sd["decoder.out.weight"] = sd["decoder.out.weight"][:, torch.as_tensor(keep.dec, dtype=torch.long)]
    hc = head_channels(keep.heads, cfg.d_k)
    for name in ("W_q", "W_k", "W_v"):
        sd[f"interaction.{name}.weight"] = sd[f"interaction.{name}.weight"][hc]
        sd[f"interaction.{name}.bias"] = sd[f"interaction.{name}.bias"][hc]
    sd["interaction.W_o.weight"] = sd["interaction.W_o.weight"][:, hc]
    new = HiT(pruned_config(model, keep))
    new.load_state_dict(sd)
    return new.eval()


# ------------------------------------------------------------------------------ zeroing (= pruning in place)

def _zero_targets(model: HiT, group: str, idx) -> list[tuple[torch.Tensor, tuple]]:
    """(tensor, index) pairs whose zeroing removes members ``idx`` of ``group`` exactly."""
    cfg = model.cfg
    if group in ("enc", "dec"):
        gru = model.interaction.gru if group == "enc" else model.decoder.gru
        rows = gate_rows(idx, gru.hidden_size)
        return [(gru.weight_ih_l0, (rows,)), (gru.weight_hh_l0, (rows,)), (gru.bias_ih_l0, (rows,)),
                (gru.bias_hh_l0, (rows,))]
    if group == "heads":
        return [(model.interaction.W_o.weight, (slice(None), head_channels(idx, cfg.d_k)))]
    raise ConfigError(f"unknown group {group!r}; choose from {GROUPS}")


@torch.no_grad()
def zero_members(model: HiT, group: str, idx) -> list[tuple[torch.Tensor, tuple, torch.Tensor]]:
    """Zero members ``idx`` of ``group`` in place; returns what ``restore`` needs to undo it."""
    saved = []
    for t, ix in _zero_targets(model, group, list(idx)):
        saved.append((t, ix, t[ix].clone()))
        t[ix] = 0.0
    return saved


@torch.no_grad()
def restore(saved) -> None:
    """Undo ``zero_members``."""
    for t, ix, old in reversed(saved):
        t[ix] = old


# ------------------------------------------------------------------------------ importance

@torch.no_grad()
def mean_loss(model: HiT, loss_fn: HiTLoss, batches) -> float:
    """Window-weighted mean ``loss_fn(...).total`` over prepared ``batches`` of (inputs, fut, lat, lon)."""
    tot, n = 0.0, 0
    for inp, fut, lat, lon in batches:
        tot += float(loss_fn(model(**inp), fut, lat, lon).total) * len(lat)
        n += len(lat)
    return tot / max(n, 1)


def ablation_scores(model: HiT, loss_fn: HiTLoss, batches, progress: bool = True) -> dict[str, np.ndarray]:
    """Leave-one-out importance: loss with member i zeroed minus the base loss, per group (float64 arrays)."""
    model.eval()
    base = mean_loss(model, loss_fn, batches)
    sizes = group_sizes(model)
    out = {g: np.zeros(n) for g, n in sizes.items()}
    bar = tqdm(total=sum(sizes.values()), desc="importance (ablation)", unit="unit", disable=not progress)
    for g, n in sizes.items():
        for i in range(n):
            saved = zero_members(model, g, [i])
            out[g][i] = mean_loss(model, loss_fn, batches) - base
            restore(saved)
            bar.update()
    bar.close()
    return out


@torch.no_grad()
def l2_scores(model: HiT) -> dict[str, np.ndarray]:
    """Weight-magnitude importance (see the module docstring), per group (float64 arrays)."""
    cfg = model.cfg
    it, dec = model.interaction, model.decoder

    def gru_norms(gru, outgoing):  # outgoing: (out_dim, hidden) columns read from the unit
        H = gru.hidden_size
        s = outgoing.pow(2).sum(0) + gru.weight_hh_l0.pow(2).sum(0)  # recurrent column
        for w in (gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0[:, None], gru.bias_hh_l0[:, None]):
            s = s + w.pow(2).sum(1).reshape(3, H).sum(0)  # the unit's rows in r, z, n
        return s.sqrt().double().numpy()

    ch = torch.tensor(cfg.enc_channels or range(cfg.enc_hidden))
    enc_out = torch.cat([it.W_q.weight[:, ch], it.W_k.weight[:, ch], it.W_v.weight[:, ch]])
    dk = cfg.d_k
    heads = []
    for h in range(cfg.n_heads):
        c = head_channels([h], dk)
        s = sum(float(lin.weight[c].pow(2).sum() + lin.bias[c].pow(2).sum()) for lin in (it.W_q, it.W_k, it.W_v))
        heads.append(math.sqrt(s + float(it.W_o.weight[:, c].pow(2).sum())))
    return {"enc": gru_norms(it.gru, enc_out), "dec": gru_norms(dec.gru, dec.out.weight), "heads": np.array(heads)}


def select_keep(scores: dict[str, np.ndarray], ratio: float) -> Keep:
    """Keep the ``n_keep`` highest-scoring members of each group (ties: lower index), ascending indices."""
    kept = {}
    for g in GROUPS:
        s = np.asarray(scores[g], float)
        order = np.lexsort((np.arange(len(s)), -s))  # by score desc, then index asc
        kept[g] = tuple(sorted(int(i) for i in order[:n_keep(len(s), ratio)]))
    return Keep(**kept)


# ------------------------------------------------------------------------------ fine-tune

def finetune(model: HiT, loss_fn: HiTLoss, train, val, cfg: PruneConfig, progress: bool = True,
             log: Callable[[str], Any] = print) -> tuple[HiT, list[dict]]:
    """Fine-tune ``model`` on ``train`` (``hit.train.WindowData``); return the best-on-``val`` weights and history.

    History rows: ``{"step", "val_rmse_1s".."val_rmse_5s", "val_rmse_mean", "val_nll", ...}``; step 0 = before.
    """
    from hit.train import validate

    def score(step):
        row = {"step": step, **validate(model, loss_fn, val)}
        log(f"step {step}: val RMSE 1-5 s " + " ".join(f"{row[f'val_rmse_{h}s']:.2f}" for h in range(1, 6)) + " m")
        return row

    history = [score(0)]
    best_state = copy.deepcopy(model.state_dict()), copy.deepcopy(loss_fn.state_dict())
    best = history[0]["val_rmse_mean"]
    if cfg.steps == 0:
        return model.eval(), history
    params = list(model.parameters()) + list(loss_fn.parameters())
    opt = torch.optim.Adam(params, lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=cfg.steps, eta_min=cfg.lr_min)
    rng = np.random.default_rng([cfg.seed, 1])
    torch.manual_seed(cfg.seed)
    order = rng.permutation(len(train))
    per_epoch = max(1, len(train) // cfg.batch_size)
    t0 = time.perf_counter()
    bar = tqdm(range(1, cfg.steps + 1), desc="fine-tune", unit="batch", disable=not progress)
    for step in bar:
        j = (step - 1) % per_epoch
        if j == 0 and step > 1:
            order = rng.permutation(len(train))
        model.train()
        inp, fut, lat, lon = train.batch(order[j * cfg.batch_size:(j + 1) * cfg.batch_size])
        terms = loss_fn(model(**inp), fut, lat, lon)
        if not torch.isfinite(terms.total):
            raise ConfigError(f"fine-tune diverged at step {step}: loss {float(terms.total)}")
        opt.zero_grad(set_to_none=True)
        terms.total.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        sched.step()
        if step % 20 == 0:
            bar.set_postfix(loss=f"{float(terms.total.detach()):.3f}", mse=f"{float(terms.mse):.2f}")
        out_of_time = cfg.time_limit_min and time.perf_counter() - t0 > 60.0 * cfg.time_limit_min
        if step % cfg.val_every == 0 or step == cfg.steps or out_of_time:
            history.append(score(step))
            if history[-1]["val_rmse_mean"] < best:
                best = history[-1]["val_rmse_mean"]
                best_state = copy.deepcopy(model.state_dict()), copy.deepcopy(loss_fn.state_dict())
        if out_of_time:
            log(f"fine-tune stopped by the {cfg.time_limit_min} min time limit at step {step}")
            break
    bar.close()
    model.load_state_dict(best_state[0])
    loss_fn.load_state_dict(best_state[1])
    return model.eval(), history


# ------------------------------------------------------------------------------ the job

def n_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return [float(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def prune_main(checkpoint, out, cfg: PruneConfig = PruneConfig(), train_paths=DEFAULT_TRAIN,
               save_unfinetuned=None, progress: bool = True, log: Callable[[str], Any] = print) -> dict[str, Any]:
    """Score, prune, fine-tune ``checkpoint`` and write the result to ``out``; returns the report dict.

    ``save_unfinetuned``: optional path for the pruned model before fine-tuning (for ``hit-edge eval``).
    """
    from hit.train import SPLIT_NAMES, checkpoint_criteria, load_window_data

    torch.set_num_threads(cfg.threads)
    t_start = time.perf_counter()
    model, payload = load_checkpoint(checkpoint)
    _check_prunable(model)
    loss_fn = HiTLoss(loss_config_for(model.cfg))
    if "loss_state" in payload["extra"]:
        loss_fn.load_state_dict(payload["extra"]["loss_state"])
    paths = [Path(p) for p in train_paths]
    for p in paths:
        if not p.is_file():
            raise ConfigError(f"quant.prune: windows file {p} not found (build it with `hit-edge data windows`)")
    need_train = cfg.criterion == "ablation" or cfg.steps > 0
    crit = checkpoint_criteria(payload)  # fine-tune and score on the features the model was trained on
    train = (load_window_data(paths, SPLIT_NAMES["train"], cfg.max_train_windows, cfg.seed, True, cfg.threads,
                              progress, crit) if need_train else None)
    val = load_window_data(paths, SPLIT_NAMES["val"], cfg.max_val_windows, cfg.seed + 1, True, cfg.threads, progress,
                           crit)
    if cfg.criterion == "ablation":
        idx = np.random.default_rng([cfg.seed, 2]).permutation(len(train))[:cfg.score_windows]
        batches = [train.batch(np.sort(idx[s:s + cfg.batch_size])) for s in range(0, len(idx), cfg.batch_size)]
        scores = ablation_scores(model, loss_fn, batches, progress)
    else:
        scores = l2_scores(model)
    from hit.train import validate

    val_source = validate(model, loss_fn, val)
    keep = select_keep(scores, cfg.ratio)
    pruned = prune_model(model, keep)
    log(f"{checkpoint}: {n_parameters(model):,} -> {n_parameters(pruned):,} parameters "
        f"(encoder units {len(keep.enc)}/{model.cfg.enc_hidden}, decoder units {len(keep.dec)}/"
        f"{model.cfg.dec_hidden}, heads {len(keep.heads)}/{model.cfg.n_heads})")
    info = {"source": str(checkpoint), "source_sha256": file_sha256(checkpoint),
            "prune_config": asdict(cfg), "keep": asdict(keep), "importance": _jsonable(scores),
            "parameters_before": n_parameters(model), "parameters": n_parameters(pruned),
            "val_source": _jsonable(val_source),
            "train_paths": [str(p) for p in paths]}
    # the source's training config travels along (its featurizer criteria: hit.train.checkpoint_criteria)
    inherited = {k: payload["extra"][k] for k in ("train_config",) if k in payload["extra"]}
    if save_unfinetuned is not None:
        save_checkpoint(save_unfinetuned, pruned, extra={"prune": {**info, "finetuned": False},
                                                         "loss_state": loss_fn.state_dict(), **inherited})
    if cfg.steps > 0:
        tuned, history = finetune(pruned, loss_fn, train, val, cfg, progress, log)
    else:
        tuned, history = finetune(pruned, loss_fn, None, val, cfg, progress, log)
    info.update(finetuned=cfg.steps > 0, history=_jsonable(history),
                best_step=min(history, key=lambda r: r["val_rmse_mean"])["step"],
                train_windows=len(train) if train is not None else 0, val_windows=len(val),
                wall_s=time.perf_counter() - t_start)
    save_checkpoint(out, tuned, extra={"prune": info, "loss_state": loss_fn.state_dict(), **inherited})
    log(f"wrote {out} ({Path(out).stat().st_size / 1024:.0f} KiB, best step {info['best_step']}, "
        f"{info['wall_s'] / 60:.1f} min)")
    return info


# ------------------------------------------------------------------------------ CLI

def add_arguments(parser: argparse.ArgumentParser) -> None:
    d = PruneConfig()
    parser.add_argument("checkpoint", type=Path, help="a HiT checkpoint (hit-edge train), e.g. hit/weights/hit-s.pt")
    parser.add_argument("--out", type=Path, required=True, help="the pruned, fine-tuned checkpoint to write")
    parser.add_argument("--ratio", type=float, default=d.ratio,
                        help="fraction of encoder units, decoder units and heads to remove (default %(default)s)")
    parser.add_argument("--criterion", choices=CRITERIA, default=d.criterion,
                        help="ablation = leave-one-out train-loss increase; l2 = weight norm (default %(default)s)")
    parser.add_argument("--train", nargs="+", type=Path, default=[Path(p) for p in DEFAULT_TRAIN],
                        metavar="WINDOWS.npz", help="windows files; split 0 scores and fine-tunes, split 1 validates "
                        "(default: %(default)s)")
    parser.add_argument("--score-windows", type=int, default=d.score_windows, help="train windows for the ablation")
    parser.add_argument("--steps", type=int, default=d.steps, help="fine-tune batches, 0 = none (default %(default)s)")
    parser.add_argument("--batch-size", type=int, default=d.batch_size)
    parser.add_argument("--lr", type=float, default=d.lr, help="fine-tune learning rate (cosine to --lr-min)")
    parser.add_argument("--lr-min", type=float, default=d.lr_min)
    parser.add_argument("--val-every", type=int, default=d.val_every, help="steps between validations")
    parser.add_argument("--max-train-windows", type=int, default=d.max_train_windows, help="0 = all of split 0")
    parser.add_argument("--max-val-windows", type=int, default=d.max_val_windows)
    parser.add_argument("--time-limit-min", type=float, default=d.time_limit_min, help="fine-tune cap, 0 = none")
    parser.add_argument("--seed", type=int, default=d.seed)
    parser.add_argument("--threads", type=int, default=d.threads, help="torch + numba threads (default 1)")
    parser.add_argument("--save-unfinetuned", type=Path, default=None, metavar="PATH",
                        help="also write the pruned model before fine-tuning (to evaluate the fine-tune's effect)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    cfg = PruneConfig(ratio=args.ratio, criterion=args.criterion, score_windows=args.score_windows, steps=args.steps,
                      batch_size=args.batch_size, lr=args.lr, lr_min=args.lr_min, val_every=args.val_every,
                      max_train_windows=args.max_train_windows, max_val_windows=args.max_val_windows,
                      time_limit_min=args.time_limit_min, seed=args.seed, threads=args.threads)
    if not args.checkpoint.is_file():
        raise ModelLoadError(f"{args.checkpoint}: checkpoint not found")
    prune_main(args.checkpoint, args.out, cfg, args.train, args.save_unfinetuned, progress=not args.no_progress)
    return 0


def main(argv: list[str] | None = None) -> int:
    from hit.errors import HitEdgeError

    p = argparse.ArgumentParser(prog="python -m quant.prune", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run(args)
    except HitEdgeError as exc:
        print(f"quant.prune: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
