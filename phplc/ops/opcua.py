"""The OPC UA server of one controller, hosted in a process of its own so that its work never holds the scan's GIL.

``opcua_space`` says what the address space holds, ``opcua_server`` runs asyncua in the server's process; this is the
controller's side. The scan's part is ``publish``: it pickles the part of the /scan record the address space reads
into a shared-memory slot (``opcua_shared.RecordSlot``): no lock, no system call, never a wait (~5 µs alone, 44–60
µs p50 in the running controller, cold after the period's sleep; docs/opcua.md). The server takes the latest when
it looks, a slow one skips records. The alarm transitions not yet acknowledged by the
server (at most ``ALARM_BACKLOG``) ride on every record, so none is lost to a skipped one. (Hosted on a thread of
this process instead, the server's update, 1.6 ms p50 and 3.3 ms p99 a scan of asyncua Python, held the GIL the
woken scan needed: latency p99 1.36 → 1.72 ms, exec p99 2.01 → 2.87 ms with a
subscribed client. docs/opcua.md has the figures.)

Writes: the server's process checks the session's role and each value's type, then asks here; a thread of this
process answers with the operator interface's own validation (``check_request`` against the mode of the latest
record: ``BadOutOfRange`` / ``BadInvalidState``), and for an accepted request ``post_request`` (the scan's inbox,
an ``operator_write`` event with ``via = "opcua"`` and the user) before the client gets Good.

A server process that dies is logged (``opcua_server_died`` in /events) and the controller keeps scanning.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import pickle
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog

from ..config import Config
from ..control.safety import Mode
from . import opcua_shared as shared
from .opcua_security import UsersFileError, read_users
from .opcua_server import ENTRY
from .opcua_space import ALARM_BACKLOG, slim
from .operator import RequestRefused, check_request, post_request

if TYPE_CHECKING:
    from ..engine.scan import ScanEngine


class OpcUaMissing(OSError):
    """``[opcua] enabled`` without the optional dependency (an OSError: ``phplc run`` reports it and exits 2, as
    for a port it cannot bind)."""


def require_asyncua() -> None:
    try:
        import asyncua  # noqa: F401
    except ImportError as exc:
        raise OpcUaMissing("opcua.enabled needs the asyncua package: pip install 'phplc[opcua]'") from exc


class OpcUaServer:
    """The OPC UA server of one controller. ``publish`` is the scan listener; ``start``/``stop`` host the process."""

    def __init__(self, cfg: Config, engine: ScanEngine, *, state_dir: Path) -> None:
        require_asyncua()
        self.cfg = cfg
        self.engine = engine
        oc = cfg.opcua
        self.host, self.port = oc.host, oc.port
        self.state_dir = state_dir
        self.users_file = Path(oc.users_file) if oc.users_file else state_dir / "users.json"
        self.trust_dir = Path(oc.trust_dir) if oc.trust_dir else state_dir / "trusted"
        self.application_uri = oc.application_uri or f"urn:phplc:{cfg.plant.name}"
        self.log = structlog.get_logger("phplc.opcua").bind(plant=cfg.plant.name)
        try:
            users = read_users(self.users_file)
        except UsersFileError as exc:
            raise OSError(f"opcua: {exc}") from None
        if not users and not oc.allow_anonymous:
            raise OSError(
                f"opcua: no users in {self.users_file} and allow_anonymous is off, so nobody could log in: "
                f"add one with `phplc opcua-user add NAME --file {self.users_file}`"
            )
        self._shared = shared.Shared.create()
        self._counters = self._shared.counters
        self._slot = self._shared.slot
        self._proc: subprocess.Popen[bytes] | None = None
        self._ctl: Any = None
        self._send_lock = threading.Lock()
        self._listener: threading.Thread | None = None
        self._stopping = False
        self.alive = False  # the server's process is serving
        # Written by the scan thread only (the listener thread reads ``_rec``, one reference).
        self._rec: dict[str, Any] | None = None
        self._pub_alarms: list[str] | None = None
        self._pending: deque[tuple[int, int, list[str]]] = deque()  # (index, log time, alarms) not yet acknowledged
        self._transitions = 0
        self.transitions_dropped = 0  # alarm transitions lost because the server was ALARM_BACKLOG behind
        self.published = 0  # records handed over by the scan
        self.dropped = 0  # records too large for the slot (none expected: a record is ~0.7 kB)

    # -- the scan's part: O(1), no locks, never a wait -------------------------------------------------------------
    def publish(self, rec: dict[str, Any]) -> None:
        self._rec = rec
        self.published += 1
        ts_ns = self.engine.log_time_ns(float(rec["t"]))
        pending = self._pending
        alarms = rec["alarms"]
        if alarms != self._pub_alarms:
            self._pub_alarms = alarms
            self._transitions += 1
            if len(pending) >= ALARM_BACKLOG:
                pending.popleft()
                self.transitions_dropped += 1
            pending.append((self._transitions, ts_ns, alarms))
        acked = self._counters[shared.TRANSITIONS_ACK]
        while pending and pending[0][0] <= acked:
            pending.popleft()
        msg = (self.published, ts_ns, slim(rec), tuple(pending))
        if not self._slot.write(self.published, pickle.dumps(msg, pickle.HIGHEST_PROTOCOL)):
            self.dropped += 1

    # -- counters, written by the server's process -----------------------------------------------------------------
    def _counter(self, slot: int) -> int:
        return int(self._counters[slot])

    @property
    def updates(self) -> int:
        """Records written into the address space (the rest were superseded first)."""
        return self._counter(shared.UPDATES)

    @property
    def served(self) -> int:
        """``published`` when the record last written into the address space was handed over."""
        return self._counter(shared.SERVED)

    @property
    def writes(self) -> int:
        return self._counter(shared.WRITES)

    @property
    def refused(self) -> int:
        return self._counter(shared.REFUSED)

    @property
    def logins_refused(self) -> int:
        return self._counter(shared.LOGINS_REFUSED)

    @property
    def certificates_refused(self) -> int:
        return self._counter(shared.CERTS_REFUSED)

    @property
    def update_s(self) -> list[float]:
        """How long the server took per record, the last TIMING_WINDOW (s)."""
        n = self._counter(shared.UPDATE_N)
        window = shared.SLOTS - shared.COUNTERS
        return [float(x) for x in self._counters[shared.COUNTERS : shared.COUNTERS + min(n, window)]]

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else int(self._proc.pid)

    # -- hosting ---------------------------------------------------------------------------------------------------
    def start(self, timeout_s: float = 60.0) -> int:
        """Spawn the server's process and wait until it listens; returns the bound port. A bind or certificate
        failure, or no answer within ``timeout_s``, raises OSError (the process is then ended)."""
        ctl, ctl_child = multiprocessing.Pipe()
        paths = {
            "state_dir": str(self.state_dir),
            "users_file": str(self.users_file),
            "trust_dir": str(self.trust_dir),
            "application_uri": self.application_uri,
        }
        fds = (ctl_child.fileno(), self._shared.fd)
        # A fresh interpreter (no copy of the scan's threads) importing phplc from where this one does (-P: no cwd).
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
        self._proc = subprocess.Popen(
            [sys.executable, "-P", "-c", ENTRY, *map(str, fds)], pass_fds=fds, env=env, stdin=subprocess.DEVNULL
        )
        ctl_child.close()  # the process has its own copies: a dead process is then an EOF here
        os.close(self._shared.fd)
        self._ctl = ctl
        self._send(("init", self.cfg, paths))
        try:
            self.port = self._wait_ready(timeout_s)
        except BaseException:
            self._end_process(2.0)
            raise
        self.alive = True  # the listener sets it False when the process ends
        self._listener = threading.Thread(target=self._listen, name="opcua-host", daemon=True)
        self._listener.start()
        return self.port

    def _wait_ready(self, timeout_s: float) -> int:
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0 or not self._ctl.poll(left):
                raise OSError(f"opcua: the server's process did not start within {timeout_s} s")
            try:
                msg = self._ctl.recv()
            except EOFError:
                code = self._exitcode(2.0)
                raise OSError(f"opcua: the server's process exited at start (exit code {code})") from None
            if msg[0] == "log":
                self._log_line(msg[1], msg[2])
            elif msg[0] == "ready":
                return int(msg[1])
            elif msg[0] == "failed":
                raise OSError(f"opcua: {msg[1]}: {msg[2]}")

    def _listen(self) -> None:
        """The control pipe: the server's log lines and write requests, until its process ends."""
        while True:
            try:
                msg = self._ctl.recv()
            except (EOFError, OSError):
                break
            try:
                if msg[0] == "log":
                    self._log_line(msg[1], msg[2])
                elif msg[0] == "write":
                    self._answer(msg[1], msg[2], msg[3])
            except Exception as exc:  # a bad message must not end the door
                self.log.error("opcua_host_error", error=str(exc))
        self.alive = False
        if not self._stopping:
            code = self._exitcode(2.0)
            self.log.error("opcua_server_died", exitcode=code)
            rec = self._rec
            self.engine.event(float(rec["t"]) if rec else 0.0, "opcua_server_died", exitcode=code)

    def _log_line(self, level: str, fields: dict[str, Any]) -> None:
        """A structlog event of the server's process, through this process's pipeline (journal, /log)."""
        fields.pop("level", None)
        fields.pop("plant", None)
        event = str(fields.pop("event", "opcua"))
        method = {"exception": "error", "warn": "warning"}.get(level, level)
        if method not in ("debug", "info", "warning", "error", "critical"):
            method = "info"
        getattr(self.log, method)(event, **fields)

    def _answer(self, wid: int, user: str | None, new: dict[str, float]) -> None:
        """Decide a write request the server's process found well-typed from an operator; post it if valid."""
        rec = self._rec
        status: str | None = None
        reason = ""
        if rec is None:
            status, reason = "BadWaitingForInitialData", "no scan yet"
        else:
            try:
                check_request(self.cfg, new, Mode(rec["mode"]))
            except RequestRefused as exc:
                status = "BadInvalidState" if exc.state else "BadOutOfRange"
                reason = exc.reason
            else:
                post_request(self.engine, new, rec, via="opcua", user=user)
        self._send(("answer", wid, status, reason))

    def _send(self, msg: tuple[Any, ...]) -> None:
        with self._send_lock, contextlib.suppress(OSError, ValueError):  # gone: the listener logs it
            self._ctl.send(msg)

    def stop(self, timeout_s: float = 10.0) -> None:
        """Ask the server's process to stop; end it if it has not within ``timeout_s``. Bounded, never raises."""
        if self._proc is None:
            return
        self._stopping = True
        self.alive = False
        self._send(("stop",))
        self._end_process(timeout_s)
        if self._listener is not None:
            self._listener.join(2.0)
        self.log.info(
            "opcua_stopped",
            published=self.published,
            updates=self.updates,
            dropped=self.dropped,
            writes=self.writes,
            refused=self.refused,
            alarm_transitions_dropped=self.transitions_dropped,
            exitcode=self._exitcode(0.0),
        )
        self._ctl.close()
        self._proc = None

    def _exitcode(self, wait_s: float) -> int | None:
        """The process's exit status (negative: the signal that ended it), waiting at most ``wait_s``."""
        assert self._proc is not None
        with contextlib.suppress(subprocess.TimeoutExpired):
            self._proc.wait(wait_s)
        return self._proc.returncode

    def _end_process(self, timeout_s: float) -> None:
        if self._exitcode(timeout_s) is None:  # it ignores SIGTERM (the controller stops it), so: SIGKILL
            self.log.warning("opcua_server_killed", after_s=timeout_s)
            assert self._proc is not None
            self._proc.kill()
            self._exitcode(5.0)
