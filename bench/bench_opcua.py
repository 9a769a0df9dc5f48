"""The OPC UA server's cost on the scan path: the real-time scan's p99 latency and execution time with the server
off, and on with a client (another process, bench/opcua_client.py) subscribed to every variable at the scan
period over Basic256Sha256 — interleaved rounds, side by side, against one emulator process. The server runs in
its own process (phplc/ops/opcua_server.py): ``update_*`` is its work per record there, ``publish_*`` the scan's
hand-off."""

from __future__ import annotations

import json
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import structlog  # noqa: E402

from phplc.config import Config, load_config, parse_config  # noqa: E402
from phplc.ops.opcua_security import add_user  # noqa: E402
from phplc.ops.service import Service  # noqa: E402
from plant_emulator.tools.process import EmulatorProcess  # noqa: E402

PERIOD_S = 0.1
USER, PASSWORD = "bench", "bench-password"


def config(port: int, work: Path, opcua: bool) -> Config:
    data = load_config(ROOT / "config" / "emulator.toml").model_dump(mode="json")
    data["devices"][0]["port"] = port
    data["record"]["directory"] = str(work / "logs")
    data["scan"].update(clock="realtime", period_s=PERIOD_S, stats_interval_s=1e6)
    data["opcua"] = {"enabled": opcua, "port": 0, "state_dir": str(work / "opcua")}
    return parse_config(data, "bench")


def client_credential(work: Path) -> tuple[Path, Path]:
    from asyncua.crypto import cert_gen
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = cert_gen.generate_private_key()
    names = [x509.UniformResourceIdentifier("urn:phplc:bench-client"), x509.DNSName(socket.gethostname())]
    cert = cert_gen.generate_self_signed_app_certificate(
        key, "bench-client", {}, names, extended=[ExtendedKeyUsageOID.CLIENT_AUTH]
    )
    (work / "opcua" / "trusted").mkdir(parents=True, exist_ok=True)
    der = cert.public_bytes(Encoding.DER)
    (work / "opcua" / "trusted" / "bench-client.der").write_bytes(der)
    (work / "client.der").write_bytes(der)
    (work / "client.pem").write_bytes(cert_gen.dump_private_key_as_pem(key))
    add_user(work / "opcua" / "users.json", USER, "read-only", password=PASSWORD)
    return work / "client.der", work / "client.pem"


def one_run(port: int, work: Path, duration: float, subscribed: bool) -> dict[str, float]:
    svc = Service(config(port, work, subscribed))
    engine = svc.start()
    client: subprocess.Popen[str] | None = None
    out: dict[str, float] = {}
    publish_s: list[float] = []
    try:
        if subscribed:
            assert svc.opcua is not None
            # The scan's own cost of the hand-off: the listener, timed where the scan calls it.
            publish = svc.opcua.publish
            k = engine.listeners.index(publish)

            def timed(rec: dict[str, Any]) -> None:
                t0 = time.perf_counter()
                publish(rec)
                publish_s.append(time.perf_counter() - t0)

            engine.listeners[k] = timed
            client = subprocess.Popen(
                [sys.executable, str(ROOT / "bench" / "opcua_client.py"), f"opc.tcp://127.0.0.1:{svc.opcua.port}/phplc/",
                 str(work / "client.der"), str(work / "client.pem"), USER, PASSWORD, str(PERIOD_S * 1000),
                 str(duration + 120)],
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
            )  # fmt: skip
            assert client.stdout is not None
            out["subscribed"] = float(json.loads(client.stdout.readline())["subscribed"])
        svc.run(duration)
        stats = engine.stats.summary()
        out["latency_p99_us"] = stats["latency_p99_ms"] * 1e3
        out["exec_p99_us"] = stats["exec_p99_ms"] * 1e3
        out["scans"] = stats["scans"]
        if client is not None and svc.opcua is not None:
            assert client.stdin is not None and client.stdout is not None
            client.stdin.write("stop\n")
            client.stdin.flush()
            got = json.loads(client.stdout.readline())
            out["changes_per_scan"] = got["changes"] / stats["scans"]
            out["updates_per_scan"] = svc.opcua.updates / svc.opcua.published
            pub = sorted(publish_s)
            out["publish_p50_us"] = pub[len(pub) // 2] * 1e6
            out["publish_p99_us"] = pub[int(0.99 * (len(pub) - 1))] * 1e6
            ups = sorted(svc.opcua.update_s)
            out["update_p50_us"] = ups[len(ups) // 2] * 1e6
            out["update_p99_us"] = ups[int(0.99 * (len(ups) - 1))] * 1e6
    finally:
        if client is not None:
            client.wait(30)
        svc.stop()
    return out


def run(quick: bool = False) -> dict[str, float]:
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(40))
    work = Path(tempfile.mkdtemp(prefix="phplc-bench-opcua-"))
    (work / "opcua").mkdir()
    client_credential(work)
    duration, rounds = (3.0, 1) if quick else (30.0, 3)
    runs: dict[bool, list[dict[str, float]]] = {False: [], True: []}
    with EmulatorProcess() as emu:
        for _ in range(rounds):  # interleaved: off, subscribed, off, subscribed, ...
            for subscribed in (False, True):
                runs[subscribed].append(one_run(emu.port, work, duration, subscribed))
    out: dict[str, float] = {}
    for subscribed, tag in ((False, "off"), (True, "subscribed")):
        for key in ("latency_p99_us", "exec_p99_us"):
            values = [r[key] for r in runs[subscribed]]
            out[f"opcua_scan_{key.removesuffix('_us')}_us_{tag}"] = statistics.median(values)
            # the rounds' own spread in one condition: the noise a difference between the conditions is judged by
            out[f"opcua_scan_{key.removesuffix('_us')}_us_{tag}_spread"] = max(values) - min(values)
    sub = runs[True]
    out["opcua_scan_p99_us_off"] = out["opcua_scan_latency_p99_us_off"]
    out["opcua_scan_p99_us_subscribed"] = out["opcua_scan_latency_p99_us_subscribed"]
    out["opcua_subscribed_variables"] = sub[0]["subscribed"]
    out["opcua_changes_per_scan"] = statistics.median(r["changes_per_scan"] for r in sub)
    out["opcua_updates_per_scan"] = statistics.median(r["updates_per_scan"] for r in sub)
    out["opcua_publish_p50_us"] = statistics.median(r["publish_p50_us"] for r in sub)
    out["opcua_publish_p99_us"] = statistics.median(r["publish_p99_us"] for r in sub)
    out["opcua_update_p50_us"] = statistics.median(r["update_p50_us"] for r in sub)
    out["opcua_update_p99_us"] = statistics.median(r["update_p99_us"] for r in sub)
    out["opcua_scan_seconds_each"] = duration * rounds
    return out


if __name__ == "__main__":
    print(json.dumps(run("--quick" in sys.argv), indent=2))
