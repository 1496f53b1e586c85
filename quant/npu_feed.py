"""CPU side of the NPU graph of a scene-level HiT (numpy only): what is computed around the NPU call.

The NPU graph (``quant.npu_graph``) takes float32 tensors of fixed shape and contains no gather,
mask, comparison, log, sin/cos, top-k or log-softmax: those run here, before and after the call.

``npu_feed(scene, consts)``: scene-level inputs (``hit.inputs.SCENE_INPUT_NAMES``: ``agent_hist
(A,T,6) float32``, ``agent_mask (A,T) bool``, ``node_agent (B,N) int``, ``node_mask (B,N) bool``,
``polar (B,T,N,4)``, ``bie``/``bfe (B,T,N,3)``, ``H (B,N,3)``) -> the graph's inputs
(``FEED_NAMES``, all float32):

* ``agent_pos``, ``agent_vel``, ``agent_acc (A,T,2)``, ``agent_present (A,T,1)``: the channel groups
  (``AGENT_GROUPS``) of ``hit.model.own_features`` (own position relative to t0 / pos_scale,
  velocity / vel_scale, acceleration / acc_scale, presence 1), 0 where the step is absent;
* ``node_select (B,N,A)``: one-hot row of node n of window b (row of its agent), all 0 where the
  node is absent: the graph's token gather is the MatMul ``node_select @ tokens``;
* ``key_mask (B,N)``: 1 for a present node (node 0, the target, always), else 0;
* ``pe (B,N,d)``: the sinusoidal encoding of ρ0 and θ0 (``hit.model.sinusoidal_encoding``);
* ``geo_dpos``, ``geo_dvel (B,N,2)``, ``geo_polar (B,N,3)``: the channel groups (``GEO_GROUPS``) of
  ``hit.model.geometry_features`` (target-relative Δx, Δy, Δvx, Δvy, ρ, sin θ, cos θ), 0 where absent;
* ``u_bie``, ``u_bfe (B,N,T·3)``: log1p(max(x·m, 0)) of the behavior features, step-major (t·3 + c);
* ``beh_mask (B,N,T)``: the step mask per node;
* ``h_scaled (B,N,E)``: D_v^{-1/2} H (masked incidence times the inverse square root of the
  weighted vertex degree, 0 for degree 0); ``h_target (B,E)``: row 0 of it times W D_e^{-1}.

``decode_outputs(out, anchor, consts, k)``: the graph's outputs ``lat_logits (B,3)``,
``lon_logits (B,3)``, ``raw_mu_j (B,9,F/S,2)`` for decoder step j = 1..S (``npu_output_names``),
``raw_sr (B,9,F,3)`` -> ``traj (B,k,F,5)`` (μx, μy in
metres relative to each target at t0, σx, σy metres, ρ), ``mode_logp (B,9)`` nats and
``mode_index (B,k) int64`` (most probable first): what the shipped graph with ``decode_modes=k``
returns. The NPU graph decodes all 9 modes (no TopK/Gather on the NPU); the k most probable are
picked here.

``pack_windows(inputs, batch, agents)``: window inputs (``hit.inputs.INPUT_NAMES``) packed into
scene-level calls of exactly ``batch`` target slots and ``agents`` agent rows (one agent per
present node of each window; unused slots are empty windows whose outputs are dropped).

``consts`` (``NpuConstants``) holds the model constants this side needs; ``quant.npu_graph``
writes them beside the graph as JSON.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from hit.errors import ConfigError

#: channel groups of ``agent_feat`` and ``geo`` fed as separate inputs (each gets its own int8 scale:
#: positions in tens of metres next to 0/1 presence bits or sin/cos would share one coarse step)
AGENT_GROUPS = {"agent_pos": (0, 1), "agent_vel": (2, 3), "agent_acc": (4, 5), "agent_present": (6,)}
GEO_GROUPS = {"geo_dpos": (0, 1), "geo_dvel": (2, 3), "geo_polar": (4, 5, 6)}
FEED_NAMES = (*AGENT_GROUPS, "node_select", "key_mask", "pe", *GEO_GROUPS, "u_bie", "u_bfe", "beh_mask",
              "h_scaled", "h_target")


def npu_output_names(dec_steps: int) -> tuple[str, ...]:
    """The NPU graph's outputs: ``lat_logits``, ``lon_logits``, ``raw_mu_1`` .. ``raw_mu_<dec_steps>``
    (one per decoder GRU step, i.e. per ``dec_stride`` future points: each gets its own int8 scale,
    so the near horizons keep a fine one), ``raw_sr``."""
    return ("lat_logits", "lon_logits", *(f"raw_mu_{j + 1}" for j in range(dec_steps)), "raw_sr")


@dataclass(frozen=True)
class NpuConstants:
    """Model constants of the CPU side. Scales as ``hit.model.HiTConfig``; ``edge_weight``: the
    hypergraph's W = exp(log_w) (E,); ``d_model``: the token width (PE channels)."""

    hist_steps: int
    fut_steps: int
    dt: float
    d_model: int
    pos_scale: float
    vel_scale: float
    acc_scale: float
    out_scale: float
    sigma_min: float
    rho_max: float
    cv_anchor: bool
    edge_weight: tuple[float, ...]
    dec_steps: int = 1

    @property
    def output_names(self) -> tuple[str, ...]:
        """``npu_output_names(dec_steps)``."""
        return npu_output_names(self.dec_steps)

    def save(self, path) -> Path:
        """Write as JSON to ``path``."""
        path = Path(path)
        path.write_text(json.dumps(asdict(self), indent=1))
        return path

    @classmethod
    def load(cls, path) -> NpuConstants:
        """Read the JSON of ``save``."""
        d = json.loads(Path(path).read_text())
        d["edge_weight"] = tuple(d["edge_weight"])
        return cls(**d)


