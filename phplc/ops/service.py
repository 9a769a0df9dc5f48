"""The service shell: wires config → I/O links → clock → scan engine → recorder, and shuts down safely.

``phplc run``, ``phplc experiment`` and the tests all go through ``Service``, so they exercise the same path.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog

from ..config import Config
from ..engine.clock import Clock, ConfigMismatch, RealtimeClock, prepare_lockstep
from ..engine.scan import ScanEngine
from ..io.modbus import TagIO
from ..log.recorder import Recorder, RecorderSettings
from ..log.recovery import recover_directory
from ..log.schemas import channels
from ..log.topics import CONFIG_ATTACHMENT, METADATA_NAME
from ..version import package_version
from . import adaptstate
from .live import LiveServer, require_sdk, start_live
from .logsetup import MirrorToRecorder
from .metrics import MetricsExporter
from .notify import Notifier, ScanNotifier
from .operator import OperatorInterface

if TYPE_CHECKING:
    from .opcua import OpcUaServer


@dataclass
class RunSummary:
    scans: int
    stats: dict[str, float]
    files: list[Path]
    dropped: int
    record_failure: str | None


class Service:
    """One controller instance. ``start`` connects and prepares; ``run`` scans; ``stop`` makes everything safe."""

    def __init__(
        self,
        cfg: Config,
        *,
        config_text: str = "",
        log_dir: Path | None = None,
        mirror: MirrorToRecorder | None = None,
        connect_wait_s: float = 5.0,
    ) -> None:
        self.cfg = cfg
        self.config_text = config_text
        self.log_dir = log_dir if log_dir is not None else Path(cfg.record.directory)
        self.mirror = mirror
        self.connect_wait_s = connect_wait_s
        self.log = structlog.get_logger("phplc.service").bind(plant=cfg.plant.name)
        read_names = set(cfg.bindings.inputs().values())
        read_names |= {t.name for t in cfg.tags if t.table == "input"}
        self.io = TagIO(cfg, [t for t in cfg.tags if t.name in read_names])
        self.recorder: Recorder | None = None
        self.engine: ScanEngine | None = None
        self.stop_event = threading.Event()
        self.notifier = Notifier.from_env()  # no-op unless systemd (or a test) set $NOTIFY_SOCKET
        self.operator: OperatorInterface | None = None
        self.metrics: MetricsExporter | None = None
        self.opcua: OpcUaServer | None = None
        self.live: LiveServer | None = None
        sd = cfg.record.state_directory
        self.state_dir = Path(sd) if sd else self.log_dir
        self.adapt_store: adaptstate.AdaptStore | None = None

    def start(self) -> ScanEngine:
        loaded = None
        if self.cfg.strategy.characterizer.adapt.enabled:  # the learnt curve, before anything records the config
            loaded = adaptstate.load(self.cfg, self.state_dir)
            self.cfg = loaded.cfg
        cfg = self.cfg
        if cfg.live.enabled:
            require_sdk()  # before any I/O: a missing extra is a config problem, named with its install command
        connected = self.io.start(wait_s=self.connect_wait_s)
        clock: Clock
        if cfg.scan.clock == "lockstep":
            if not connected:
                self.io.close()
                raise ConfigMismatch("lockstep: the emulator did not answer; it must be up before the first scan")
            clock = prepare_lockstep(cfg, self.io)
        else:
            clock = RealtimeClock(cfg.scan.period_s)
        if cfg.record.enabled:
            self.recorder = self._open_recorder()
            failure = self.recorder.failed
            if failure and cfg.record.required:
                raise OSError(f"record.required: the scan log cannot be written in {self.log_dir}: {failure}")
        self.engine = ScanEngine(cfg, self.io, clock, recorder=self.recorder)
        if self.mirror is not None:
            self.mirror.now_ns = self.engine.now_ns
        self.engine.listeners.append(ScanNotifier(self.notifier, self.engine.first_good_scan))
        self.engine.event(
            0.0,
            "config_loaded",
            version=package_version(),
            config_sha256=cfg.sha256(),
            strategy=cfg.strategy.kind,
            clock=cfg.scan.clock,
            period_s=cfg.scan.period_s,
            connected=connected,
        )
        if loaded is not None:
            self._start_adapt_store(self.engine, loaded)
        self._start_interfaces(self.engine)
        return self.engine

    def _start_adapt_store(self, engine: ScanEngine, loaded: adaptstate.Loaded) -> None:
        """Say what the adaptation starts from, and persist what it learns (phplc/ops/adaptstate.py)."""
        adapter = engine.controller.strategy.adapt
        if adapter is None:  # pragma: no cover - adapt.enabled always has a curve (the config checks it)
            return
        if loaded.reason is None:
            engine.event(0.0, "adapt_state_loaded", path=str(loaded.path), points=loaded.points)
        else:
            engine.event(0.0, "adapt_state_not_loaded", path=str(loaded.path), reason=loaded.reason)
        fp = adaptstate.config_fingerprint(self.cfg)
        self.adapt_store = adaptstate.AdaptStore(
            adapter, loaded.path, fp, self.cfg.strategy.characterizer.adapt.save_interval_s
        )
        engine.listeners.append(self.adapt_store.on_scan)

    def _start_interfaces(self, engine: ScanEngine) -> None:
        """The operator interface, the live view and the metrics endpoint, each on its own thread (off by default).

        A bind failure raises (OSError) after the links are up: the caller's ``stop`` then makes everything safe.
        """
        cfg = self.cfg
        if cfg.operator.enabled:
            self.operator = OperatorInterface(cfg, engine)
            engine.listeners.append(self.operator.publish)
            port = self.operator.start()
            engine.event(0.0, "operator_listening", host=cfg.operator.host, port=port, unit_id=cfg.operator.unit_id)
        if cfg.live.enabled:
            self.live = start_live(cfg, engine)
            if self.mirror is not None:
                self.mirror.recorder = engine.recorder  # /log goes live too
            engine.event(0.0, "live_listening", host=cfg.live.host, port=self.live.port)
        if cfg.metrics.enabled:
            self.metrics = MetricsExporter(cfg, engine, version=package_version(), live=self.live)
            engine.listeners.append(self.metrics.update)
            port = self.metrics.start()
            engine.event(0.0, "metrics_listening", host=cfg.metrics.host, port=port)
        if cfg.opcua.enabled:  # asyncua is an optional extra: imported only when enabled
            from .opcua import OpcUaServer

            state = Path(cfg.opcua.state_dir) if cfg.opcua.state_dir else self.state_dir / "opcua"
            self.opcua = OpcUaServer(cfg, engine, state_dir=state)
            engine.listeners.append(self.opcua.publish)
            port = self.opcua.start()
            engine.event(0.0, "opcua_listening", host=cfg.opcua.host, port=port)

    def _open_recorder(self) -> Recorder:
        prefix = self.cfg.plant.name
        self.log_dir.mkdir(parents=True, exist_ok=True)
        for res in recover_directory(self.log_dir, prefix):
            self.log.warning("log_recovered", path=str(res.path_out), messages=res.messages)
        rec = self.cfg.record
        settings = RecorderSettings(
            directory=self.log_dir,
            prefix=prefix,
            flush_interval_s=rec.flush_interval_s,
            rotate_bytes=int(rec.rotate_mb * 2**20),
            rotate_seconds=rec.rotate_hours * 3600.0,
        )
        recorder = Recorder(
            settings,
            channels(self.cfg),
            metadata={
                METADATA_NAME: {
                    "version": package_version(),
                    "plant": self.cfg.plant.name,
                    "strategy": self.cfg.strategy.kind,
                    "clock": self.cfg.scan.clock,
                    "config_sha256": self.cfg.sha256(),
                    "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                },
            },
            attachments={
                CONFIG_ATTACHMENT: self.cfg.canonical_json().encode(),
                **({"config.toml": self.config_text.encode()} if self.config_text else {}),
            },
        )
        recorder.start()
        if self.mirror is not None:
            self.mirror.recorder = recorder
        return recorder

    def run(self, duration_s: float | None = None) -> None:
        assert self.engine is not None, "start() first"
        self.engine.run(duration_s=duration_s, stop=self.stop_event)

    def stop(self) -> RunSummary:
        """Write safe outputs, finish the log, close the links. Never raises."""
        engine = self.engine
        failures: list[str] = []
        stats: dict[str, Any] = {}
        self.notifier.stopping("stopping: writing safe outputs")
        try:
            if self.operator is not None:  # no operator request may arrive once the safe outputs are written
                self.operator.stop()
            if self.opcua is not None:
                self.opcua.stop()
        except Exception as exc:
            self.log.error("shutdown_error", error=str(exc))
        try:
            if engine is not None:
                failures = engine.write_safe_outputs()
                stats = engine.stats.summary()
                t = engine.last_record["t"] if engine.last_record else 0.0
                engine.event(t, "shutdown", safe_outputs_written=not failures, **stats)
        except Exception as exc:  # shutdown must finish whatever happened
            self.log.error("shutdown_error", error=str(exc))
        if self.adapt_store is not None and engine is not None:  # what was learnt since the last write
            self.adapt_store.close()
            if self.adapt_store.failure:
                t = engine.last_record["t"] if engine.last_record else 0.0
                engine.event(t, "adapt_state_not_written", error=self.adapt_store.failure)
        if self.mirror is not None:
            self.mirror.recorder = None
            self.mirror.now_ns = time.time_ns
        files: list[Path] = []
        dropped = 0
        failure = None
        if self.recorder is not None:
            self.recorder.close()
            files = self.recorder.files
            dropped = self.recorder.dropped
            failure = self.recorder.failed
        if self.live is not None:
            self.live.stop()
        self.io.close()
        try:
            if self.metrics is not None:
                self.metrics.stop()
        except Exception as exc:
            self.log.error("shutdown_error", error=str(exc))
        self.notifier.close()
        if failures:
            self.log.error("safe_outputs_not_written", failures=failures)
        return RunSummary(int(stats.get("scans", 0)), stats, files, dropped, failure)
