"""The Henson–Seborg pH benchmark (Hall & Seborg 1989; Henson & Seborg 1994) as a steppable plant.

Acid HNO3 (q1), buffer NaHCO3 (q2) and base NaOH (q3) streams feed a stirred tank that drains through a valve.
The state is the level h and the effluent's reaction invariants (Wa, Wb), mixed like any conserved species:

    A·dh/dt = q1 + q2 + q3 − Cv·(h + z)^n,     A·h·dWi/dt = Σj qj·(Wij − Wi),

and the pH solves the carbonate charge balance (``acidbase.AcidBase`` with pK1, pK2; its ``wa`` is Henson &
Seborg's Wa exactly, its carbonate total their Wb). Units are the benchmark's: ml/s, cm, cm², mol/L, s.

q3 is the manipulated input, taken as delivered (no valve or pump dynamics, as in the benchmark); q1 and q2
are disturbance inputs. RK4 on sub-steps of at most ``max_substep_s`` integrates the three states with the
flows held; the nominal state is computed from the nominal flows (``steady_state``), so it is an exact
equilibrium of the discrete model (every derivative is zero up to rounding).

Instruments (all "assumed", the benchmark has none): a pH electrode (first-order lag + reading noise), three
flow transmitters whose process noise enters before their damping (the stated sd is the reading's, after it),
and a level transmitter (reading noise). One ``numpy.random.Generator(PCG64(seed))``, ``standard_normal(5)``
drawn once per ``step`` in the order pH, acid, buffer, base flow, level: one seed reproduces a run bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from ..chemistry.acidbase import AcidBase, WeakAcid
from .faults import FlowEvent, Scenario

__all__ = [
    "HensonSeborgParams",
    "HensonSeborgPlant",
    "SteadyState",
    "steady_state",
]

Stream = Literal["acid", "buffer", "base"]
STREAMS: Final[tuple[Stream, ...]] = ("acid", "buffer", "base")

_H_EMPTY_CM: Final = 0.5
"""Below this level the outlet no longer runs full: its flow tapers linearly to 0 at h = 0 (assumed: keeps the
model defined when the inflow cannot hold the outlet's head, which the benchmark's equation cannot)."""
_H_MIX_MIN_CM: Final = 0.05
"""Smallest level in the mixing equation's denominator: keeps an (almost) empty tank's mixing finite."""
_MAX_FLOW_ML_S: Final = 100.0


# -- parameters ------------------------------------------------------------------------------------------------
class _Params(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


_HS94 = "Henson & Seborg 1994 (IEEE TCST 2(3)), nominal conditions"


class StreamParams(_Params):
    """One inlet stream: its reaction invariants and nominal flow."""

    wa_mol_l: float = Field(ge=-1.0, le=1.0, description="strong-acid invariant Wa of the stream, mol/L")
    wb_mol_l: float = Field(ge=0.0, le=1.0, description="carbonate invariant Wb of the stream, mol/L")
    nominal_flow_ml_s: float = Field(ge=0.0, le=_MAX_FLOW_ML_S, description="nominal flow, ml/s")


class AcidStreamParams(StreamParams):
    wa_mol_l: float = Field(3.0e-3, ge=-1.0, le=1.0, description=f"{_HS94}: Wa1, HNO3 3 mM")
    wb_mol_l: float = Field(0.0, ge=0.0, le=1.0, description=f"{_HS94}: Wb1, no carbonate in the acid")
    nominal_flow_ml_s: float = Field(16.6, ge=0.0, le=_MAX_FLOW_ML_S, description=f"{_HS94}: nominal q1")


class BufferStreamParams(StreamParams):
    wa_mol_l: float = Field(-3.0e-2, ge=-1.0, le=1.0, description=f"{_HS94}: Wa2, NaHCO3 30 mM (its Na⁺)")
    wb_mol_l: float = Field(3.0e-2, ge=0.0, le=1.0, description=f"{_HS94}: Wb2, NaHCO3 30 mM")
    nominal_flow_ml_s: float = Field(0.55, ge=0.0, le=_MAX_FLOW_ML_S, description=f"{_HS94}: nominal q2")


class BaseStreamParams(StreamParams):
    wa_mol_l: float = Field(-3.05e-3, ge=-1.0, le=1.0, description=f"{_HS94}: Wa3, NaOH 3 mM with 0.05 mM NaHCO3")
    wb_mol_l: float = Field(5.0e-5, ge=0.0, le=1.0, description=f"{_HS94}: Wb3, the trace of NaHCO3")
    nominal_flow_ml_s: float = Field(
        15.55,
        ge=0.0,
        le=_MAX_FLOW_ML_S,
        description=f"{_HS94}: nominal q3, printed 15.6; 15.55 is the value within that rounding that best "
        "reproduces their printed steady state (Wa4 −4.32e-4, Wb4 5.28e-4, pH 7.0): 15.6 itself gives pH 7.026",
    )


class HsChemistryParams(_Params):
    pk1: float = Field(6.35, ge=0.0, le=14.0, description=f"{_HS94}: pK1 of H2CO3")
    pk2: float = Field(10.25, ge=0.0, le=14.0, description=f"{_HS94}: pK2 of H2CO3")
    kw: float = Field(1.0e-14, ge=1e-20, le=1e-8, description=f"{_HS94}: pKw 14 (25 °C)")


class HsTankParams(_Params):
    area_cm2: float = Field(207.0, gt=0.0, le=1e6, description=f"{_HS94}: tank cross-section A")
    valve_cv: float = Field(4.59, gt=0.0, le=1e4, description=f"{_HS94}: outlet valve coefficient Cv")
    valve_exponent: float = Field(0.607, gt=0.0, le=2.0, description=f"{_HS94}: outlet valve exponent n")
    outlet_offset_cm: float = Field(
        11.5, ge=0.0, le=1e3, description=f"{_HS94}: height z of the tank bottom above the outlet"
    )


class HsSimulationParams(_Params):
    max_substep_s: float = Field(
        0.05,
        gt=0.0,
        le=1.0,
        description="assumed: RK4 sub-step; the fastest mode, the mixing rate q/(A·h) ≈ 0.011 /s at nominal, is "
        "resolved to ~1e-12 per step, and 0.05 s stays RK4-stable down to h ≈ 0.1 cm at the largest flows",
    )


class HsPhSensorParams(_Params):
    tau_s: float = Field(
        5.0,
        ge=0.0,
        le=1000.0,
        description="assumed: glass electrode in a stirred tank, t90 ≈ 12 s (as the pilot's AT220); the "
        "benchmark itself has no sensor dynamics (0: none)",
    )
    noise_sd_ph: float = Field(0.01, ge=0.0, le=2.0, description="assumed: typical pH reading noise")


class HsFlowTransmitterParams(_Params):
    tau_s: float = Field(
        1.0, ge=0.0, le=1000.0, description="assumed: light transmitter damping of a peristaltic pump's flow"
    )
    noise_sd_ml_s: float = Field(
        0.05,
        ge=0.0,
        le=10.0,
        description="assumed: reading noise after the damping, ≈ 0.3 % of nominal q1; the process noise enters "
        "before the damping and is sized per step so the reading's sd is this",
    )


class HsLevelTransmitterParams(_Params):
    noise_sd_cm: float = Field(
        0.02, ge=0.0, le=10.0, description="assumed: dp-cell reading noise, 0.1 % of a 0–20 cm span; no damping"
    )


class HensonSeborgParams(_Params):
    """The benchmark's parameters; ``config/plants/henson-seborg.toml`` holds the same values and notes."""

    simulation: HsSimulationParams = HsSimulationParams()
    chemistry: HsChemistryParams = HsChemistryParams()
    tank: HsTankParams = HsTankParams()
    acid: AcidStreamParams = AcidStreamParams()
    buffer: BufferStreamParams = BufferStreamParams()
    base: BaseStreamParams = BaseStreamParams()
    ph_sensor: HsPhSensorParams = HsPhSensorParams()
    flow_transmitter: HsFlowTransmitterParams = HsFlowTransmitterParams()
    level_transmitter: HsLevelTransmitterParams = HsLevelTransmitterParams()

    @classmethod
    def default(cls) -> HensonSeborgParams:
        return cls()

    def acidbase(self) -> AcidBase:
        c = self.chemistry
        return AcidBase((WeakAcid.from_pka("carbonate", (c.pk1, c.pk2)),), kw=c.kw)

    def stream(self, name: Stream) -> StreamParams:
        return self.acid if name == "acid" else self.buffer if name == "buffer" else self.base

    def nominal_flows(self) -> tuple[float, float, float]:
        return (self.acid.nominal_flow_ml_s, self.buffer.nominal_flow_ml_s, self.base.nominal_flow_ml_s)


