"""The live view's cost on the scan path: lockstep scans against the emulator process with the live view off, on
with no client, and on with one client subscribed to /scan (tests/live_client's FoxgloveClient under node), in
interleaved blocks of one service, side by side.

``live_scan_cost_us_*`` is the scan thread's time in the live view's code per scan (the tee's hand-off of /scan
and of the scan's events; stopwatches around the tee and around the recorder behind it, the difference per scan),
median over every scan of the state's blocks: targets ≤ 10 µs with no client, ≤ 20 µs with one.
``live_stopwatch_us_off`` is the same measure with a bare pass-through in the tee's place (the stopwatches' own
share of it). ``live_scan_wall_us_*`` and ``live_scan_cpu_us_*`` are whole scans (median wall and scan-thread CPU
time, lockstep) and ``live_exec_us_*`` / ``live_rt_exec_us_*`` the engine's execution time (read + program +
write) in lockstep and in real time at 10 ms, side by side: they also carry what the publisher thread, the SDK's
threads and the client (on this box too) take from the scan through the GIL and the cores, and on a shared 2-core
box the other load's noise; ``*_delta_us_*`` pairs each block with the off block of its round (median of the
differences). Lockstep is the worst case: its scans follow each other with no idle time for the publisher.
"""

from __future__ import annotations

import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import structlog  # noqa: E402

from phplc.config import Config, load_config, parse_config  # noqa: E402
from phplc.ops.live import LiveTee  # noqa: E402
from phplc.ops.service import Service  # noqa: E402
from plant_emulator.tools.process import EmulatorProcess  # noqa: E402

CLIENT = ROOT / "tests" / "live_client" / "client.mjs"


def config(port: int, log_dir: Path, *, realtime: bool = False) -> Config:
    data = load_config(ROOT / "config" / "emulator.toml").model_dump(mode="json")
    data["devices"][0]["port"] = port
    data["record"]["directory"] = str(log_dir)
    if realtime:
        data["scan"].update(clock="realtime", period_s=0.01, lockstep=None)
    data["scan"]["stats_interval_s"] = 1e6
    data["live"] = {"enabled": True, "port": 0}
    return parse_config(data, "bench")


def _client(port: int) -> subprocess.Popen[bytes]:
    node = shutil.which("node")
    if node is None or not (CLIENT.parent / "node_modules").is_dir():
        raise SystemExit("bench_live needs node and the live view's client: make setup-live-client")
    url = f"ws://127.0.0.1:{port}"
    args = [node, str(CLIENT), url, "--topic", "/scan", "--count", "1000000000", "--timeout", "3600", "--quiet"]
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _wait(condition: Callable[[], bool], timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError("the live client did not (un)subscribe in time")
        time.sleep(0.02)


class Timed:
    """A recorder (or the tee) with a stopwatch on ``write``: ns spent in it since the last ``take``."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.ns = 0

    def write(self, topic: str, log_time_ns: int, message: Mapping[str, Any]) -> bool:
        t0 = time.perf_counter_ns()
        ok: bool = self.inner.write(topic, log_time_ns, message)
        self.ns += time.perf_counter_ns() - t0
        return ok

    def poll_failure(self) -> str | None:
        failure: str | None = self.inner.poll_failure()
        return failure

    @property
    def dropped(self) -> int:
        return int(self.inner.dropped)

    def take(self) -> int:
        ns, self.ns = self.ns, 0
        return ns


class Passthrough:
    """Stands where the tee stands, doing nothing but calling the recorder: the stopwatch's own cost."""

    def __init__(self, inner: Timed) -> None:
        self.inner = inner

    def write(self, topic: str, log_time_ns: int, message: Mapping[str, Any]) -> bool:
        return self.inner.write(topic, log_time_ns, message)

    def poll_failure(self) -> str | None:
        return self.inner.poll_failure()

    @property
    def dropped(self) -> int:
        return self.inner.dropped


STATES = ("off", "no_client", "one_client")


@dataclass
class Samples:
    """Per scan, per state: wall time of ``scan_once``, the scan thread's CPU, its ns in the live view, and the
    engine's own execution time (read + program + write); block medians of the execution time, round by round."""

    wall: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STATES})
    cpu: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STATES})
    live_ns: dict[str, list[int]] = field(default_factory=lambda: {s: [] for s in STATES})
    exec_s: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STATES})
    block_exec: dict[str, list[float]] = field(default_factory=lambda: {s: [] for s in STATES})
    published: int = 0
    dropped: int = 0


