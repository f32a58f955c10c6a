"""bench/gpu_smoke.sh --tiny: the GPU smoke test's code path, on CPU with tiny shapes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_smoke_tiny_runs_on_cpu(tmp_path: Path) -> None:
    out = tmp_path / "smoke.json"
    env = {**os.environ, "PYTHON": sys.executable}
    proc = subprocess.run(
        ["bash", str(ROOT / "bench" / "gpu_smoke.sh"), "--tiny", "--json", str(out)],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    for section in ("bf16 training step", "sampling latency (Table 6)", "policy latency per control step"):
        assert section in proc.stdout
    res = json.loads(out.read_text())
    assert res["tiny"] and res["device"].startswith("CPU")
    assert set(res["table6_s"]) == {"50", "10"} and res["table6_s"]["50"] > res["table6_s"]["10"]
    assert set(res["table7_s"]) == {"DP, 1 of 4 open loop", "DP, 4 of 4 open loop", "MLP"}
    assert res["train"]["step_s"] > 0 and res["train"]["estimate_bytes"] > 0
