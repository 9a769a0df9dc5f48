"""The control program: setpoint → strategy → safety, wired once, executed once per scan. Pure and deterministic.

With ``[oscillation]`` on, the limit-cycle detector (phplc/control/oscillation.py) runs on the pH error before the
strategy, which it gives its gain factor, and its alarm, ``oscillation``, joins safety's (so it reaches the events,
the metrics and the operator interface the way every alarm does).

Everything the program needs arrives in ``ControllerInputs`` (values with bad quality already turned into NaN, the
scan time and period, operator requests), so a logged scan can be re-executed bit for bit by ``phplc replay
--verify``. The shell (scan engine) reads tags, calls ``step`` and writes what comes out.
"""

from __future__ import annotations

import math
from dataclasses import replace

from ..config import Config
from ..control.oscillation import OscillationDetector, OscillationOutput
from ..control.perscan import per_scan
from ..control.safety import Safety, SafetyInputs, SafetyOutput
from ..control.setpoint import SetpointBlock, SetpointOutput
from ..control.signals import ControllerInputs
from ..control.strategy import ProcessInputs, Strategy, StrategyOutput

NAN = math.nan
#: No instrument reads beyond this in any unit. A larger finite value comes from a garbled register or a wrong
#: scale on a tag without valid limits; it is treated like bad quality (NaN: held, alarmed, FAILSAFE after
#: ``comm_loss_scans``) instead of overflowing a block's arithmetic (the PIDs refuse non-finite intermediates).
IMPLAUSIBLE = 1e12
#: The alarm the oscillation detector raises.
OSCILLATION_ALARM = "oscillation"


def _usable(v: float) -> float:
    return v if -IMPLAUSIBLE < v < IMPLAUSIBLE else NAN


@per_scan
class ControllerOutputs:
    setpoint: SetpointOutput
    strategy: StrategyOutput
    safety: SafetyOutput
    oscillation: OscillationOutput | None = None  # None: the detector is off

    @property
    def acid_valve(self) -> float:
        return self.safety.acid_valve

    @property
    def base_valve(self) -> float:
        return self.safety.base_valve


class Controller:
    def __init__(self, cfg: Config) -> None:
        self.cfg = cfg
        self.setpoint = SetpointBlock(cfg.setpoint.to_params())
        self.strategy = Strategy(cfg.strategy_params())
        self.safety = Safety(cfg.safety.to_params(), self.strategy.initial_valves)
        self._override_prev: tuple[float, float] | None = None
        osc = cfg.oscillation
        self.oscillation = OscillationDetector(osc.to_params()) if osc.enabled else None
        self._sp_prev = NAN  # the first scan counts as a setpoint change: its transient is no cycle either
        self._osc_alarm = False

    def _with_alarm(self, sf: SafetyOutput, on: bool) -> SafetyOutput:
        """``sf`` with the oscillation alarm active, raised or cleared as ``on`` says."""
        was, self._osc_alarm = self._osc_alarm, on
        if not (on or was):
            return sf
        name = OSCILLATION_ALARM
        alarms = tuple(sorted({*sf.alarms, name})) if on else sf.alarms
        raised = tuple(sorted({*sf.raised, name})) if on and not was else sf.raised
        cleared = tuple(sorted({*sf.cleared, name})) if was and not on else sf.cleared
        return replace(sf, alarms=alarms, raised=raised, cleared=cleared)

    def step(self, x: ControllerInputs) -> ControllerOutputs:
        if x.setpoint_override is not None:
            self.setpoint.set_override(x.setpoint_override, x.t)
        sp = self.setpoint.step(x.t, x.dt)
        ph, acid_flow, base_flow = _usable(x.ph), _usable(x.acid_flow), _usable(x.base_flow)
        osc: OscillationOutput | None = None
        gain = 1.0
        if self.oscillation is not None:
            changed = sp.value != self._sp_prev
            self._sp_prev = sp.value
            osc = self.oscillation.step(sp.value - ph, x.dt, changed)
            gain = osc.gain
        acid_position, base_position = _usable(x.acid_valve_position), _usable(x.base_valve_position)
        st = self.strategy.step(
            ProcessInputs(
                ph,
                acid_flow,
                base_flow,
                _usable(x.acid_conductivity),
                _usable(x.base_conductivity),
                acid_position,
                base_position,
            ),
            sp.value,
            x.dt,
            self._override_prev,
            gain,
        )
        sf = self.safety.step(
            SafetyInputs(
                x.comm_ok,
                ph,
                acid_flow == acid_flow,  # not NaN
                base_flow == base_flow,
                acid_position,
                base_position,
                self.strategy.uses_flow_meters,
                x.recording_ok,
            ),
            (st.acid_valve, st.base_valve),
            x.dt,
            x.operator,
        )
        self._override_prev = (sf.acid_valve, sf.base_valve) if sf.overridden else None
        if osc is None:
            return ControllerOutputs(sp, st, sf)
        return ControllerOutputs(sp, st, self._with_alarm(sf, osc.oscillating), osc)