# -- the model -------------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class SteadyState:
    level_cm: float
    wa: float
    wb: float
    ph: float


def outflow_ml_s(tank: HsTankParams, h: float) -> float:
    """Cv·(h + z)^n, tapered to 0 as the tank empties (``_H_EMPTY_CM``)."""
    if h <= 0.0:
        return 0.0
    q = tank.valve_cv * math.pow(h + tank.outlet_offset_cm, tank.valve_exponent)
    return q if h >= _H_EMPTY_CM else q * h / _H_EMPTY_CM


def steady_state(params: HensonSeborgParams, flows: tuple[float, float, float] | None = None) -> SteadyState:
    """The equilibrium for constant flows: h from the outlet equation, (Wa, Wb) the flow-weighted feed."""
    q = flows or params.nominal_flows()
    total = sum(q)
    if total <= 0.0:
        raise ValueError("no inflow: the tank has no steady state with liquid in it")
    t = params.tank
    h = math.pow(total / t.valve_cv, 1.0 / t.valve_exponent) - t.outlet_offset_cm
    if h < _H_EMPTY_CM:
        raise ValueError(f"total inflow {total} ml/s cannot keep the outlet full (level {h:.3f} cm)")
    streams = [params.stream(s) for s in STREAMS]
    wa = sum(qi * s.wa_mol_l for qi, s in zip(q, streams, strict=True)) / total
    wb = sum(qi * s.wb_mol_l for qi, s in zip(q, streams, strict=True)) / total
    return SteadyState(h, wa, wb, params.acidbase().ph((wa, wb)))


