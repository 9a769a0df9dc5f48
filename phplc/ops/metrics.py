"""Prometheus metrics: scan timing, pH, setpoint, mode, alarms, I/O errors and recorder drops over HTTP. Off by default.

Everything lives on the exporter's own ``CollectorRegistry`` (never the client's global default registry), so two
controllers in one process, or a test, never share series. What must be seen every scan (the latency and execution
histograms, scan, overrun and communication-error counters) is updated by a listener in the scan thread: a few
lock-protected additions, a few microseconds. Everything that is a current value (pH, setpoint, valves, flows,
mode, alarms) is read from the latest /scan record when Prometheus scrapes, in the HTTP server's thread, and so
costs the scan nothing; so are the I/O link statistics and the recorder's drop count.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from threading import Thread
from typing import TYPE_CHECKING, Any
from wsgiref.simple_server import WSGIServer

from prometheus_client import CollectorRegistry, Counter, Histogram, start_http_server
from prometheus_client.metrics_core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    InfoMetricFamily,
    Metric,
    StateSetMetricFamily,
)

from ..config import Config
from ..control.safety import Mode
from .operator import ALARM_BITS

if TYPE_CHECKING:
    from ..engine.scan import ScanEngine
    from .live import LiveServer

#: Histogram buckets, seconds: from 0.1 ms (a quiet wake-up) to seconds (an overrun at a slow period).
TIMING_BUCKETS = (0.0001, 0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)


class MetricsExporter:
    """The metrics of one controller and the HTTP server that exposes them at ``/metrics``."""

    def __init__(self, cfg: Config, engine: ScanEngine, *, version: str = "", live: LiveServer | None = None) -> None:
        self.cfg = cfg
        self.engine = engine
        self.live = live
        self.version = version
        self.host = cfg.metrics.host
        self.port = cfg.metrics.port
        self.registry = CollectorRegistry(auto_describe=False)
        reg = self.registry
        self.latency = Histogram(
            "phplc_scan_latency_seconds",
            "How late each scan woke after its deadline (0 in lockstep)",
            buckets=TIMING_BUCKETS,
            registry=reg,
        )
        self.execution = Histogram(
            "phplc_scan_execution_seconds",
            "Execution time of each scan: read, program, write",
            buckets=TIMING_BUCKETS,
            registry=reg,
        )
        self.scans = Counter("phplc_scans", "Scans executed", registry=reg)
        self.overruns = Counter("phplc_scan_overruns", "Scans that started one or more periods late", registry=reg)
        self.missed = Counter("phplc_scan_missed_periods", "Scan periods skipped after overruns", registry=reg)
        self.comm_errors = Counter(
            "phplc_comm_error_scans", "Scans in which a read or the output write failed", registry=reg
        )
        reg.register(_StateCollector(self))
        self._rec: dict[str, Any] | None = None
        self._server: WSGIServer | None = None
        self._thread: Thread | None = None

    def update(self, rec: dict[str, Any]) -> None:
        """The scan listener."""
        self.latency.observe(rec["lat_ms"] / 1000.0)
        self.execution.observe(rec["exec_ms"] / 1000.0)
        self.scans.inc()
        if rec["missed"]:
            self.overruns.inc()
            self.missed.inc(rec["missed"])
        if not (rec["x"]["comm_ok"] and rec["write_ok"]):
            self.comm_errors.inc()
        self._rec = rec

    @property
    def last_record(self) -> dict[str, Any] | None:
        return self._rec

    def start(self) -> int:
        """Serve ``/metrics`` from a daemon thread; returns the bound port."""
        self._server, self._thread = start_http_server(self.port, addr=self.host, registry=self.registry)
        self.port = int(self._server.server_port)
        return self.port

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
            self._server = None
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None


class _StateCollector:
    """Current values, computed at scrape time from the latest record and the I/O and recorder counters."""

    def __init__(self, exporter: MetricsExporter) -> None:
        self.exporter = exporter

    def collect(self) -> Iterable[Metric]:
        ex = self.exporter
        cfg = ex.cfg
        info = InfoMetricFamily("phplc", "The controller instance")
        info.add_metric(
            [],
            {
                "version": ex.version,
                "plant": cfg.plant.name,
                "strategy": cfg.strategy.kind,
                "clock": cfg.scan.clock,
            },
        )
        yield info
        yield from self._io()
        recorder = ex.engine.recorder
        if recorder is not None:
            yield CounterMetricFamily(
                "phplc_record_dropped", "Log messages that never reached a file", value=recorder.dropped
            )
        if ex.live is not None:
            yield from _live_metrics(ex.live)
        rec = ex.last_record
        if rec is not None:
            yield from _record_metrics(rec, cfg)

    def _io(self) -> Iterable[Metric]:
        requests = CounterMetricFamily("phplc_modbus_requests", "Modbus requests issued", labels=["device"])
        failures = CounterMetricFamily(
            "phplc_modbus_request_failures",
            "Modbus requests that failed (timeout, exception, link down)",
            labels=["device"],
        )
        reconnects = CounterMetricFamily("phplc_modbus_reconnects", "Successful reconnections", labels=["device"])
        up = GaugeMetricFamily("phplc_modbus_link_up", "1 while the device's TCP link is up", labels=["device"])
        for name, (s, link_up) in self.exporter.engine.link_status().items():
            requests.add_metric([name], s.requests)
            failures.add_metric([name], s.failures)
            reconnects.add_metric([name], s.reconnects)
            up.add_metric([name], 1.0 if link_up else 0.0)
        return (requests, failures, reconnects, up)


def _live_metrics(live: LiveServer) -> Iterable[Metric]:
    published = CounterMetricFamily("phplc_live_published", "Messages the live view published", value=live.published)
    dropped = CounterMetricFamily(
        "phplc_live_dropped", "Live view messages dropped: its hand-off to the publisher was full", value=live.dropped
    )
    clients = GaugeMetricFamily("phplc_live_clients", "Live view clients subscribed to a channel", value=live.clients)
    return (published, dropped, clients)


def _f(v: Any) -> float:
    return math.nan if v is None else float(v)


def _record_metrics(rec: Mapping[str, Any], cfg: Config) -> Iterable[Metric]:
    x = rec["x"]
    units = cfg.tag(cfg.bindings.acid_flow).units or "tag units"
    ph = GaugeMetricFamily("phplc_ph", "Measured pH as the program saw it (NaN: bad quality)", value=_f(x["ph"]))
    sp = GaugeMetricFamily("phplc_setpoint_ph", "pH setpoint used in the last scan (after the rate limit)")
    sp.add_metric([], float(rec["sp"]))
    target = GaugeMetricFamily("phplc_setpoint_target_ph", "pH setpoint target (program or operator, clamped)")
    target.add_metric([], float(rec["sp_target"]))
    valves = GaugeMetricFamily("phplc_valve_output_percent", "Valve outputs written in the last scan", labels=["valve"])
    valves.add_metric(["acid"], float(rec["acid_valve"]))
    valves.add_metric(["base"], float(rec["base_valve"]))
    flows = GaugeMetricFamily("phplc_flow", f"Measured flows, {units} (NaN: bad quality)", labels=["line"])
    flows.add_metric(["acid"], _f(x["acid_flow"]))
    flows.add_metric(["base"], _f(x["base_flow"]))
    flow_sps = GaugeMetricFamily("phplc_flow_setpoint", f"Flow loop setpoints, {units}", labels=["line"])
    flow_sps.add_metric(["acid"], _f(rec["acid_sp"]))
    flow_sps.add_metric(["base"], _f(rec["base_sp"]))
    mode = StateSetMetricFamily("phplc_mode", "Operating mode")
    mode.add_metric([], {m.value: rec["mode"] == m.value for m in Mode})
    alarms = GaugeMetricFamily("phplc_alarm_active", "1 while the alarm is active", labels=["alarm"])
    active = set(rec["alarms"])
    for name in (*ALARM_BITS, *sorted(active - set(ALARM_BITS))):
        alarms.add_metric([name], 1.0 if name in active else 0.0)
    t = GaugeMetricFamily("phplc_scan_time_seconds", "Scan time of the last scan since start (plant time in lockstep)")
    t.add_metric([], float(rec["t"]))
    out: tuple[Metric, ...] = (ph, sp, target, valves, flows, flow_sps, mode, alarms, t, *_adapt_metrics(rec))
    osc = rec.get("osc")
    if osc is None:  # the detector is off
        return out
    on = GaugeMetricFamily(
        "phplc_oscillation", "1 while a limit cycle is declared (Hägglund's detector)", value=1.0 if osc["on"] else 0.0
    )
    gain = GaugeMetricFamily(
        "phplc_oscillation_gain", "The back-off factor on the pH loop's error", value=float(osc["gain"])
    )
    declared = GaugeMetricFamily(
        "phplc_oscillation_declarations", "Limit cycles declared since start", value=float(osc["declarations"])
    )
    return (*out, on, gain, declared)


def _adapt_metrics(rec: Mapping[str, Any]) -> tuple[Metric, ...]:
    """The lab curve's online correction (strategy.characterizer.adapt on): points learnt, share shift per bin."""
    ad = rec.get("adapt")
    if ad is None:
        return ()
    points = GaugeMetricFamily("phplc_adapt_points", "Settled points the curve's adaptation has learnt")
    points.add_metric([], float(ad["points"]))
    shift = GaugeMetricFamily(
        "phplc_adapt_shift", "The learnt curve's base share less the lab's, per learnt pH bin", labels=["ph"]
    )
    for ph, v in zip(ad["bins_ph"], ad["shift"], strict=True):
        shift.add_metric([f"{ph:g}"], float(v))
    return (points, shift)
