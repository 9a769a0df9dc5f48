"""Prometheus metrics scraped over HTTP (urllib) while a lockstep run scans."""

from __future__ import annotations

import math
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import prometheus_client
import pytest
from prometheus_client.parser import text_string_to_metric_families

from phplc.ops.metrics import MetricsExporter
from phplc.ops.service import Service

from .conftest import EmulatorFactory, controller_config

Samples = dict[tuple[str, tuple[tuple[str, str], ...]], float]


def scrape(port: int) -> Samples:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as resp:
        text = resp.read().decode()
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def value(samples: Samples, name: str, **labels: str) -> float:
    return samples[(name, tuple(sorted(labels.items())))]


def test_scrape_while_a_lockstep_run_scans(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    emu = make_emulator(lockstep=True)
    cfg = controller_config(emu.port, tmp_path, metrics={"enabled": True, "port": 0})
    svc = Service(cfg)
    svc.start()
    assert svc.metrics is not None
    port = svc.metrics.port
    assert port > 0
    worker = threading.Thread(target=svc.run, args=(60.0,), daemon=True)  # 600 scans
    worker.start()
    during: list[float] = []
    deadline = time.monotonic() + 30
    while worker.is_alive() and time.monotonic() < deadline:
        during.append(value(scrape(port), "phplc_scans_total"))
        time.sleep(0.05)
    worker.join(30)
    assert not worker.is_alive()
    assert len(during) >= 2 and during == sorted(during)  # scraped mid-run, counting up
    samples = scrape(port)
    assert svc.engine is not None and svc.engine.last_record is not None
    rec = svc.engine.last_record
    assert value(samples, "phplc_scans_total") == 600
    assert value(samples, "phplc_scan_latency_seconds_count") == 600
    assert value(samples, "phplc_scan_latency_seconds_bucket", le="0.0001") == 600  # lockstep: never late
    exec_count = value(samples, "phplc_scan_execution_seconds_count")
    exec_sum = value(samples, "phplc_scan_execution_seconds_sum")
    assert exec_count == 600 and 0 < exec_sum < 600 * 0.1
    assert value(samples, "phplc_scan_overruns_total") == 0
    assert value(samples, "phplc_comm_error_scans_total") == 0
    assert value(samples, "phplc_record_dropped_total") == 0
    assert value(samples, "phplc_ph") == rec["x"]["ph"]
    assert value(samples, "phplc_setpoint_ph") == rec["sp"] == 7.0
    assert value(samples, "phplc_valve_output_percent", valve="base") == rec["base_valve"]
    assert value(samples, "phplc_flow", line="acid") == rec["x"]["acid_flow"]
    assert value(samples, "phplc_flow_setpoint", line="base") == rec["base_sp"]
    assert value(samples, "phplc_mode", phplc_mode="auto") == 1
    assert value(samples, "phplc_mode", phplc_mode="failsafe") == 0
    assert value(samples, "phplc_alarm_active", alarm="failsafe") == 0
    assert value(samples, "phplc_scan_time_seconds") == pytest.approx(59.9)
    assert value(samples, "phplc_modbus_link_up", device="emulator") == 1
    # one FC 23 per scan (write, step, read), not a read and a write: 600 scans, the first one's read and the
    # set-up's few writes
    assert 601 <= value(samples, "phplc_modbus_requests_total", device="emulator") < 620
    assert value(samples, "phplc_modbus_request_failures_total", device="emulator") == 0
    info = [k for k in samples if k[0] == "phplc_info"]
    assert len(info) == 1 and ("plant", "pilot") in info[0][1]
    svc.stop()
    with pytest.raises(urllib.error.URLError):  # the endpoint goes away with the service
        scrape(port)


def test_comm_errors_and_failsafe_are_counted(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    emu = make_emulator(lockstep=True)
    cfg = controller_config(
        emu.port,
        tmp_path,
        metrics={"enabled": True, "port": 0},
        safety={"comm_loss_scans": 3},
        record={"enabled": False},
    )
    svc = Service(cfg)
    engine = svc.start()
    try:
        assert svc.metrics is not None
        for _ in range(5):
            engine.scan_once()
        emu.stop()
        for _ in range(4):
            engine.scan_once()
        samples = scrape(svc.metrics.port)
        assert value(samples, "phplc_comm_error_scans_total") == 4
        assert value(samples, "phplc_mode", phplc_mode="failsafe") == 1
        assert value(samples, "phplc_alarm_active", alarm="comm_loss") == 1
        assert math.isnan(value(samples, "phplc_ph"))  # bad quality is NaN, not a stale number
        assert value(samples, "phplc_modbus_link_up", device="emulator") == 0
        assert value(samples, "phplc_modbus_request_failures_total", device="emulator") >= 1
        assert ("phplc_record_dropped_total", ()) not in samples  # recording off: no recorder to report on
    finally:
        svc.stop()


def test_own_registry_never_the_global_default(make_emulator: EmulatorFactory, tmp_path: Path) -> None:
    emu = make_emulator(lockstep=True)
    cfg = controller_config(emu.port, tmp_path, record={"enabled": False})
    assert not cfg.metrics.enabled and cfg.metrics.host == "127.0.0.1"  # off by default, loopback
    svc = Service(cfg)
    engine = svc.start()
    try:
        assert svc.metrics is None
        # Two exporters side by side (as two controllers in one process): no duplicate-series clash anywhere.
        a, b = MetricsExporter(cfg, engine), MetricsExporter(cfg, engine)
        engine.listeners += [a.update, b.update]
        engine.scan_once()
        assert a.registry is not b.registry
        assert a.registry.get_sample_value("phplc_scans_total") == 1 == b.registry.get_sample_value("phplc_scans_total")
        assert prometheus_client.REGISTRY.get_sample_value("phplc_scans_total") is None
    finally:
        svc.stop()