class HensonSeborgPlant:
    """The benchmark tank with its instruments; hosted by ``server.EmulatorDevice`` through ``HostedPlant``.

    Starts at the nominal steady state with nominal flows; ``step(dt)`` holds the flows over the step.
    """

    #: Holding registers this plant owns (the rest of the map is the device's).
    HOLDING = ("acid_flow_cmd", "buffer_flow_cmd", "base_flow_cmd")

    def __init__(self, params: HensonSeborgParams, *, seed: int, scenario: Scenario | None = None) -> None:
        self.params = params
        self._rng = np.random.Generator(np.random.PCG64(seed))
        self._chem = params.acidbase()
        self._streams = tuple((s.wa_mol_l, s.wb_mol_l) for s in (params.stream(n) for n in STREAMS))
        self._flows = list(params.nominal_flows())
        ss = steady_state(params)
        self.nominal = ss
        self._h, self._wa, self._wb = ss.level_cm, ss.wa, ss.wb
        self._ph = ss.ph
        self._t = 0.0
        self._electrode = ss.ph
        self._flow_lag = list(self._flows)
        self._readings = {"ph": ss.ph, "level": ss.level_cm}
        self._flow_readings = list(self._flows)
        self._events: tuple[FlowEvent, ...] = ()
        self._next_event = 0
        if scenario is not None:
            self.start_scenario(scenario)

    # -- state -----------------------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return self._t

    @property
    def true_ph(self) -> float:
        return self._ph

    @property
    def level_cm(self) -> float:
        return self._h

    @property
    def invariants(self) -> tuple[float, float]:
        """The effluent's (Wa, Wb), mol/L."""
        return (self._wa, self._wb)

    def flow(self, stream: Stream) -> float:
        """The stream's true flow now, ml/s."""
        return self._flows[STREAMS.index(stream)]

    @property
    def scenario_pending(self) -> int:
        return len(self._events) - self._next_event

    # -- inputs ----------------------------------------------------------------------------------------------
    def set_flow(self, stream: Stream, ml_s: float) -> None:
        """Set a stream's flow (0–100 ml/s); ValueError if not finite or out of range (nothing changes then)."""
        if stream not in STREAMS:
            raise ValueError(f"stream must be one of {', '.join(STREAMS)}, got {stream!r}")
        if not (0.0 <= ml_s <= _MAX_FLOW_ML_S):
            raise ValueError(f"{stream} flow must be within 0–{_MAX_FLOW_ML_S:g} ml/s, got {ml_s!r}")
        self._flows[STREAMS.index(stream)] = float(ml_s)

    def check_scenario(self, scenario: Scenario) -> None:
        """ValueError unless every event is one this plant has (flow events)."""
        for ev in scenario.events:
            if not isinstance(ev, FlowEvent):
                raise ValueError(
                    f"scenario {scenario.name!r}: event {ev.action!r} at {ev.at_s} s is not a henson-seborg event "
                    "(only 'flow')"
                )

    def start_scenario(self, scenario: Scenario) -> None:
        """Run ``scenario`` from now on (replacing any running one); event times are plant times."""
        self.check_scenario(scenario)
        self._events = tuple(ev for ev in scenario.events if isinstance(ev, FlowEvent))
        self._next_event = 0

    # -- time ------------------------------------------------------------------------------------------------
    def _derivatives(self, h: float, wa: float, wb: float) -> tuple[float, float, float]:
        t = self.params.tank
        q1, q2, q3 = self._flows
        (a1, b1), (a2, b2), (a3, b3) = self._streams
        dh = (q1 + q2 + q3 - outflow_ml_s(t, h)) / t.area_cm2
        hold = t.area_cm2 * max(h, _H_MIX_MIN_CM)
        dwa = (q1 * (a1 - wa) + q2 * (a2 - wa) + q3 * (a3 - wa)) / hold
        dwb = (q1 * (b1 - wb) + q2 * (b2 - wb) + q3 * (b3 - wb)) / hold
        return dh, dwa, dwb

    def _rk4(self, s: float) -> None:
        h, wa, wb = self._h, self._wa, self._wb
        f = self._derivatives
        k1 = f(h, wa, wb)
        k2 = f(h + 0.5 * s * k1[0], wa + 0.5 * s * k1[1], wb + 0.5 * s * k1[2])
        k3 = f(h + 0.5 * s * k2[0], wa + 0.5 * s * k2[1], wb + 0.5 * s * k2[2])
        k4 = f(h + s * k3[0], wa + s * k3[1], wb + s * k3[2])
        c = s / 6.0
        self._h = max(0.0, h + c * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]))
        self._wa = wa + c * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
        self._wb = max(0.0, wb + c * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]))

    def step(self, dt: float) -> None:
        """Advance plant time by ``dt`` s (> 0, finite)."""
        if not (0.0 < dt < math.inf):
            raise ValueError(f"step dt must be finite and > 0 s, got {dt!r}")
        n = max(1, math.ceil(dt / self.params.simulation.max_substep_s - 1e-9))
        s = dt / n
        t0 = self._t
        for i in range(n):
            t = t0 + i * s
            while self._next_event < len(self._events) and self._events[self._next_event].at_s < t + s:
                ev = self._events[self._next_event]
                self._next_event += 1
                self.set_flow(ev.stream, ev.ml_s)
            self._rk4(s)
        self._t = t0 + dt
        self._ph = self._chem.ph((self._wa, self._wb), self._ph)
        self._read_instruments(dt)

    def _read_instruments(self, dt: float) -> None:
        z = self._rng.standard_normal(5).tolist()
        ps = self.params.ph_sensor
        # The electrode lag sees the pH at the step's end held over the step (steps ≪ its 5 s).
        e = math.exp(-dt / ps.tau_s) if ps.tau_s > 0.0 else 0.0
        self._electrode = self._ph + (self._electrode - self._ph) * e
        self._readings["ph"] = self._electrode + ps.noise_sd_ph * z[0]
        ft = self.params.flow_transmitter
        d = math.exp(-dt / ft.tau_s) if ft.tau_s > 0.0 else 0.0
        # White noise w into a lag y ← d·y + (1−d)·(q + w) leaves y with sd σw·√((1−d)/(1+d)): size σw for σy.
        sd_in = ft.noise_sd_ml_s * math.sqrt((1.0 + d) / (1.0 - d))
        for k, q in enumerate(self._flows):
            self._flow_lag[k] = d * self._flow_lag[k] + (1.0 - d) * (q + sd_in * z[1 + k])
        self._flow_readings = list(self._flow_lag)
        self._readings["level"] = self._h + self.params.level_transmitter.noise_sd_cm * z[4]

    # -- the device's view -----------------------------------------------------------------------------------
    def holding_values(self) -> dict[str, float]:
        """The plant-owned holding registers as they read now (the flows in effect)."""
        q1, q2, q3 = self._flows
        return {"acid_flow_cmd": q1, "buffer_flow_cmd": q2, "base_flow_cmd": q3}

    def apply_holding(self, new: Mapping[str, float]) -> None:
        """Validated holding writes by register name; names this plant does not own are ignored."""
        for stream in STREAMS:
            name = f"{stream}_flow_cmd"
            if name in new:
                self.set_flow(stream, new[name])

    def input_values(self) -> dict[str, float]:
        """The plant-owned input registers by name."""
        a, b, c = self._flow_readings
        return {
            "ph": self._readings["ph"],
            "acid_flow": a,
            "buffer_flow": b,
            "base_flow": c,
            "level": self._readings["level"],
            "true_ph": self._ph,
            "true_level": self._h,
        }