def measure(work: Path, rounds: int, n: int, *, realtime: bool) -> Samples:
    """Interleaved blocks of ``n`` scans in each state, ``rounds`` times, on one service (lockstep, or real time at
    10 ms against a free-running emulator)."""
    samples = Samples()
    with EmulatorProcess(*([] if realtime else ["--lockstep"])) as emu:
        cfg = config(emu.port, work / ("rt" if realtime else "lockstep"), realtime=realtime)
        svc = Service(cfg)
        engine = svc.start()
        engine.clock.start()
        live = svc.live
        tee = engine.recorder
        assert live is not None and isinstance(tee, LiveTee) and tee.recorder is not None
        recorder = Timed(tee.recorder)  # the recorder's part of every write ...
        tee.recorder = recorder
        timed_tee = Timed(tee)  # ... and the tee's whole: the live view's part is the difference
        timed_off = Timed(Passthrough(recorder))  # live off: the same two stopwatches around a bare call
        for _ in range(rounds):  # short interleaved blocks: the box's other load falls on all three
            for state in STATES:
                client = None
                outer = timed_off if state == "off" else timed_tee
                engine.recorder = outer
                recorder.inner.on_encoded = None if state == "off" else live.write  # off: no live view at all
                if state == "one_client":
                    client = _client(live.port)
                    _wait(lambda: "/scan" in live.subscribed)
                before = live.published + live.dropped
                first = len(samples.exec_s[state])
                for _ in range(n):
                    c0, t0 = time.thread_time(), time.perf_counter()
                    rec = engine.scan_once()
                    samples.wall[state].append(time.perf_counter() - t0)
                    samples.cpu[state].append(time.thread_time() - c0)
                    samples.live_ns[state].append(outer.take() - recorder.take())
                    samples.exec_s[state].append(rec["exec_ms"] / 1e3)
                samples.block_exec[state].append(statistics.median(samples.exec_s[state][first:]))
                if client is not None:
                    _wait(lambda b=before: live.published + live.dropped - b >= n)  # all published (or dropped)
                    samples.published += live.published - before
                    client.terminate()
                    client.wait(10)
                    _wait(lambda: not live.subscribed)
        engine.recorder = tee
        samples.dropped = live.dropped
        svc.stop()
    return samples


def run(quick: bool = False) -> dict[str, float]:
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(40))
    work = Path(tempfile.mkdtemp(prefix="phplc-bench-live-"))
    ls = measure(work, 3 if quick else 15, 200 if quick else 1000, realtime=False)
    rt = measure(work, 2 if quick else 10, 50 if quick else 300, realtime=True)
    ms = statistics.median
    out: dict[str, float] = {
        # The scan thread's time in the live view's code per scan (the tee's hand-off of /scan and the scan's
        # events), median over every lockstep scan of the state's blocks; the stopwatches' own share included.
        "live_scan_cost_us_no_client": ms(ls.live_ns["no_client"]) / 1e3,  # target ≤ 10
        "live_scan_cost_us_one_client": ms(ls.live_ns["one_client"]) / 1e3,  # target ≤ 20
        "live_scan_cost_us_one_client_p99": _p99(ls.live_ns["one_client"]) / 1e3,
        "live_stopwatch_us_off": ms(ls.live_ns["off"]) / 1e3,  # the same measure around a bare call
    }
    for tag, sm in (("", ls), ("rt_", rt)):  # whole scans side by side, lockstep and real time (10 ms)
        for state in STATES:
            if not tag:
                out[f"live_scan_wall_us_{state}"] = ms(sm.wall[state]) * 1e6
                out[f"live_scan_cpu_us_{state}"] = ms(sm.cpu[state]) * 1e6
            out[f"live_{tag}exec_us_{state}"] = ms(sm.exec_s[state]) * 1e6
        for state in STATES[1:]:  # each block against the off block of its own round: slow load drifts cancel
            deltas = [on - off for on, off in zip(sm.block_exec[state], sm.block_exec["off"], strict=True)]
            out[f"live_{tag}exec_delta_us_{state}"] = ms(deltas) * 1e6
    out["live_published_one_client"] = float(ls.published + rt.published)
    out["live_dropped"] = float(ls.dropped + rt.dropped)
    return out


def _p99(values: list[int]) -> float:
    ordered = sorted(values)
    return float(ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))])


if __name__ == "__main__":
    print(json.dumps(run("--quick" in sys.argv), indent=2))
