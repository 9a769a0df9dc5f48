"""Control compute per scan: setpoint + strategy + safety + building the /scan record, no I/O; and per block.

Two passes over the same inputs (the shipped pilot config, config/emulator.toml), interleaved in rounds so machine
load hits both alike. The plain pass times ``Controller.step`` and ``scan_record`` untouched: the totals. The
instrumented pass puts a timing proxy (``_Timed``, bench-only) in front of each block the production objects call,
in place, so the blocks run as the Controller calls them, in its order, on its state; each block's figure is the
median over scans of its time inside that call (both valves summed for backlash and the servo). The proxies' own
cost lands in their callers, so the instrumented figures are for where the time goes, the plain ones for the totals.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from phplc.config import load_config  # noqa: E402
from phplc.engine.clock import Tick  # noqa: E402
from phplc.engine.controller import Controller, ControllerInputs  # noqa: E402
from phplc.io.tags import Quality, TagValue  # noqa: E402
from phplc.log.scanrecord import scan_record  # noqa: E402

BINDINGS = {"ph": "ph", "acid_flow": "acid_flow", "base_flow": "base_flow"}
#: The blocks of the per-block figures, in the order a scan runs them.
BLOCKS = ("setpoint", "feedforward", "buffer", "fuzzy", "outer", "inner", "servo", "backlash", "safety")


def _inputs(k: int) -> tuple[ControllerInputs, dict[str, TagValue]]:
    """Scan ``k``'s inputs: the pH sweeping 7 ± 0.3 (the fuzzy table's busy region), the flows jittering."""
    ph = 7.0 + 0.3 * ((k % 200) / 100.0 - 1.0)
    x = ControllerInputs(
        t=k * 0.1,
        dt=0.1,
        ph=ph,
        acid_flow=0.25 + 1e-4 * (k % 7),
        base_flow=0.5 - 1e-4 * (k % 5),
        acid_conductivity=39.4,
        base_conductivity=11.5,
        acid_valve_position=25.0,
        base_valve_position=50.0,
    )
    values = {
        "ph": TagValue(ph, Quality.GOOD, (16608, 0)),
        "acid_flow": TagValue(0.25, Quality.GOOD, (16000, 0)),
        "base_flow": TagValue(0.5, Quality.GOOD, (16128, 0)),
    }
    return x, values


class _Timed:
    """Bench-only proxy: forwards everything to ``block``, and adds the time of each ``step`` to ``acc[name]``."""

    def __init__(self, block: Any, name: str, acc: dict[str, float]) -> None:
        self._block, self._name, self._acc = block, name, acc

    def step(self, *args: Any) -> Any:
        t0 = time.perf_counter()
        out = self._block.step(*args)
        self._acc[self._name] += time.perf_counter() - t0
        return out

    def __getattr__(self, attr: str) -> Any:
        return getattr(self._block, attr)


def _instrument(ctl: Controller, acc: dict[str, float]) -> None:
    """Put a proxy in front of every block ``ctl`` calls (after its first scan, which may rebuild some)."""
    st = ctl.strategy
    ctl.setpoint = _Timed(ctl.setpoint, "setpoint", acc)  # type: ignore[assignment]
    ctl.safety = _Timed(ctl.safety, "safety", acc)  # type: ignore[assignment]
    if st.ff is not None:
        st.ff = _Timed(st.ff, "feedforward", acc)  # type: ignore[assignment]
    if st.buffer is not None:
        st.buffer = _Timed(st.buffer, "buffer", acc)  # type: ignore[assignment]
    fuzzy = getattr(st.outer, "fuzzy", None)
    if fuzzy is not None:
        st.outer.fuzzy = _Timed(fuzzy, "fuzzy", acc)  # type: ignore[attr-defined]
    st.outer = _Timed(st.outer, "outer", acc)  # type: ignore[assignment]
    st.inner = _Timed(st.inner, "inner", acc)  # type: ignore[assignment]
    for name in ("acid_servo", "base_servo"):
        if getattr(st, name) is not None:
            setattr(st, name, _Timed(getattr(st, name), "servo", acc))
    st.acid_comp = _Timed(st.acid_comp, "backlash", acc)  # type: ignore[assignment]
    st.base_comp = _Timed(st.base_comp, "backlash", acc)  # type: ignore[assignment]


def run(quick: bool = False) -> dict[str, float]:
    cfg = load_config(ROOT / "config" / "emulator.toml")
    plain, timed = Controller(cfg), Controller(cfg)
    acc = dict.fromkeys(BLOCKS, 0.0)
    for ctl in (plain, timed):
        ctl.step(_inputs(0)[0])
    _instrument(timed, acc)
    n = 2000 if quick else 20000
    rounds = 4
    samples: dict[str, list[float]] = {
        k: [] for k in ("control", "total", "timed_control", "record", *BLOCKS, "strategy_glue")
    }
    k = 1
    for _ in range(rounds):
        for ctl in (plain, timed):
            for _ in range(n // rounds):
                x, values = _inputs(k)
                k += 1
                if ctl is timed:
                    for name in BLOCKS:
                        acc[name] = 0.0
                t0 = time.perf_counter()
                y = ctl.step(x)
                t1 = time.perf_counter()
                scan_record(
                    Tick(k, x.t, 0.0, 0), x, y, values, BINDINGS, latency_s=0.0, exec_s=0.0, overruns=0, write_ok=True
                )
                t2 = time.perf_counter()
                if ctl is plain:
                    samples["control"].append(t1 - t0)
                    samples["total"].append(t2 - t0)
                    continue
                samples["timed_control"].append(t1 - t0)
                samples["record"].append(t2 - t1)
                for name in BLOCKS:
                    samples[name].append(acc[name])
                # The strategy's own work: its call, less the blocks it calls (the proxies' overhead included).
                strategy = t1 - t0 - acc["setpoint"] - acc["safety"]
                inside = acc["feedforward"] + acc["buffer"] + acc["outer"] + acc["inner"] + acc["servo"]
                samples["strategy_glue"].append(strategy - inside - acc["backlash"])
    us = {name: statistics.median(v) * 1e6 for name, v in samples.items()}
    out = {
        "control_only_us_per_scan": us["control"],
        "control_us_per_scan": us["total"],
        "control_record_us_per_scan": us["record"],
    }
    for name in (*BLOCKS, "strategy_glue"):
        out[f"control_{name}_us"] = us[name]
    out["control_outer_less_fuzzy_us"] = us["outer"] - us["fuzzy"]
    out["control_instrumented_us_per_scan"] = us["timed_control"]
    return out


if __name__ == "__main__":
    print(json.dumps(run("--quick" in sys.argv), indent=2))
