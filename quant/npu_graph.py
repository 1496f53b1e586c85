"""Static-shape, NPU-friendly ONNX export of a scene-level HiT (the runtime model) for Ethos-U class NPUs.

What changes against ``quant.export`` (the shipped graph), and why (Vela's operator support):

* every dimension fixed: ``batch`` targets, ``agents`` agent rows, ``n_nodes`` nodes (no Shape ops);
* only float32 inputs (no int64 ``node_agent``, no bool masks): ``quant.npu_feed.npu_feed``
  computes them on the CPU;
* inputs whose channels differ in range (own features, target-relative geometry) come as one
  input per channel group, so that each gets its own int8 scale;
* the gathers ``tokens[node_agent]``, ``agent_mask[node_agent]``, ``agent_hist[node_agent]`` become
  one MatMul by a one-hot selection matrix (tokens) and CPU-side inputs (step masks, target-relative
  geometry, states at t0);
* masks are multiplications by 0/1 inputs, not Where/Greater/NotEqual; the masked attention is
  softmax, times the key mask, renormalised (equal to the -1e9 masked softmax whenever a key is
  present, which the target always is) -- an additive -1e9 would wreck an int8 scale;
* the positional encoding (sin/cos), log1p of the behavior features and the hypergraph degrees
  (rsqrt, reciprocal) are CPU-side inputs;
* the decoder runs all 9 modes (no TopK/Gather); the CPU picks the k most probable
  (``npu_feed.decode_outputs``); the graph ends at the raw decoder output (the CV anchor, softplus,
  tanh and log-softmax are applied on the CPU), split into ``raw_mu_j`` (the positions of decoder
  step j, one output per step) and ``raw_sr`` so that each gets its own int8 scale (one scale over
  all horizons would cost the 1 s horizon most of its precision);
* the decoder's fusion φ_beh ⊙ φ_int and GroupNorm are computed group by group, each group divided
  by its largest |x - mean| before its variance is taken (``NpuSceneHiT._fused_group_norm``);
* the encoder GRU's steps are cut by one Split (``quant.export.UnrolledGRU`` indexes each step: a
  Gather per step and gate, which Vela runs on the CPU), and ``x[:, 0]`` is a Slice (``_row0``);
* the renormalisation of the masked attention multiplies by exp(-log S) (two int8 look-up tables
  on Ethos-U) instead of dividing by S (TFLite has no int8 DIV: it would stay float on the CPU).

Inputs ``quant.npu_feed.FEED_NAMES``, outputs ``quant.npu_feed.npu_output_names`` (shapes in
``npu_feed``). ``npu_parity`` compares (NPU graph + CPU side) against the shipped graph's maths
(the PyTorch model's ``forward_scene`` with the same k decoded modes).

    python -m quant.npu_graph hit/weights/hit-s-scene-strided-p25.pt build/npu/hit-npu-b32.onnx
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from hit.checkpoint import load_checkpoint
from hit.config_checks import check_fields, checked
from hit.errors import ConfigError, ModelLoadError
from hit.model import N_MODES, HiT
from quant.export import _gru_cell, unrolled_copy
from quant.npu_feed import AGENT_GROUPS, FEED_NAMES, GEO_GROUPS, NpuConstants, decode_outputs, npu_feed, target_anchor


PARITY_TOL = 1e-4  # max |Δ| of μ, σ (m), ρ, log P (nats) against forward_scene: fp32 rounding order only
_TINY = 1e-12  # added to max|x - mean| of a GroupNorm group before its log (an all-equal group)


@dataclass(frozen=True)
class NpuShape:
    """Fixed dims of the NPU graph: ``batch`` targets per call, ``agents`` agent rows, ``n_nodes`` nodes per target."""

    batch: int = checked(32, integer=True, ge=1)
    agents: int = checked(96, integer=True, ge=1)
    n_nodes: int = checked(25, integer=True, ge=1)

    def __post_init__(self):
        check_fields(self)


def npu_constants(model: HiT) -> NpuConstants:
    """The CPU side's constants of ``model`` (``npu_feed.NpuConstants``)."""
    c = model.cfg
    w = torch.exp(model.behavior.hconv.log_w.detach()).double().tolist() if model.behavior is not None else [1.0] * 3
    return NpuConstants(hist_steps=c.hist_steps, fut_steps=c.fut_steps, dt=float(c.dt), d_model=c.d_model,
                        pos_scale=float(c.pos_scale), vel_scale=float(c.vel_scale), acc_scale=float(c.acc_scale),
                        out_scale=float(c.out_scale), sigma_min=float(c.sigma_min), rho_max=float(c.rho_max),
                        cv_anchor=bool(c.cv_anchor), edge_weight=tuple(float(x) for x in w),
                        dec_steps=int(c.dec_steps))


