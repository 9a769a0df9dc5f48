"""The control program: setpoint → strategy → safety, wired once, executed once per scan. Pure and deterministic.

Everything the program needs arrives in ``ControllerInputs`` (values with bad quality already turned into NaN, the
scan time and period, operator requests), so a logged scan can be re-executed bit for bit by ``phplc replay
--verify``. The shell (scan engine) reads tags, calls ``step`` and writes what comes out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .config import Config
from .control.setpoint import SetpointBlock, SetpointOutput
from .control.strategy import ProcessInputs, Strategy, StrategyOutput
from .safety import OperatorRequest, Safety, SafetyInputs, SafetyOutput

NAN = math.nan


@dataclass(slots=True)  # built every scan: a frozen dataclass costs 5× more to construct
class ControllerInputs:
    t: float  # scan time, s since start (plant time in lockstep)
    dt: float  # scan period, s
    ph: float
    acid_flow: float
    base_flow: float
    acid_conductivity: float = NAN
    base_conductivity: float = NAN
    acid_valve_position: float = NAN
    base_valve_position: float = NAN
    comm_ok: bool = True
    setpoint_override: float | None = None
    operator: OperatorRequest | None = None


@dataclass(slots=True)  # built every scan: a frozen dataclass costs 5× more to construct
class ControllerOutputs:
    setpoint: SetpointOutput
    strategy: StrategyOutput
    safety: SafetyOutput

    @property
    def acid_valve(self) -> float:
        return self.safety.acid_valve

    @property
    def base_valve(self) -> float:
        return self.safety.base_valve


class Controller:
    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.setpoint = SetpointBlock(cfg.setpoint)
        self.strategy = Strategy(cfg)
        self.safety = Safety(cfg.safety, (self.strategy.acid_pid.last_output, self.strategy.base_pid.last_output))
        self._override_prev: tuple[float, float] | None = None

    def step(self, x: ControllerInputs) -> ControllerOutputs:
        if x.setpoint_override is not None:
            self.setpoint.set_override(x.setpoint_override, x.t)
        sp = self.setpoint.step(x.t, x.dt)
        st = self.strategy.step(
            ProcessInputs(x.ph, x.acid_flow, x.base_flow, x.acid_conductivity, x.base_conductivity),
            sp.value,
            x.dt,
            self._override_prev,
        )
        sf = self.safety.step(
            SafetyInputs(
                comm_ok=x.comm_ok,
                ph=x.ph,
                acid_flow_ok=math.isfinite(x.acid_flow),
                base_flow_ok=math.isfinite(x.base_flow),
                acid_valve_position=x.acid_valve_position,
                base_valve_position=x.base_valve_position,
                uses_flows=self.strategy.kind != "fuzzy",
            ),
            (st.acid_valve, st.base_valve),
            x.dt,
            x.operator,
        )
        self._override_prev = (sf.acid_valve, sf.base_valve) if sf.overridden else None
        return ControllerOutputs(sp, st, sf)
