"""phplc's configuration: one TOML file, validated by pydantic, with errors that name the key path.

The file is data: devices, tags (where each value lives and how it is encoded and scaled), the bindings of tags to
the strategy's roles, the control blocks' parameters (fuzzy sets and rules of the paper's Tables 3–5 as data, the
PID tunings of Table 2), scan timing, safety, setpoint and recording. ``load_config`` returns a frozen model; the
effective config is recorded in every MCAP log so a log describes itself and can be re-run bit for bit.

The format is written in two modules, by section: this one holds the controller's sections (plant, devices, tags,
bindings, scan, setpoint, safety, record, logging, operator, metrics) and ``Config``, the one model tree of every
section with the checks across them; phplc/strategy_config.py holds the strategy's (strategy, fuzzy, flow_loops,
valves). Each section builds its block's parameter object.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, StrictBool, ValidationError, field_validator, model_validator

from .control.adapt import AdaptParams
from .control.oscillation import OscillationParams
from .control.outer import StrategyParams
from .control.safety import SafetyParams
from .control.setpoint import SetpointParams
from .control.setpoint import SetpointStep as SetpointStepParams
from .control.setpoint import SquareWave as SquareWaveParams
from .control.signals import INPUT_ROLES, OUTPUT_ROLES, REQUIRED_ROLES
from .errors import ConfigError as ConfigError
from .errors import read_toml
from .strategy_config import (
    FlowLoopsConfig,
    FuzzyConfig,
    Model,
    StrategyConfig,
    ValvesConfig,
)

DType = Literal["int16", "uint16", "int32", "uint32", "float32"]
WordOrder = Literal["big", "little"]
TableName = Literal["input", "holding"]
ClockKind = Literal["realtime", "lockstep"]


class PlantInfo(Model):
    name: str = Field("pilot", min_length=1, description="plant name: log file prefix and log context")


class Device(Model):
    name: str = Field(min_length=1)
    host: str = "127.0.0.1"
    port: int = Field(502, ge=1, le=65535)
    unit_id: int = Field(1, ge=0, le=255)
    timeout_s: float = Field(0.25, gt=0, le=10, description="per-request timeout; no retries inside a scan")
    reconnect_min_s: float = Field(0.5, gt=0, description="first reconnect back-off")
    reconnect_max_s: float = Field(10.0, gt=0, description="longest reconnect back-off")
    max_gap: int = Field(0, ge=0, le=16, description="unmapped registers a coalesced read may bridge")
    read_write_multiple: StrictBool = Field(
        False,
        description="the device answers FC 23 (read/write multiple registers): in lockstep, one transaction per scan "
        "writes the outputs and the step and reads back the inputs after the step (off: a real PLC may lack FC 23)",
    )
    input_mirror: int | None = Field(
        None,
        ge=0,
        le=65535,
        description="holding address at which the device mirrors its input register 0 (FC 23 reads holding "
        "registers only); unset: input-table tags are never read by FC 23",
    )


class Tag(Model):
    """One process value: where it lives, how it is encoded and how raw becomes engineering units."""

    name: str = Field(min_length=1)
    device: str
    table: TableName
    address: int = Field(ge=0, le=65535)
    type: DType = "float32"
    word_order: WordOrder = "big"
    scale: float = Field(
        1.0,
        description="engineering = raw × scale + offset (float32 too, when not 1 and 0: e.g. a valve output in % "
        "onto a flow command in ml/s)",
    )
    offset: float = 0.0
    units: str = ""
    valid_min: float | None = Field(None, description="below this the value has bad quality (out of range)")
    valid_max: float | None = None
    stale_scans: int = Field(0, ge=0, description="bad (stale) after this many scans of a bit-identical value; 0 off")

    @property
    def count(self) -> int:
        return 2 if self.type in ("int32", "uint32", "float32") else 1

    @field_validator("scale")
    @classmethod
    def _scale_nonzero(cls, v: float) -> float:
        if v == 0 or not math.isfinite(v):
            raise ValueError("scale must be finite and non-zero")
        return v

    @model_validator(mode="after")
    def _range(self) -> Tag:
        if self.valid_min is not None and self.valid_max is not None and self.valid_min >= self.valid_max:
            raise ValueError(f"valid_min {self.valid_min} must be below valid_max {self.valid_max}")
        if self.address + self.count > 65536:
            raise ValueError(f"a {self.type} at address {self.address} runs past the last register 65535")
        return self


class Bindings(Model):
    """Which tag plays which role in the strategy."""

    ph: str
    acid_flow: str
    base_flow: str
    acid_valve: str | None = Field(None, description="unbound: the acid output is computed but not written")
    base_valve: str
    acid_conductivity: str | None = None
    base_conductivity: str | None = None
    acid_valve_position: str | None = None
    base_valve_position: str | None = None

    def inputs(self) -> dict[str, str]:
        """The bound input roles and their tags, in ``INPUT_ROLES`` order (what the engine reads and records)."""
        return {r: tag for r in INPUT_ROLES if (tag := getattr(self, r)) is not None}

    def output_values(self, acid: float, base: float) -> dict[str, float]:
        """The valve outputs keyed by their bound tags (an unbound output is left out, so never written)."""
        out = {self.base_valve: base}
        if self.acid_valve is not None:
            out[self.acid_valve] = acid
        return out


# The file format spells the roles out (typed, documented keys); they must be exactly the controller's.
if set(Bindings.model_fields) != {*INPUT_ROLES, *OUTPUT_ROLES} or not all(
    Bindings.model_fields[r].is_required() for r in REQUIRED_ROLES
):  # pragma: no cover - a programming error, caught at import
    raise TypeError("phplc.config.Bindings is out of step with phplc.control.signals' role table")


class LockstepSettings(Model):
    """Lockstep: the scan advances the emulator through its step register (one period per scan)."""

    device: str = Field(description="the emulator device")
    step_tag: str = "step"
    step_dt_tag: str = "step_dt"
    set_step_dt: bool = Field(True, description="write our period into the emulator at start, then verify it")


class ScanSettings(Model):
    period_s: float = Field(0.1, ge=0.001, le=60, description="scan period")
    clock: ClockKind = "realtime"
    stats_interval_s: float = Field(10.0, gt=0, description="how often scan statistics are logged")
    lockstep: LockstepSettings | None = None

    @model_validator(mode="after")
    def _lockstep_needs_settings(self) -> ScanSettings:
        if self.clock == "lockstep" and self.lockstep is None:
            raise ValueError("clock = 'lockstep' needs a [scan.lockstep] section naming the emulator device")
        return self


class SetpointStep(Model):
    at_s: float = Field(ge=0)
    ph: float


class SquareWave(Model):
    low: float
    high: float
    period_s: float = Field(gt=0)
    start_s: float = Field(0.0, ge=0)


class SetpointConfig(Model):
    value: float = 7.0
    min: float = Field(2.0, ge=0, le=14)
    max: float = Field(12.0, ge=0, le=14)
    rate_limit_per_s: float | None = Field(None, gt=0, description="pH units per second; None: steps")
    schedule: list[SetpointStep] = Field(default_factory=list, description="(time, pH) steps from start")
    square: SquareWave | None = None

    def to_params(self) -> SetpointParams:
        square = None if self.square is None else SquareWaveParams(**self.square.model_dump())
        return SetpointParams(
            value=self.value,
            min=self.min,
            max=self.max,
            rate_limit_per_s=self.rate_limit_per_s,
            schedule=tuple(SetpointStepParams(s.at_s, s.ph) for s in self.schedule),
            square=square,
        )

    @model_validator(mode="after")
    def _limits(self) -> SetpointConfig:
        if self.min >= self.max:
            raise ValueError(f"min {self.min} must be below max {self.max}")
        if not math.isfinite(self.value):  # a NaN setpoint would reach the fuzzy block and stop the scan
            raise ValueError(f"value must be finite, got {self.value}")
        return self


class SafetyConfig(Model):
    comm_loss_scans: int = Field(5, ge=1, description="consecutive bad scans before FAILSAFE")
    recover_scans: int = Field(10, ge=1, description="consecutive good scans before returning to AUTO")
    safe_acid_valve: float = Field(0.0, ge=0, le=100, description="% valve in FAILSAFE")
    safe_base_valve: float = Field(0.0, ge=0, le=100)
    ph_high_alarm: float = Field(9.0, ge=0, le=14)
    ph_low_alarm: float = Field(5.0, ge=0, le=14)
    alarm_deadband: float = Field(0.2, ge=0, le=2)
    valve_discrepancy_pct: float = Field(10.0, gt=0, description="command vs position feedback alarm threshold")
    valve_discrepancy_s: float = Field(
        120.0, gt=0, description="... sustained this long (longer than a full stroke of the slowest valve)"
    )

    def to_params(self) -> SafetyParams:
        return SafetyParams(**self.model_dump())

    @model_validator(mode="after")
    def _alarms(self) -> SafetyConfig:
        if self.ph_low_alarm >= self.ph_high_alarm:
            raise ValueError(f"ph_low_alarm {self.ph_low_alarm} must be below ph_high_alarm {self.ph_high_alarm}")
        return self


class RecordConfig(Model):
    directory: str = "logs"
    enabled: bool = True
    required: bool = Field(
        False,
        description="refuse to start when the first log file cannot be written (full or read-only disk); false: "
        "start without a log, alarmed. A failure during a run never stops control: it raises recording_failed",
    )
    flush_interval_s: float = Field(1.0, gt=0, le=60)
    state_directory: str | None = Field(
        None,
        description="where the controller keeps what it learns across restarts (the curve adaptation's "
        "<plant>.adapt.json); unset: the log directory",
    )
    rotate_mb: float = Field(256.0, gt=0)
    rotate_hours: float = Field(1.0, gt=0)


class LoggingConfig(Model):
    level: Literal["debug", "info", "warning", "error"] = "info"


class OperatorConfig(Model):
    """The operator interface: a Modbus TCP server for an HMI (status; setpoint, mode, manual valves). Off by default.

    It binds loopback unless told otherwise: anyone who can reach it can move the valves in MANUAL.
    """

    enabled: bool = False
    host: str = Field("127.0.0.1", description="bind address (loopback unless an HMI on another host needs it)")
    port: int = Field(5021, ge=0, le=65535, description="TCP port (0: any free port)")
    unit_id: int = Field(1, ge=0, le=255, description="Modbus unit id answered (0: any)")


class MetricsConfig(Model):
    """Prometheus metrics over HTTP (``/metrics``). Off by default."""

    enabled: bool = False
    host: str = Field("127.0.0.1", description="bind address")
    port: int = Field(9712, ge=0, le=65535, description="TCP port (0: any free port)")


OpcUaPolicy = Literal["Basic256Sha256", "Aes128Sha256RsaOaep", "Aes256Sha256RsaPss", "None"]


class OpcUaConfig(Model):
    """``[opcua]``: the OPC UA server (phplc/ops/opcua.py; docs/opcua.md). Off by default; needs ``phplc[opcua]``.

    Secure by default: signed and encrypted endpoints only, no anonymous login, users from a file of salted
    password hashes or certificate fingerprints (never in this file), client certificates checked against a trust
    directory."""

    enabled: bool = False
    host: str = Field("127.0.0.1", description="bind address (loopback unless a SCADA on another host needs it)")
    port: int = Field(4840, ge=0, le=65535, description="TCP port (0: any free port)")
    security_policies: list[OpcUaPolicy] = Field(
        ["Basic256Sha256", "Aes128Sha256RsaOaep", "Aes256Sha256RsaPss"],
        min_length=1,
        description="endpoints offered, each Sign & Encrypt; 'None' adds an unsecured endpoint (trusted networks)",
    )
    allow_anonymous: bool = Field(False, description="anonymous sessions, read-only")
    state_dir: str | None = Field(
        None, description="the server certificate, trusted/, crl/, rejected/ (None: <record.state_directory>/opcua)"
    )
    users_file: str | None = Field(None, description="users (`phplc opcua-user add`); None: <state_dir>/users.json")
    trust_dir: str | None = Field(None, description="trusted client certificates (DER/PEM); None: <state_dir>/trusted")
    application_uri: str | None = Field(None, description="None: urn:phplc:<plant name>")


class LiveConfig(Model):
    """``[live]``: the live view, a Foxglove WebSocket server (phplc/ops/live.py; the extra ``phplc[live]``). Off.

    The protocol authenticates no one: with ``writable`` anyone who reaches the port can change the setpoint and
    the mode, so bind loopback and reach it over an SSH tunnel, or use a trusted network only. A config with it
    on stays valid where the SDK is missing (a log recorded with it replays anywhere); ``phplc run`` refuses to
    start then, naming ``pip install phplc[live]``.
    """

    enabled: bool = False
    host: str = Field("127.0.0.1", description="bind address (loopback unless on a trusted network)")
    port: int = Field(8765, ge=0, le=65535, description="TCP port (0: any free port)")
    writable: bool = Field(False, description="accept setpoint and mode changes as Foxglove parameters")
    queue_size: int = Field(4096, ge=16, le=1_000_000, description="messages waiting for the publisher; more: dropped")


class OscillationConfig(Model):
    """``[oscillation]``: Hägglund's limit-cycle detector on the pH error and the gain back-off it drives
    (phplc/control/oscillation.py; docs/strategy.md, "Limit cycles"). Off by default."""

    enabled: bool = False
    amplitude: float = Field(
        0.1, gt=0, le=2, description="a, pH: the largest acceptable cycle amplitude; IAE_lim = 2·a/ω_u"
    )
    filter_s: float | None = Field(
        None, ge=0, description="s: first-order filter on the error against noise crossings (None: period_s / 20)"
    )
    period_s: float = Field(35.0, gt=0, le=3600, description="T_u: the loop's expected (ultimate) period, ω_u = 2π/T_u")
    estimate_period: bool = Field(
        False, description="follow the period of the detected half periods, bounded to ½–2× period_s"
    )
    n_lim: float = Field(10.0, gt=0, description="more detections than this within the supervision time: declared")
    supervision_periods: float = Field(
        50.0, gt=0, description="T_sup = this × period_s: the forgetting time constant of the detection count"
    )
    holdoff_s: float | None = Field(
        None, ge=0, description="no detection for this long after a setpoint change (None: 3 × period_s)"
    )
    backoff: float = Field(0.7, gt=0, lt=1, description="the pH loop's gain factor × this on each declaration")
    min_gain: float = Field(0.25, gt=0, le=1, description="the gain factor's lower bound")
    quiet_s: float | None = Field(
        None,
        gt=0,
        description="s without a detection before the alarm clears and the gain recovers (None: 10 × period_s)",
    )
    recovery_s: float | None = Field(
        None, gt=0, description="s for the gain to ramp from min_gain back to 1 (None: 5 supervision times)"
    )

    def to_params(self) -> OscillationParams:
        t_sup = self.supervision_periods * self.period_s
        return OscillationParams(
            amplitude=self.amplitude,
            filter_s=self.period_s / 20.0 if self.filter_s is None else self.filter_s,
            period_s=self.period_s,
            estimate_period=self.estimate_period,
            n_lim=self.n_lim,
            supervision_s=t_sup,
            holdoff_s=3.0 * self.period_s if self.holdoff_s is None else self.holdoff_s,
            backoff=self.backoff,
            min_gain=self.min_gain,
            quiet_s=10.0 * self.period_s if self.quiet_s is None else self.quiet_s,
            recovery_s=5.0 * t_sup if self.recovery_s is None else self.recovery_s,
        )


class Config(Model):
    plant: PlantInfo = PlantInfo()
    devices: Annotated[list[Device], Field(min_length=1)]
    tags: Annotated[list[Tag], Field(min_length=1)]
    bindings: Bindings
    scan: ScanSettings = ScanSettings()
    strategy: StrategyConfig = StrategyConfig()
    fuzzy: FuzzyConfig = FuzzyConfig()
    flow_loops: FlowLoopsConfig = FlowLoopsConfig()
    valves: ValvesConfig = ValvesConfig()
    setpoint: SetpointConfig = SetpointConfig()
    safety: SafetyConfig = SafetyConfig()
    record: RecordConfig = RecordConfig()
    logging: LoggingConfig = LoggingConfig()
    operator: OperatorConfig = OperatorConfig()
    metrics: MetricsConfig = MetricsConfig()
    oscillation: OscillationConfig = OscillationConfig()
    opcua: OpcUaConfig = OpcUaConfig()
    live: LiveConfig = LiveConfig()

    @model_validator(mode="after")
    def _cross_checks(self) -> Config:
        problems: list[str] = []
        op, me = self.operator, self.metrics
        if op.enabled and me.enabled and op.port == me.port != 0 and op.host == me.host:
            problems.append(f"metrics.port: {me.port} is also the operator interface's port")
        ua = self.opcua
        for other, name in ((op, "operator interface"), (me, "metrics endpoint")):
            if ua.enabled and other.enabled and ua.port == other.port != 0 and ua.host == other.host:
                problems.append(f"opcua.port: {ua.port} is also the {name}'s port")
        devices = [d.name for d in self.devices]
        if len(set(devices)) != len(devices):
            problems.append("devices: duplicate device names")
        names = [t.name for t in self.tags]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            problems.append(f"tags: duplicate tag names {dup}")
        for i, tag in enumerate(self.tags):
            if tag.device not in devices:
                problems.append(f"tags.{i}.device: unknown device {tag.device!r} (known: {devices})")
        problems += _overlaps(self.tags)
        by_name = {t.name: t for t in self.tags}
        for role in (*INPUT_ROLES, *OUTPUT_ROLES):
            tag_name = getattr(self.bindings, role)
            if tag_name is None:
                continue
            if tag_name not in by_name:
                problems.append(f"bindings.{role}: unknown tag {tag_name!r}")
            elif role in OUTPUT_ROLES and by_name[tag_name].table != "holding":
                problems.append(f"bindings.{role}: tag {tag_name!r} is in the input table; outputs need holding")
        if self.strategy.feedforward.enabled and (
            self.bindings.acid_conductivity is None or self.bindings.base_conductivity is None
        ):
            problems.append("strategy.feedforward.enabled: needs bindings.acid_conductivity and base_conductivity")
        ls = self.scan.lockstep
        if ls is not None:
            if ls.device not in devices:
                problems.append(f"scan.lockstep.device: unknown device {ls.device!r}")
            for key in ("step_tag", "step_dt_tag"):
                tname = getattr(ls, key)
                if tname not in by_name:
                    problems.append(f"scan.lockstep.{key}: unknown tag {tname!r}")
                elif by_name[tname].table != "holding" or by_name[tname].device != ls.device:
                    problems.append(f"scan.lockstep.{key}: {tname!r} must be a holding register on {ls.device!r}")
        sp = self.setpoint
        for i, step in enumerate(sp.schedule):
            if not sp.min <= step.ph <= sp.max:
                problems.append(f"setpoint.schedule.{i}.ph: {step.ph} outside setpoint limits {sp.min}–{sp.max}")
        if sp.square is not None:
            for key in ("low", "high"):
                v = getattr(sp.square, key)
                if not sp.min <= v <= sp.max:
                    problems.append(f"setpoint.square.{key}: {v} outside setpoint limits {sp.min}–{sp.max}")
        problems += self.strategy.characterizer.setpoint_problems(sp.min, sp.max)
        if problems:
            raise ValueError("; ".join(problems))
        return self

    def strategy_params(self) -> StrategyParams:
        """What ``control.strategy.Strategy`` is built from: the strategy section and the blocks it wires."""
        st = self.strategy
        return StrategyParams(
            kind=st.kind,
            hybrid=st.hybrid.to_params(),
            ph_pid=st.ph_pid.to_params(),
            feedforward=st.feedforward.to_params(),
            fuzzy=self.fuzzy.to_params(),
            flow_loops=self.flow_loops.to_params(),
            valves=self.valves.to_params(),
            model=st.model.to_params(),
            buffer=st.buffer_estimation.to_params(),
            curve=st.characterizer.to_params(),
            adapt=self._adapt_params(),
        )

    def _adapt_params(self) -> AdaptParams | None:
        """The adaptation's parameters (None: off); its window in the tank's residence time V/F."""
        st = self.strategy
        if not (st.characterizer.adapt.enabled and st.characterizer.points):
            return None
        residence_s = st.model.tank_volume * st.model.flow_time_unit_s / st.hybrid.total_flow
        return st.characterizer.adapt.to_params(residence_s)

    def tag(self, name: str) -> Tag:
        for t in self.tags:
            if t.name == name:
                return t
        raise KeyError(name)

    def device(self, name: str) -> Device:
        for d in self.devices:
            if d.name == name:
                return d
        raise KeyError(name)

    def canonical_json(self) -> str:
        """The effective config as canonical JSON: recorded in logs and hashed."""
        return json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))

    def sha256(self) -> str:
        return hashlib.sha256(self.canonical_json().encode()).hexdigest()


def _overlaps(tags: list[Tag]) -> list[str]:
    owner: dict[tuple[str, str, int], str] = {}
    problems = []
    for i, tag in enumerate(tags):
        for a in range(tag.address, tag.address + tag.count):
            key = (tag.device, tag.table, a)
            if key in owner:
                problems.append(
                    f"tags.{i}.address: {tag.name!r} overlaps {owner[key]!r} at {tag.device}/{tag.table}/{a}"
                )
                break
            owner[key] = tag.name
    return problems


def _format(exc: ValidationError) -> list[str]:
    out = []
    for err in exc.errors():
        path = ".".join(str(p) for p in err["loc"])
        msg = str(err["msg"]).removeprefix("Value error, ")
        if not path:  # model-level cross checks: one line per problem, each carrying its own path
            out += [m.strip() for m in msg.split("; ")]
        else:  # a section's problems, one a line; a line starting with "." names a key below the section
            out += [f"{path}{m}" if m.startswith(".") else f"{path}: {m}" for m in msg.split("\n")]
    return out


def merge_patch(into: dict[str, Any], patch: Mapping[str, Any]) -> dict[str, Any]:
    """Apply ``patch`` to config data in place: its tables merge into ``into``'s tables, its other values replace.

    How experiments, tests and studies derive a config from a shipped one; returns ``into``."""
    for k, v in patch.items():
        if isinstance(v, Mapping) and isinstance(into.get(k), dict):
            merge_patch(into[k], v)
        else:
            into[k] = v
    return into


def parse_config(data: dict[str, Any], source: str = "<config>", config_dir: Path | None = None) -> Config:
    """``config_dir``: where the config's relative file names (the titration curve) are (None: the working
    directory)."""
    try:
        return Config.model_validate(data, context={"config_dir": config_dir})
    except ValidationError as exc:
        raise ConfigError(source, _format(exc)) from exc


def load_config(path: Path | str) -> Config:
    path = Path(path)
    return parse_config(read_toml(path), str(path), path.parent)