def sinusoidal_np(value: np.ndarray, channels: int) -> np.ndarray:
    """``hit.model.sinusoidal_encoding`` in numpy float32: (...) -> (..., channels)."""
    kappa = np.arange(channels // 2, dtype=np.float32)
    omega = np.exp(np.float32(-math.log(10000.0)) * np.float32(2.0) * kappa / np.float32(channels)).astype(np.float32)
    arg = value[..., None].astype(np.float32) * omega
    return np.stack([np.sin(arg), np.cos(arg)], axis=-1).reshape(*value.shape, channels).astype(np.float32)


def npu_feed(scene: dict, c: NpuConstants) -> dict[str, np.ndarray]:
    """Scene-level inputs -> the NPU graph's inputs (``FEED_NAMES``; see the module docstring)."""
    f32 = np.float32
    am = np.asarray(scene["agent_mask"], bool)  # (A,T)
    ah = np.where(am[..., None], np.asarray(scene["agent_hist"], f32), f32(0))  # (A,T,6)
    na = np.asarray(scene["node_agent"]).astype(np.int64)  # (B,N)
    nm = np.asarray(scene["node_mask"], bool).copy()
    nm[:, 0] = True  # the target is always present (forward_scene)
    B, N = na.shape
    A = ah.shape[0]
    if na.min() < 0 or na.max() >= A:
        raise ConfigError(f"node_agent must index rows 0..{A - 1} of agent_hist, got {na.min()}..{na.max()}")
    rel = ah[..., 0:2] - ah[:, -1:, 0:2]
    own = np.concatenate([rel / f32(c.pos_scale), ah[..., 2:4] / f32(c.vel_scale), ah[..., 4:6] / f32(c.acc_scale),
                          np.ones_like(ah[..., :1])], axis=-1)
    agent_feat = np.where(am[..., None], own, f32(0)).astype(f32)
    sel = np.zeros((B, N, A), f32)
    b_i, n_i = np.nonzero(nm)
    sel[b_i, n_i, na[b_i, n_i]] = 1.0
    step = am[na].transpose(0, 2, 1) & nm[:, None, :]  # (B,T,N)
    last = step[:, -1]  # (B,N)
    s0 = np.where(last[..., None], ah[:, -1][na], f32(0))
    s0 = np.concatenate([s0[..., 0:2] - s0[:, :1, 0:2], s0[..., 2:]], axis=-1)
    s0 = np.where(last[..., None], s0, f32(0)).astype(f32)
    polar = np.asarray(scene["polar"], f32)
    rho0 = np.where(last, polar[:, -1, :, 0], f32(0))
    theta0 = np.where(last, polar[:, -1, :, 1], f32(0))
    d = s0[..., 0:4] - s0[:, :1, 0:4]
    geo = np.concatenate([d[..., 0:2] / f32(c.pos_scale), d[..., 2:4] / f32(c.vel_scale), (rho0 / f32(c.pos_scale))[..., None],
                          np.sin(theta0)[..., None], np.cos(theta0)[..., None]], axis=-1)
    geo = np.where(last[..., None], geo, f32(0)).astype(f32)
    pe = np.concatenate([sinusoidal_np(rho0, c.d_model // 2), sinusoidal_np(theta0, c.d_model // 2)], axis=-1)
    m4 = step[..., None].astype(f32)

    def u(x):  # (B,T,N,3) -> (B,N,T·3)
        v = np.log1p(np.maximum(np.asarray(x, f32) * m4, f32(0)))
        return np.ascontiguousarray(v.transpose(0, 2, 1, 3).reshape(B, N, -1)).astype(f32)

    Hm = np.where(nm[..., None], np.asarray(scene["H"], f32), f32(0))  # (B,N,E)
    w = np.asarray(c.edge_weight, f32)
    d_v = (Hm * w).sum(-1)
    d_e = Hm.sum(1)
    dv_isqrt = np.where(d_v > 0, 1.0 / np.sqrt(np.maximum(d_v, 1e-12)), 0.0).astype(f32)
    de_inv = np.where(d_e > 0, 1.0 / np.maximum(d_e, 1e-12), 0.0).astype(f32)
    h_scaled = (Hm * dv_isqrt[..., None]).astype(f32)
    h_target = (h_scaled[:, 0] * (w * de_inv)).astype(f32)
    return {**{k: np.ascontiguousarray(agent_feat[..., list(ch)]) for k, ch in AGENT_GROUPS.items()},
            "node_select": sel, "key_mask": nm.astype(f32), "pe": pe,
            **{k: np.ascontiguousarray(geo[..., list(ch)]) for k, ch in GEO_GROUPS.items()},
            "u_bie": u(scene["bie"]), "u_bfe": u(scene["bfe"]),
            "beh_mask": np.ascontiguousarray(step.transpose(0, 2, 1)).astype(f32),
            "h_scaled": h_scaled, "h_target": h_target}


def target_anchor(scene: dict, c: NpuConstants) -> np.ndarray:
    """(B,F,2) float32 constant-velocity anchor of each target (``hit.model.cv_anchor`` of the
    target's state at t0 relative to itself: v0·k·dt, k = 1..F), 0 if the target's t0 step is absent."""
    am = np.asarray(scene["agent_mask"], bool)
    a0 = np.asarray(scene["node_agent"])[:, 0]
    v0 = np.where(am[a0, -1][:, None], np.asarray(scene["agent_hist"], np.float32)[a0, -1, 2:4], 0.0).astype(np.float32)
    t = np.float32(c.dt) * np.arange(1, c.fut_steps + 1, dtype=np.float32)
    p0 = np.zeros_like(v0)
    path = p0[:, None, :] + v0[:, None, :] * t[None, :, None]
    return path.astype(np.float32) if c.cv_anchor else np.zeros_like(path, np.float32)


def log_softmax(x: np.ndarray) -> np.ndarray:
    """log_softmax over the last axis, float32."""
    x = np.asarray(x, np.float32)
    m = x.max(-1, keepdims=True)
    return (x - m - np.log(np.exp(x - m).sum(-1, keepdims=True))).astype(np.float32)


def softplus(x: np.ndarray) -> np.ndarray:
    """log(1 + e^x), numerically stable (PyTorch's threshold 20: x itself beyond)."""
    x = np.asarray(x, np.float32)
    return np.where(x > 20, x, np.log1p(np.exp(np.minimum(x, 20)))).astype(np.float32)


def decode_outputs(out: dict[str, np.ndarray], anchor: np.ndarray, c: NpuConstants, k: int = 3
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NPU outputs (``npu_output_names``) + anchor (B,F,2) -> (traj (B,k,F,5), mode_logp (B,9), mode_index (B,k) int64).

    mode m = 3·lat + lon, log P(m) = log_softmax(lat) + log_softmax(lon) (``hit.model``); the k
    most probable modes, most probable first (ties: the lower mode number first);
    μ = anchor + out_scale·raw_μ, σ = out_scale·(softplus(raw_σ) + σ_min), ρ = ρ_max·tanh(raw_ρ)
    (``hit.model.gaussian_params``)."""
    lat, lon = log_softmax(out["lat_logits"]), log_softmax(out["lon_logits"])
    B = lat.shape[0]
    logp = (lat[:, :, None] + lon[:, None, :]).reshape(B, -1)
    idx = np.argsort(-logp, axis=1, kind="stable")[:, :k].astype(np.int64)
    raw_mu = np.concatenate([np.asarray(out[f"raw_mu_{j + 1}"], np.float32) for j in range(c.dec_steps)], axis=2)
    mu = np.take_along_axis(raw_mu, idx[:, :, None, None], axis=1)
    sr = np.take_along_axis(np.asarray(out["raw_sr"], np.float32), idx[:, :, None, None], axis=1)
    traj = np.concatenate([anchor[:, None] + np.float32(c.out_scale) * mu,
                           np.float32(c.out_scale) * (softplus(sr[..., 0:2]) + np.float32(c.sigma_min)),
                           np.float32(c.rho_max) * np.tanh(sr[..., 2:3])], axis=-1).astype(np.float32)
    return traj, logp, idx


@dataclass(frozen=True)
class PackedCall:
    """One static-shape NPU call: ``scene`` (scene-level inputs of ``batch`` target slots and
    ``agents`` agent rows) and ``windows`` (W_used,) int64: the window index of each used slot
    (slots ``0..W_used-1``; the rest are empty)."""

    scene: dict
    windows: np.ndarray


def present_nodes(hist_mask: np.ndarray) -> np.ndarray:
    """(W,N) bool: node n of window w needs an agent row (the target always; others when observed at t0,
    ``hit.inputs``' node_mask, the only nodes ``forward_scene`` reads)."""
    p = np.asarray(hist_mask, bool)[:, -1].copy()
    p[:, 0] = True
    return p


def pack_windows(inputs: dict, batch: int, agents: int) -> list[PackedCall]:
    """Window inputs (``hit.inputs.INPUT_NAMES`` -> (W, ...)) -> ``PackedCall`` list, in window order.

    Windows are taken in order while the call has a free target slot and room for their present
    nodes (``present_nodes``) in ``agents`` rows; each window's nodes get their own agent rows (its
    own neighbour histories, as ``hit.inputs.scene_from_windows``). Absent nodes and empty slots
    point at row 0 with node_mask False (never read: their tokens are zeroed, their steps masked).
    A window with more present nodes than ``agents`` is a ``ConfigError``."""
    hist, hmask = np.asarray(inputs["hist"], np.float32), np.asarray(inputs["hist_mask"], bool)
    W, T, N, C = hist.shape
    pres = present_nodes(hmask)
    counts = pres.sum(1)
    if counts.max(initial=0) > agents:
        raise ConfigError(f"a window has {counts.max()} present nodes, more than the {agents} agent rows of a call")
    calls, w = [], 0
    while w < W:
        used, rows = [], 0
        while w < W and len(used) < batch and rows + counts[w] <= agents:
            used.append(w)
            rows += counts[w]
            w += 1
        ah = np.zeros((agents, T, C), np.float32)
        am = np.zeros((agents, T), bool)
        na = np.zeros((batch, N), np.int64)
        nmask = np.zeros((batch, N), bool)
        r = 0
        for slot, wi in enumerate(used):
            for n in np.flatnonzero(pres[wi]):
                ah[r], am[r] = hist[wi, :, n], hmask[wi, :, n]
                na[slot, n] = r
                r += 1
            nmask[slot] = pres[wi]
        nmask[:, 0] = True  # empty slots: a target of zeros (row 0 when unused), outputs dropped
        nm_in = np.asarray(inputs["node_mask"], bool)
        nmask[:len(used)] &= nm_in[used] | (np.arange(N) == 0)
        scene = {"agent_hist": ah, "agent_mask": am, "node_agent": na, "node_mask": nmask}
        for k in ("polar", "bie", "bfe"):
            v = np.zeros((batch, *np.asarray(inputs[k]).shape[1:]), np.float32)
            v[:len(used)] = inputs[k][used]
            scene[k] = v
        Hv = np.zeros((batch, N, np.asarray(inputs["H"]).shape[-1]), np.float32)
        Hv[:len(used)] = inputs["H"][used]
        scene["H"] = Hv
        calls.append(PackedCall(scene, np.asarray(used, np.int64)))
    return calls


def stack_feeds(calls: list[PackedCall], c: NpuConstants) -> dict[str, np.ndarray]:
    """``npu_feed`` of every call, stacked: name -> (calls, ...) float32, plus ``anchor (calls,B,F,2)``,
    ``windows (calls,B) int64`` (-1 for an empty slot)."""
    feeds = [npu_feed(p.scene, c) for p in calls]
    out = {k: np.stack([f[k] for f in feeds]) for k in FEED_NAMES}
    out["anchor"] = np.stack([target_anchor(p.scene, c) for p in calls])
    B = calls[0].scene["node_agent"].shape[0] if calls else 0
    win = np.full((len(calls), B), -1, np.int64)
    for i, p in enumerate(calls):
        win[i, :len(p.windows)] = p.windows
    out["windows"] = win
    return out
