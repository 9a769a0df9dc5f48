"""One feed line of the pilot (acid: P200, CV200, FT200; base: P210, CV210, FT210): pump, valve, dead time, FT.

In signal order: valve (``valves.Valve``) → stem position → inherent characteristic → flow = pump capacity ×
characteristic × pump running → dead time → flow transmitter (first-order lag + noise, damped or white) →
measured flow. The delivered flow after the dead time is what enters the tank. All lags are updated exactly for
inputs held over a sub-step; pump wear and supply-head drifts scale the capacity.
"""

from __future__ import annotations

import math
from collections import deque

from .characteristic import valve_characteristic
from .instruments import TransmitterRange
from .params import LineParams
from .valves import Valve

__all__ = ["FeedLine"]


class FeedLine:
    """One feed line: pump, valve, dead time and flow transmitter (no noise here: callers pass the draw).

    ``initial_valve_pct`` puts the stem exactly there (settled, play centred); without it the line settles at
    ``initial_command_pct``. Drifts (pump wear, supply head) are linear in % of nominal per second until changed.
    """

    __slots__ = (
        "_buf",
        "_delay",
        "_ft_dec",
        "_ft_h",
        "_ft_tau",
        "_head_pct",
        "_head_rate",
        "_kind",
        "_max_flow",
        "_noise_a",
        "_noise_b",
        "_noise_damped",
        "_noise_h",
        "_noise_n",
        "_pump_pct",
        "_pump_rate",
        "_rangeability",
        "_t",
        "capacity_lpm",
        "delivered_lpm",
        "ft_lagged_lpm",
        "ft_noise_sd",
        "ft_range",
        "pump_tripped",
        "valve",
    )

    def __init__(
        self, params: LineParams, *, initial_command_pct: float = 0.0, initial_valve_pct: float | None = None
    ) -> None:
        self.valve = Valve(params.valve, command_pct=initial_command_pct, position_pct=initial_valve_pct)
        self._kind = params.valve.characteristic
        self._rangeability = params.valve.rangeability
        self._max_flow = params.pump.max_flow_lpm
        self.capacity_lpm = self._max_flow
        self._pump_pct = self._head_pct = 100.0
        self._pump_rate = self._head_rate = 0.0
        self._delay = params.transport_delay_s
        ft = params.flow_transmitter
        self._ft_tau = ft.tau_s
        self._ft_h = -1.0
        self._ft_dec = 1.0
        self.ft_noise_sd = ft.noise_sd_lpm
        self._noise_damped = ft.noise_model == "damped"
        self._noise_n = 0.0
        self._noise_h = -1.0
        self._noise_a = self._noise_b = 0.0
        self.ft_range = TransmitterRange(ft.range_low_lpm, ft.range_high_lpm)
        self.pump_tripped = False
        self._t = 0.0
        q0 = self.source_flow_lpm
        self.delivered_lpm = q0
        self.ft_lagged_lpm = q0
        # Dead-time history as (end time, flow) pieces, each flow held over the piece; the first stands for
        # the whole settled past.
        self._buf: deque[tuple[float, float]] = deque([(0.0, q0)])

    @property
    def source_flow_lpm(self) -> float:
        """Flow the pump and valve pass right now (before the dead time), L/min."""
        if self.pump_tripped:
            return 0.0
        return self.capacity_lpm * valve_characteristic(self.valve.position_pct, self._kind, self._rangeability)

    def set_drift(self, *, pump_pct_per_s: float | None = None, head_pct_per_s: float | None = None) -> None:
        """Start, change or stop (0) a drift; what has drifted so far stays."""
        if pump_pct_per_s is not None:
            self._pump_rate = pump_pct_per_s
        if head_pct_per_s is not None:
            self._head_rate = head_pct_per_s

    def reset_drift(self) -> None:
        """No drift, pump and supply head back to nominal."""
        self._pump_rate = self._head_rate = 0.0
        self._pump_pct = self._head_pct = 100.0
        self.capacity_lpm = self._max_flow

    def _drift(self, h: float) -> None:
        # Pump wear scales the delivered flow; at a fixed opening the flow goes as √(head) (Bernoulli).
        self._pump_pct = max(0.0, self._pump_pct + self._pump_rate * h)
        self._head_pct = max(0.0, self._head_pct + self._head_rate * h)
        self.capacity_lpm = self._max_flow * self._pump_pct * 0.01 * math.sqrt(self._head_pct * 0.01)

    def advance(self, h: float) -> float:
        """Advance ``h`` s: drifts, stem, flow, dead time, transmitter lag.

        Returns the flow delivered to the tank over this sub-step (L/min), held constant over it.
        """
        if self._pump_rate != 0.0 or self._head_rate != 0.0:
            self._drift(h)
        self.valve.advance(h)
        q = self.source_flow_lpm
        t_end = self._t + h
        if self._delay > 0.0:
            buf = self._buf
            buf.append((t_end, q))
            tq = self._t + 0.5 * h - self._delay
            while len(buf) > 1 and buf[0][0] <= tq:
                buf.popleft()
            q = buf[0][1]
        self._t = t_end
        self.delivered_lpm = q
        if h != self._ft_h:
            self._ft_h = h
            self._ft_dec = math.exp(-h / self._ft_tau)
        self.ft_lagged_lpm = q + (self.ft_lagged_lpm - q) * self._ft_dec
        return q

    def step(self, dt: float, max_substep_s: float) -> float:
        """Advance ``dt`` s in equal sub-steps ≤ ``max_substep_s`` (standalone use, e.g. loop tests)."""
        n = max(1, math.ceil(dt / max_substep_s - 1e-9))
        h = dt / n
        for _ in range(n):
            self.advance(h)
        return self.delivered_lpm

    def healthy_reading(self, z: float, dt: float) -> float:
        """The transmitter's reading ``dt`` s after the last one, for a standard-normal draw ``z``; before faults
        and saturation.

        White: lag + σ·z. Damped: the noise has passed the transmitter's own damping, an Ornstein–Uhlenbeck
        process of stationary sd σ and correlation time τ_FT, updated exactly, n ← a·n + σ·√(1 − a²)·z with
        a = exp(−dt/τ_FT), so any step length gives the same statistics. It starts at 0 (the settled,
        noise-free reading) and reaches its stationary sd within a few τ_FT.
        """
        if not self._noise_damped:
            return self.ft_lagged_lpm + self.ft_noise_sd * z
        if dt != self._noise_h:
            self._noise_h = dt
            self._noise_a = math.exp(-dt / self._ft_tau)
            self._noise_b = self.ft_noise_sd * math.sqrt(1.0 - self._noise_a * self._noise_a)
        self._noise_n = self._noise_a * self._noise_n + self._noise_b * z
        return self.ft_lagged_lpm + self._noise_n
