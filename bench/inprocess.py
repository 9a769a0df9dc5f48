"""One lockstep scan of the production controller against the production plant model, in one process.

The studies (control_study, ph7_study) run the same blocks as ``phplc run`` against ``plant-emulator serve
--lockstep``, minus Modbus, which changes nothing in the physics and makes a sweep ~30× faster.
"""

from __future__ import annotations

from phplc.control.signals import ControllerInputs
from phplc.engine.controller import Controller, ControllerOutputs
from plant_emulator.plants.plant import Plant


def scan(ctl: Controller, plant: Plant, t: float, dt: float) -> ControllerOutputs:
    """Read the plant's instruments, run the controller, write its valve commands, step the plant by ``dt``."""
    s = plant.snapshot()
    out = ctl.step(
        ControllerInputs(
            t=t,
            dt=dt,
            ph=s.ph,
            acid_flow=s.acid_flow_lpm,
            base_flow=s.base_flow_lpm,
            acid_conductivity=s.acid_conductivity_mscm,
            base_conductivity=s.base_conductivity_mscm,
            acid_valve_position=s.acid_valve_position_pct,
            base_valve_position=s.base_valve_position_pct,
        )
    )
    plant.command_valve("acid", out.acid_valve)
    plant.command_valve("base", out.base_valve)
    plant.step(dt)
    return out
