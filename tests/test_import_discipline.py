"""The runtime's import path must not pull in torch (DEVELOPERS.md: edge runs without it).

One fresh interpreter imports every module below (and all their submodules) in turn and
records, per module, whether torch was in ``sys.modules`` right after it: the first module
that pulls torch in is named.
"""
import json
import subprocess
import sys

TORCH_FREE = ["edge", "transports", "featurizer", "hit.schema", "hit.errors", "hit.data", "hit.sim", "hit.cli",
              "hit.metrics", "hit.baselines_kinematic", "hit.inputs"]

_PROBE = """
import importlib, json, pkgutil, sys
out = {}
for name in json.loads(sys.argv[1]):
    m = importlib.import_module(name)
    for info in pkgutil.walk_packages(getattr(m, '__path__', []), m.__name__ + '.'):
        importlib.import_module(info.name)
    out[name] = any(k == 'torch' or k.startswith('torch.') for k in sys.modules)
print(json.dumps(out))
"""


def test_runtime_modules_do_not_import_torch():
    proc = subprocess.run([sys.executable, "-c", _PROBE, json.dumps(TORCH_FREE)],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    torch_after = json.loads(proc.stdout.strip().splitlines()[-1])
    first = next((name for name in TORCH_FREE if torch_after[name]), None)
    assert first is None, f"importing {first} (or its submodules) pulls in torch"


def test_probe_detects_torch():
    """The probe itself can fail: a module that imports torch is reported."""
    proc = subprocess.run([sys.executable, "-c", _PROBE, json.dumps(["hit.model"])],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {"hit.model": True}
