"""Soak: many pairs through the graph with bounded memory. The 2,000-pair runs
are slow (`pytest -m slow test/test_soak.py`, or `python benchmarks/soak.py`); a short run
of the same code stays in the default suite."""
from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.ros
SOAK = Path(__file__).resolve().parents[1] / "benchmarks" / "soak.py"


def _soak_module():
    spec = importlib.util.spec_from_file_location("soak_benchmark", SOAK)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_ping_pong_is_continuous():
    from stereo_dic.synthetic.plate_stream import ping_pong
    order = ping_pong(4, 20)
    assert order[:8] == [0, 1, 2, 3, 2, 1, 0, 1]
    assert all(abs(a - b) == 1 for a, b in zip(order, order[1:], strict=False))


def test_a_short_soak_processes_every_pair_with_flat_memory():
    soak = _soak_module()
    r = soak.run_soak(150, mode="offline", width=128, height=112, distinct=6, warmup=30,
                      every=10)
    assert r.processed == 150 and r.lost == 0 and r.rejected == 0
    assert r.growth_mb < 15.0, r.samples
    assert len(r.samples) >= 10


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["offline", "live"])
def test_soak_2000_pairs(mode, ros_env):
    proc = subprocess.run([sys.executable, str(SOAK), "--frames", "2000", "--mode", mode,
                           "--no-write"], capture_output=True, text=True, timeout=900,
                          env=ros_env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "bounded                 yes" in proc.stdout
    assert "2000 / 0" in proc.stdout
