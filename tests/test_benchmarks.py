"""The prepared GPU check runs end to end (as a CPU dry run), so it works the day a GPU is lent."""

import os
import re
import subprocess
import sys
from pathlib import Path

from sb3_tdmpc.common.precision import native_bfloat16

ROOT = Path(__file__).resolve().parents[1]


def test_device_check_dry_run_on_cpu(tmp_path):
    env = {**os.environ, "OUT": str(tmp_path), "PYTHON": sys.executable}
    result = subprocess.run(
        ["bash", "benchmarks/device_check.sh", "--device", "cpu", "--quick"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    summary = (tmp_path / "summary.txt").read_text()
    assert re.search(r"CUDA tests +passed", summary)  # collected, and skipped without a GPU
    assert re.search(r"size 1 float32 eager +plan [\d.]+ ms, update [\d.]+ ms, learn [\d.]+ env steps/s", summary)
    assert ("size 1 bfloat16 eager" in summary) == native_bfloat16("cpu")
    assert re.search(r"training +finished; 300 of 300 env steps", summary)
    assert re.search(r"training eval return +step 300: -?\d+", summary)
    for name in ("speed_cpu.json", "tests.log", "train.log", "device.txt"):
        assert (tmp_path / name).is_file(), name