class NpuSceneHiT(nn.Module):
    """The NPU part of a scene-level HiT: forward(*FEED_NAMES tensors) -> (lat_logits, lon_logits, raw_mu_1..raw_mu_S, raw_sr)
    (``npu_feed.npu_output_names``).

    Built on ``quant.export.unrolled_copy(model, 9)`` (GRUs unrolled, the decoder's input
    projection once, the behavior standardisation folded into its first layer)."""

    def __init__(self, model: HiT):
        super().__init__()
        if not model.cfg.scene_level:
            raise ConfigError("the NPU graph is built for a scene-level HiT (HiTConfig.scene_level=True)")
        if model.behavior is None:
            raise ConfigError("the NPU graph expects a HiT with the behavior encoder (use_behavior=True)")
        self.net = unrolled_copy(model.eval(), N_MODES)
        self.cfg = model.cfg
        out, st = model.decoder.out, model.cfg.dec_stride  # output rows: 5 per future point, s points per step
        mu_rows = [5 * j + c for j in range(st) for c in (0, 1)]
        sr_rows = [5 * j + c for j in range(st) for c in (2, 3, 4)]
        w, b = out.weight.detach(), out.bias.detach()
        self.register_buffer("w_mu", w[mu_rows].clone(), persistent=False)  # (2s, H)
        self.register_buffer("b_mu", b[mu_rows].clone(), persistent=False)
        self.register_buffer("w_sr", w[sr_rows].clone(), persistent=False)  # (3s, H)
        self.register_buffer("b_sr", b[sr_rows].clone(), persistent=False)

    def _fused_group_norm(self, O_beh: torch.Tensor, O_int: torch.Tensor) -> torch.Tensor:
        """``gn(φ_beh(O_beh) ⊙ φ_int(O_int))`` (B, d) computed group by group: each GroupNorm group's
        fused activations are their own tensors with their own int8 scale, and each group is first
        divided by its largest |x - mean| M, so that the variance it normalises by is >= 1/n (n
        channels per group) whatever the input: xc/sqrt(var + eps) = xs/sqrt(mean(xs²) + eps/M²),
        xs = xc/M (exact up to the 1e-12 added to M). Measured on training windows: the groups'
        standard deviations differ by up to ~30x across groups and ~20x across windows (0.01 to 1.3),
        so int8 variances of one scale round the small ones to 0 and the GroupNorm then amplifies
        that rounding to unit variance. 1/M and 1/sqrt are exp(-log(.)) and exp(-0.5 log(.)) (LOG
        and EXP are int8 look-up tables on Ethos-U; a DIV has no int8 TFLite kernel)."""
        dec = self.net.decoder.dec
        gn = dec.gn
        lb, lr = dec.phi_beh[0], dec.phi_int[0]
        act = dec.phi_int[1]
        C = lb.weight.shape[0]
        n = C // gn.num_groups
        parts = []
        for g in range(gn.num_groups):
            rows = slice(g * n, (g + 1) * n)
            fb = act(torch.nn.functional.linear(O_beh, lb.weight[rows], lb.bias[rows]))
            fi = act(torch.nn.functional.linear(O_int, lr.weight[rows], lr.bias[rows]))
            xg = fb * fi  # (B, C/G)
            xc = xg - xg.mean(dim=1, keepdim=True)
            # xc / sqrt(var + eps) = xs / sqrt(mean(xs²) + eps/M²) with M = max|xc|, xs = xc/M in [-1, 1]:
            # mean(xs²) >= 1/n, so no int8 tensor has to hold a variance of a few 1e-4
            log_m = torch.log(xc.abs().amax(dim=1, keepdim=True) + _TINY)
            xs = xc * torch.exp(log_m * -1.0)
            var_s = (xs * xs).mean(dim=1, keepdim=True) + torch.exp(log_m * -2.0 + math.log(gn.eps))
            parts.append(xs * torch.exp(torch.log(var_s) * -0.5))
        y = torch.cat(parts, dim=1)
        return y * gn.weight + gn.bias if gn.affine else y

    def _encode(self, parts: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """``hit.model.InteractionEncoder.encode`` (own features (A,T,7), given as its ``AGENT_GROUPS``
        channel groups -> tokens (A,d)): the embedding is the sum of one MatMul per group (the columns
        of its weight that group's channels meet after the stride's concatenation), and the GRU steps
        are cut by one Split (``quant.export.UnrolledGRU`` indexes each step: a Gather per step and gate)."""
        it = self.net.interaction
        S_, T, _ = parts[0].shape
        s = it.stride
        F = sum(len(ch) for ch in AGENT_GROUPS.values())
        W = it.embed.weight  # (E, s·F): column j·F + c = channel c of the j-th step of a stride
        pre = it.embed.bias
        for x, ch in zip(parts, AGENT_GROUPS.values()):
            cols = [j * F + c for j in range(s) for c in ch]
            pre = pre + torch.nn.functional.linear(x.reshape(S_, T // s, s * len(ch)), W[:, cols])
        seq = it.act(pre)  # (A,T/s,E)
        rnn = it.gru.gru  # the nn.GRU inside UnrolledGRU
        h = None
        for k in range(rnn.num_layers):
            w_ih, w_hh = getattr(rnn, f"weight_ih_l{k}"), getattr(rnn, f"weight_hh_l{k}")
            b_ih = getattr(rnn, f"bias_ih_l{k}") if rnn.bias else None
            b_hh = getattr(rnn, f"bias_hh_l{k}") if rnn.bias else None
            gi = torch.nn.functional.linear(seq, w_ih, b_ih)  # (A,T/s,3H)
            h, outs = None, []
            for step in torch.split(gi, 1, dim=1):
                gates = tuple(torch.split(step.reshape(S_, -1), w_hh.shape[1], dim=-1))
                h = _gru_cell(gates, h, w_hh, b_hh)
                outs.append(h)
            seq = torch.stack(outs, dim=1)
        return h if it.enc_scatter is None else torch.matmul(h, it.enc_scatter)

    def forward(self, agent_pos, agent_vel, agent_acc, agent_present, node_select, key_mask, pe,
                geo_dpos, geo_dvel, geo_polar, u_bie, u_bfe, beh_mask, h_scaled, h_target):
        net, cfg = self.net, self.cfg
        it = net.interaction
        B, N, A = node_select.shape
        tokens = self._encode((agent_pos, agent_vel, agent_acc, agent_present))  # (A,d)
        O_tok = torch.matmul(node_select.reshape(B * N, A), tokens).reshape(B, N, -1)  # gather as a MatMul
        d, h, dk = O_tok.shape[-1], it.h, it.dk
        G = sum(torch.nn.functional.linear(x, it.W_geo.weight[:, list(ch)])
                for x, ch in zip((geo_dpos, geo_dvel, geo_polar), GEO_GROUPS.values())) + it.W_geo.bias
        O_val = O_tok + G
        O_pos = O_tok + pe + G
        q = it.W_q(O_pos[:, :1]).reshape(B, 1, h, dk).transpose(1, 2)
        k = it.W_k(O_pos).reshape(B, N, h, dk).transpose(1, 2)
        v = it.W_v(O_val).reshape(B, N, h, dk).transpose(1, 2)
        logits = torch.matmul(q, k.transpose(-1, -2)) * (1.0 / math.sqrt(dk))  # (B,h,1,N)
        att = torch.softmax(logits, dim=-1) * key_mask[:, None, None, :]
        att = att * torch.exp(torch.log(att.sum(dim=-1, keepdim=True)) * -1.0)  # 1/S = EXP(-LOG S): int8 LUTs, no DIV/NEG
        heads = torch.matmul(att, v).transpose(1, 2).reshape(B, h * dk)
        F_prime = it.norm_att(_row0(O_tok) + it.W_o(heads))
        g = torch.sigmoid(it.W_g(torch.cat([F_prime, _row0(O_pos)], dim=-1)))
        F_bar = it.norm_ffn(F_prime + it.W_2(torch.relu(g * it.W_1(F_prime))))
        O_int = it.mlp(F_bar)  # (B,d)
        eb = net.behavior  # quant.export.ExportBehavior
        y = (torch.matmul(u_bie, eb.w_bie.t()) + torch.matmul(u_bfe, eb.w_bfe.t())
             - torch.matmul(beh_mask, eb.c1) + eb.b1)
        X = eb.beh.node_mlp[1:](y)  # (B,N,d)
        E_feat = torch.matmul(h_scaled.transpose(1, 2), X)  # (B,E,d)
        O_beh = eb.beh.hconv.theta(_row0(torch.matmul(h_target[:, None, :], E_feat)))  # (B,d)
        dec = net.decoder  # quant.export.ExportDecoder, 9 modes
        z = self._fused_group_norm(O_beh, O_int)  # GroupNorm(φ_beh(O_beh) ⊙ φ_int(O_int)), group by group
        lat, lon = dec.dec.lat_head(z), dec.dec.lon_head(z)
        zw = torch.matmul(z, dec.w_z.t())[:, None, :]
        gi = (zw + dec.mode_bias[None]).reshape(B * N_MODES, -1)
        yd = dec.rnn(gi)  # (B·9,F/s,H)
        st = cfg.dec_stride
        raw_mu = tuple((torch.matmul(yd[:, j:j + 1], self.w_mu.t()) + self.b_mu).reshape(B, N_MODES, st, 2)
                       for j in range(cfg.dec_steps))  # one output per decoder step (own int8 scale)
        raw_sr = (torch.matmul(yd, self.w_sr.t()) + self.b_sr).reshape(B, N_MODES, cfg.fut_steps, 3)
        return (lat, lon, *raw_mu, raw_sr)


def _row0(x: torch.Tensor) -> torch.Tensor:
    """x[:, 0] as a Slice + Reshape (an integer index exports as a Gather, which Ethos-U runs on the CPU)."""
    return x[:, 0:1].reshape(x.shape[0], *x.shape[2:])


def feed_shapes(model: HiT, shape: NpuShape) -> dict[str, tuple[int, ...]]:
    """Input name -> fixed shape of the NPU graph."""
    c = model.cfg
    T, N, B, A, d, E = c.hist_steps, shape.n_nodes, shape.batch, shape.agents, c.d_model, 3
    return {**{k: (A, T, len(ch)) for k, ch in AGENT_GROUPS.items()}, "node_select": (B, N, A), "key_mask": (B, N),
            "pe": (B, N, d), **{k: (B, N, len(ch)) for k, ch in GEO_GROUPS.items()},
            "u_bie": (B, N, T * 3), "u_bfe": (B, N, T * 3), "beh_mask": (B, N, T), "h_scaled": (B, N, E),
            "h_target": (B, E)}


def random_scene(model: HiT, shape: NpuShape, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Plausible random scene-level inputs of ``shape`` (``quant.export.random_inputs`` windows, one agent per
    window node, packed by ``npu_feed.pack_windows``; the first call)."""
    from dataclasses import replace

    from quant.export import random_inputs, translate_windows
    from quant.npu_feed import pack_windows

    x = translate_windows(random_inputs(replace(model.cfg, n_nodes=shape.n_nodes), shape.batch, rng))
    return pack_windows(x, shape.batch, shape.agents)[0].scene


def export_npu_graph(model: HiT, out, shape: NpuShape = NpuShape(), seed: int = 0) -> Path:
    """Export ``NpuSceneHiT(model)`` with fixed ``shape`` to ``out`` (opset 17), the constants beside it
    (``<out>.json``, ``NpuConstants``). Returns ``out``."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    net = NpuSceneHiT(model).eval()
    consts = npu_constants(model)
    feed = npu_feed(random_scene(model, shape, np.random.default_rng(seed)), consts)
    for k, s in feed_shapes(model, shape).items():
        if feed[k].shape != s:
            raise ModelLoadError(f"NPU feed {k} has shape {feed[k].shape}, expected {s}")
    args = tuple(torch.from_numpy(feed[k]) for k in FEED_NAMES)
    with torch.no_grad():
        torch.onnx.export(net, args, str(out), input_names=list(FEED_NAMES), output_names=list(consts.output_names),
                          opset_version=17, dynamo=False)
    consts.save(out.with_suffix(".json"))
    return out


def npu_onnx_outputs(onnx_path, feed: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """ONNX Runtime (the runtime's session, 1 thread) outputs of the NPU graph on one feed."""
    from dataclasses import replace

    from edge.ort_session import RUNTIME, make_session

    sess = make_session(onnx_path, replace(RUNTIME, intra_op_threads=1))
    names = [o.name for o in sess.get_outputs()]
    return dict(zip(names, sess.run(names, {k: feed[k] for k in FEED_NAMES})))


def reference_outputs(model: HiT, scene: dict, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The shipped graph's maths on ``scene``: PyTorch ``forward_scene`` -> (traj (B,k,F,5) of the k most
    probable modes, mode_logp (B,9), mode_index (B,k))."""
    from hit.inputs import SCENE_INPUT_NAMES

    with torch.no_grad():
        o = model.eval().forward_scene(**{n: torch.from_numpy(np.ascontiguousarray(scene[n])) for n in SCENE_INPUT_NAMES})
    idx = torch.topk(o.mode_logp, k, dim=1).indices
    traj = torch.take_along_dim(o.traj, idx[:, :, None, None], dim=1)
    return traj.numpy(), o.mode_logp.numpy(), idx.numpy()


def npu_parity(model: HiT, onnx_path, scene: dict, k: int = 3) -> dict[str, float]:
    """NPU graph (ONNX Runtime) + CPU side against ``reference_outputs`` on ``scene`` (used slots: all).

    Returns ``traj``: max |Δ| of μ (m), σ (m), ρ over the k decoded modes; ``mode_logp``: max |Δ| (nats);
    ``modes_equal``: 1.0 if the k mode indices agree everywhere."""
    consts = NpuConstants.load(Path(onnx_path).with_suffix(".json"))
    out = npu_onnx_outputs(onnx_path, npu_feed(scene, consts))
    traj, logp, idx = decode_outputs(out, target_anchor(scene, consts), consts, k)
    r_traj, r_logp, r_idx = reference_outputs(model, scene, k)
    same = bool((idx == r_idx).all())
    return {"traj": float(np.abs(traj - r_traj).max()) if same else float("inf"),
            "mode_logp": float(np.abs(logp - r_logp).max()), "modes_equal": float(same)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m quant.npu_graph", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint", help="a scene-level HiT checkpoint (.pt)")
    p.add_argument("out", help="the .onnx file to write (constants beside it as .json)")
    p.add_argument("--batch", type=int, default=32, help="targets per call (default %(default)s)")
    p.add_argument("--agents", type=int, default=96, help="agent rows per call (default %(default)s)")
    args = p.parse_args(argv)
    model, _ = load_checkpoint(args.checkpoint)
    shape = NpuShape(args.batch, args.agents)
    path = export_npu_graph(model, args.out, shape)
    err = npu_parity(model, path, random_scene(model, shape, np.random.default_rng(1)))
    if not err["modes_equal"] or max(err["traj"], err["mode_logp"]) > PARITY_TOL:
        raise ModelLoadError(f"{path}: NPU graph + CPU side differ from forward_scene: {err} (tolerance {PARITY_TOL})")
    path.with_suffix(".parity.json").write_text(json.dumps(err))
    print(f"wrote {path}; parity vs forward_scene: {err}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
