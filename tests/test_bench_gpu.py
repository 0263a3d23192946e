"""benchmarks/bench_gpu.py runs end to end on CPU at its shrunk size (the GPU run uses the same code)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
from conftest import ROOT


@pytest.mark.slow
def test_bench_gpu_runs_shrunk_on_cpu(tmp_path):
    output = tmp_path / "gpu.md"
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_gpu.py"), "--shrink", "--steps", "2",
                           "--warmup", "1", "--repeats", "1", "--output", str(output)],
                          env=dict(os.environ, OMP_NUM_THREADS="1"), cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    table = output.read_text()
    assert "| training step (forward, backward, optimizer) |" in table and "| samples/s |" in table
    assert "forward FLOPs per sample (counted)" in table
    for views in (1, 4, 10):
        assert f"forward, 1 sample of {views} views |" in table
