"""benchmarks/bench_gpu.py runs end to end (on the CPU here; on a GPU it is the measurement)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from test_recipe import checkout_env

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_gpu.py"


@pytest.mark.slow
def test_the_gpu_benchmark_runs_on_the_cpu_and_prints_each_measurement():
    out = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            "--device",
            "cpu",
            "--preset",
            "quick",
            "--frames",
            "1100",
            "--cpu-frames",
            "2100",
            "--every",
            "1000",
            "--modes",
            "eager",
            "--methods",
            "sac",
            "--queries",
            "64",
            "--epochs",
            "1",
            "--ratio-method",
            "annopref",
        ],
        capture_output=True,
        text=True,
        timeout=1200,
        env={**checkout_env(), "OMP_NUM_THREADS": "1"},
    )
    assert out.returncode == 0, out.stderr[-3000:]
    text = out.stdout
    for variant in ("pebble", "paper K=16", "contribution"):
        assert re.search(rf"{re.escape(variant)}\s+cpu:\s+\d+\.\d+ s\s+cpu:\s+\d+\.\d+ s", text), text
    assert re.search(r"sac\s+eager\s+\d+\.\d+ steps/s", text), text
    assert re.search(r"cpu: \d+\.\d+ steps/s, cpu: \d+\.\d+ steps/s, cpu / cpu: \d+\.\dx", text), text
    assert "device: " not in text  # the card is named only on CUDA
