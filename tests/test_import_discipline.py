"""The runtime's import path must not pull in torch (DEVELOPERS.md: edge runs without it)."""
import subprocess
import sys

import pytest

TORCH_FREE = ["edge", "transports", "featurizer", "hit.schema", "hit.errors", "hit.data", "hit.sim", "hit.cli",
              "hit.metrics", "hit.baselines_kinematic"]


@pytest.mark.parametrize("module", TORCH_FREE)
def test_module_does_not_import_torch(module):
    code = (
        "import importlib, pkgutil, sys\n"
        f"m = importlib.import_module({module!r})\n"
        "for info in pkgutil.walk_packages(getattr(m, '__path__', []), m.__name__ + '.'):\n"
        "    importlib.import_module(info.name)\n"
        "bad = sorted(k for k in sys.modules if k == 'torch' or k.startswith('torch.'))\n"
        "print('TORCH' if bad else 'CLEAN')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("CLEAN"), f"{module} imports torch"
