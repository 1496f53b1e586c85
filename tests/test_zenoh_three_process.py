"""Three processes over Zenoh on loopback -- replay publisher -> runtime
(`hit-edge run`) -> subscriber -- every published frame answered, ids matching.

The router is embedded in the test process on a free port; the three others are clients of
it (multicast scouting off, ``ZenohConfig`` enforces it). Real zenoh, the real US-101
extract, the runtime's default model (``hit.paths.RUNTIME_ONNX``, the scene-level static
int8 HiT (S): the runtime builds its scene inputs from ``TrackBuffers.agent_history``). The
runtime answers every frame (``loop.answer="every"`` from a --config file) so the check is
exact; the live default (newest frame only) is the demo's. Every process has a deadline and
is killed if it outlives it.
"""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

from edge.config import load_config
from edge.predictor import OnnxPredictor
from edge.runtime import EdgeRuntime
from hit import paths
from transports import wire
from transports.zenoh_io import EmbeddedRouter, ZenohConfig, pick_free_port
from process_helpers import answer_every_config, kill_all, us101_clip

N_FRAMES = 120          # 12 s of the recording at 10 Hz
CLIP_START_S = 420.0    # a dense part: 20-30 vehicles per frame

# The subscriber process: client of the router, collects predictions and diagnostics, prints
# one JSON document when it has N of each (or gives up after an idle / total timeout).
SUBSCRIBER = textwrap.dedent("""
    import json, sys, threading, time
    import numpy as np
    from transports import wire
    from transports.frames import Diagnostics, PredictionFrame
    from transports.zenoh_io import ZenohConfig, open_session

    endpoint, n = sys.argv[1], int(sys.argv[2])
    lock, items = threading.Lock(), []
    def on_sample(s):
        with lock:
            items.append((str(s.key_expr), s.payload.to_bytes()))
    cfg = ZenohConfig(mode="client", connect=(endpoint,), listen=())
    preds, diags, keys = [], [], set()
    with open_session(cfg) as session:
        subs = [session.declare_subscriber(k, on_sample) for k in ("hit/predictions/**", "hit/diagnostics/**")]
        print("ready", flush=True)
        t_end, last = time.monotonic() + 120.0, None
        while time.monotonic() < t_end and (len(preds) < n or len(diags) < n):
            with lock:
                batch, items[:] = list(items), []
            for key, payload in batch:
                keys.add(key)
                f = wire.decode(payload)
                if isinstance(f, PredictionFrame):
                    preds.append({"source": f.source, "seq": f.seq, "t": f.t, "ids": f.track_id.tolist(),
                                  "cv": f.cv_fallback.tolist(), "n_modes": f.n_modes.tolist(),
                                  "finite": bool(np.isfinite(f.points).all()),
                                  "end": f.points[:, 0, -1, :2].tolist()})
                elif isinstance(f, Diagnostics):
                    diags.append({"seq": f.seq, "received": f.received, "predicted": f.predicted})
                last = time.monotonic()
            if last is not None and time.monotonic() - last > 15.0:
                break
            time.sleep(0.01)
        for s in subs:
            s.undeclare()
    print(json.dumps({"predictions": preds, "diagnostics": diags, "keys": sorted(keys)}), flush=True)
""")


@pytest.fixture(scope="module")
def clip(tmp_path_factory, us101_path):
    """N_FRAMES frames of the US-101 extract from CLIP_START_S, as an .npz the publisher plays,
    and the frames a local replay of it yields (what the runtime must answer)."""
    return us101_clip(us101_path, CLIP_START_S, N_FRAMES, tmp_path_factory.mktemp("three_process"))


def test_publisher_runtime_subscriber_processes(clip, tmp_path):
    clip_path, frames = clip
    assert OnnxPredictor(paths.RUNTIME_ONNX).is_scene          # the scene-level path is the one run
    cfg = answer_every_config(tmp_path / "edge.json", paths.RUNTIME_ONNX)
    sub = rt = pub = None
    with EmbeddedRouter(pick_free_port()) as router:
        ep = router.endpoint
        try:
            sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, ep, str(N_FRAMES)], stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True, cwd=paths.REPO_ROOT)
            assert sub.stdout.readline().strip() == "ready", sub.stderr.read()
            rt = subprocess.Popen([sys.executable, "-m", "hit.cli", "run", "--source", "zenoh", "--sink", "zenoh",
                                   "--connect", ep, "--zenoh-mode", "client", "--config", str(cfg),
                                   "--idle-timeout", "5"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=paths.REPO_ROOT)
            # the publisher waits until the runtime's subscriber matches hit/tracks/<source>
            pub = subprocess.Popen([sys.executable, "-m", "transports.publish", str(clip_path), "--connect", ep,
                                    "--mode", "client", "--realtime", "--speed", "5", "--wait-subscriber", "60"],
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=paths.REPO_ROOT)
            pub_out, pub_err = pub.communicate(timeout=120)
            sub_out, sub_err = sub.communicate(timeout=150)
            _, rt_err = rt.communicate(timeout=60)
        finally:
            kill_all(pub, sub, rt)
    assert pub.returncode == 0, pub_err + pub_out
    assert f"published {N_FRAMES} frames" in pub_out
    assert sub.returncode == 0, sub_err
    assert rt.returncode == 0, rt_err
    assert f"answered {N_FRAMES} of {N_FRAMES} frames" in rt_err, rt_err

    got = json.loads(sub_out.strip().splitlines()[-1])
    preds, diags = got["predictions"], got["diagnostics"]
    source = frames[0].source
    assert got["keys"] == ["hit/diagnostics/hit-edge", f"hit/predictions/{source}"]
    # every published frame answered exactly once, in order, with the frame's ids
    assert [p["seq"] for p in preds] == [f.seq for f in frames] == list(range(N_FRAMES))
    assert [d["seq"] for d in diags] == list(range(N_FRAMES))
    n_model = 0
    for f, p, d in zip(frames, preds, diags):
        assert (p["source"], p["t"]) == (f.source, f.t)
        assert sorted(p["ids"]) == sorted(f.tracks.track_id.tolist())
        assert (d["received"], d["predicted"]) == (len(f), len(p["ids"]))
        assert p["finite"]
        n_model += sum(not c for c in p["cv"])
        assert all((m == 1) if c else (m >= 1) for c, m in zip(p["cv"], p["n_modes"]))
    # objects present since before the clip reach 3 s of history within it: the model answers
    assert n_model > 0.3 * sum(len(f) for f in frames)
    # the runtime process ran the scene-level default model: its most probable mode's end point
    # is, bit for bit, an in-process runtime's on the same frames as the wire carried them (no
    # frame budget is set, so nothing timing-dependent decides which objects the model answers)
    ref = EdgeRuntime(load_config(cfg))
    ref.warmup()
    compared = 0
    for f, p in zip(frames, preds):
        pr, _ = ref.process(wire.decode(wire.encode(f, ZenohConfig().wire_format)))
        ends = pr.points[:, 0, -1, :2].tolist()
        mine = {int(t): (bool(c), e) for t, c, e in zip(pr.track_id, pr.cv_fallback, ends)}
        for tid, c, e in zip(p["ids"], p["cv"], p["end"]):
            c_ref, e_ref = mine[tid]
            if not c and not c_ref:
                assert e == e_ref, (f.seq, tid, e, e_ref)
                compared += 1
    assert compared > 0.3 * sum(len(f) for f in frames)
