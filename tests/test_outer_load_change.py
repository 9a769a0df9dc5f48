"""The share loop's fast trim after a load change, through the real CLI (emulator process, lockstep, MCAP).

Issue 21: on the commissioned pilot without feedforward the pH came back from 10.8 after the −20 % acid step and
then sat at ~6.8, just outside ±0.2, for ~80 s: the fast integral had carried the trim past the new equilibrium
during the return, and inside the band only the slow rate was left to take it back (248 s to be back for good,
target 180 s). docs/strategy.md, "After a load change: the overshoot taken back".
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from .conftest import ROOT

SCENARIO = """\
name = "load-change"
description = "the disturbance experiment's two acid feed steps, without feedforward, on the commissioned pilot"
duration_s = 1300.0
short_duration_s = 1300.0
plant = "pilot"
seed = 4
disturbances = "{disturbances}"

[plant_overrides]
"operating_point.ph" = 7.0
"operating_point.total_flow_lpm" = 0.75

[controller.setpoint]
value = 7.0

[[variants]]
name = "no_ff"
controller = {{ strategy = {{ feedforward = {{ enabled = false }} }} }}
"""


def test_the_commissioned_pilot_recovers_from_the_acid_feed_steps_without_feedforward(tmp_path: Path) -> None:
    """Both steps (+20 % at 300 s, −20 % of nominal at 900 s) are removed by the trim alone within the issue's
    180 s, and the fast phase took back what it carried past: the pH does not sit outside ±0.2 after the return."""
    scenario = tmp_path / "load-change.toml"
    scenario.write_text(
        SCENARIO.format(disturbances=(ROOT / "config" / "scenarios" / "disturbance.toml").as_posix()),
        encoding="utf-8",
    )
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "phplc.cli", "experiment", str(scenario), "--out", str(out)]
    cmd += ["--config", str(ROOT / "config" / "commissioned" / "pilot.toml")]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    m = json.loads((out / "metrics.json").read_text())["metrics"]["no_ff"]
    assert m["failsafe_scans"] == 0
    up, down = m["disturbances"]
    assert (up["at_s"], down["at_s"]) == (300.0, 900.0)
    assert up["max_abs_dev_ph"] > 2.0 and down["max_abs_dev_ph"] > 3.0  # felt: the trim alone must remove them
    assert up["recovery_s"] is not None and up["recovery_s"] <= 180.0
    assert down["recovery_s"] is not None and down["recovery_s"] <= 180.0  # 248 s before the fix
