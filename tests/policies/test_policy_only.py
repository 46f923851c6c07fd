"""The plugin without the [sim] extra: lerobot-train of one stage with MuJoCo & co. hidden from the process.

CI also runs ``tests/policy_only.py`` in a venv made with ``pip install -e .`` alone (see ``.ci/run``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "policy_only.py"


def test_policy_trains_a_stage_without_the_sim_packages(tmp_path):
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TQDM_DISABLE": "1"}
    result = subprocess.run(
        [sys.executable, str(SCRIPT), str(tmp_path), "--block"], capture_output=True, text=True, env=env, timeout=600
    )
    assert result.returncode == 0, result.stderr[-6000:]
    assert "policy-only OK: trained skill 'flip'" in result.stdout
    assert (tmp_path / "out" / "checkpoints" / "last" / "pretrained_model" / "orthoskill_state.json").exists()
