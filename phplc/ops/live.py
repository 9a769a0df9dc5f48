"""The live view: a Foxglove WebSocket server publishing /scan, /events, /stats and /log as they are recorded.

Foxglove's WebSocket protocol shows a running process in the same panels as a log, so the shipped layout works on
a live connection unchanged: the channels are the recorder's (``phplc.log.schemas``, one schema owner) and every
message is the record the recorder gets, as the bytes it writes to the file. The server is foxglove-sdk's (the
extra ``phplc[live]``), imported only when ``[live] enabled``.

The scan never waits for a client. With recording on, its part is nothing beyond the recorder's append: the
recorder's writer thread hands the bytes it has just encoded for the file to :meth:`LiveServer.write`
(``Recorder.on_encoded``), so one encoding serves both and the live bytes are the file's. Without a recorder (or
once it has failed) the scan calls :meth:`LiveServer.write` with the message object. Either way that is a set
lookup and, when a client is subscribed to the topic, an append to a bounded deque; a publisher thread (encoding
objects with the recorder's ``encode_json``) hands each message to the SDK, whose server sends it from its own
threads (a slow client loses the oldest of its own backlog, 1024 messages,
inside the SDK). A full deque drops the message and counts it: ``/stats`` ``live_dropped`` and the metric
``phplc_live_dropped``.

Parameters (Foxglove's Parameters panel): ``setpoint``, ``mode``, ``acid_valve_manual`` and ``base_valve_manual``
read what is in force; with ``[live] writable = true`` a change goes through the operator interface's validation
(``phplc.ops.operator.check_request``, all of one request or nothing) and is posted to the scan with an
``operator_write`` event (``source = "live"``); values in force are pushed to subscribed clients when they change
(checked every 0.25 s by the publisher). The protocol authenticates no one: writable needs a trusted network
or an SSH tunnel (docs/foxglove.md, "Live view").
"""

from __future__ import annotations

import collections
import json
import math
import threading
import time
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, Final, cast

import structlog

from ..config import Config
from ..control.safety import Mode
from ..engine.clock import ConfigMismatch
from ..engine.scan import Recorder
from ..log.recorder import Channel, encode_json
from ..log.schemas import channels as log_channels
from ..log.topics import STATS_TOPIC
from .operator import REQUEST_AUTO, REQUEST_MANUAL, REQUEST_RESET, RequestRefused, check_request, post_request

if TYPE_CHECKING:
    import foxglove
    from foxglove.websocket import ChannelView, Client, ServerListener, WebSocketServer

    from ..engine.scan import ScanEngine

__all__ = ["INSTALL_HINT", "LiveParameters", "LiveServer", "LiveTee", "require_sdk", "start_live"]

INSTALL_HINT: Final = "the live view needs foxglove-sdk, which is not installed: pip install phplc[live]"
_POLL_S: Final = 0.01  # the publisher's idle poll: the live view's added latency, at most
_STOP_DRAIN_S: Final = 2.0
_PARAMS_EVERY_S: Final = 0.25  # how often subscribed parameters are checked for a change
#: Mode parameter values a client may set, and the operator interface's request codes they stand for.
_MODE_REQUESTS: Final = {"auto": REQUEST_AUTO, "manual": REQUEST_MANUAL, "reset": REQUEST_RESET}
_FLOAT_PARAMS: Final = ("setpoint", "acid_valve_manual", "base_valve_manual")

_log = structlog.get_logger("phplc.live")


def require_sdk() -> None:
    """Raise ``ConfigMismatch`` naming the install command when foxglove-sdk is missing."""
    try:
        import foxglove  # noqa: F401
    except ImportError as exc:
        raise ConfigMismatch(f"live.enabled: {INSTALL_HINT}") from exc


class LiveServer:
    """A Foxglove WebSocket server for a fixed set of JSON channels, fed through a bounded hand-off.

    ``write`` may be called from any thread and never blocks; the message object must not be mutated afterwards
    (as with ``Recorder.write``). A payload that is already ``bytes`` is published as it is (``replay --live``
    publishes a log's messages verbatim).
    """

    def __init__(
        self,
        channels: Sequence[Channel],
        *,
        host: str = "127.0.0.1",
        port: int = 8765,
        queue_size: int = 4096,
        name: str = "phplc",
        parameters: LiveParameters | None = None,
    ) -> None:
        self.channels = tuple(channels)
        self.host = host
        self.port = port
        self.name = name
        self.parameters = parameters
        self._index = {c.topic: i for i, c in enumerate(self.channels)}
        self._queue: collections.deque[tuple[int, int, Mapping[str, Any] | bytes]] = collections.deque()
        self._queue_size = queue_size
        self._subscribers: collections.Counter[str] = collections.Counter()
        self._live: frozenset[str] = frozenset()  # topics with a subscriber: the scan's one test
        self._sub_lock = threading.Lock()
        self._drop_lock = threading.Lock()
        self._dropped = 0
        self.published = 0
        self.encode_errors = 0
        self._client_subs: collections.Counter[int] = collections.Counter()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: WebSocketServer | None = None
        self._fox: list[foxglove.Channel] = []
        self._context: foxglove.Context | None = None
        self.param_subscribers = 0  # parameter names some client subscribed to (Foxglove's Parameters panel)
        self._pushed: dict[str, Any] = {}

    # -- the hot path ----------------------------------------------------------------------------------------------
    def write(self, topic: str, log_time_ns: int, message: Mapping[str, Any] | bytes) -> bool:
        """Hand one message to the publisher if a client is subscribed to ``topic``; False if not (or dropped)."""
        if topic not in self._live:
            return False
        if len(self._queue) < self._queue_size and not self._stop.is_set():
            self._queue.append((self._index[topic], log_time_ns, message))
            return True
        with self._drop_lock:
            self._dropped += 1
        return False

    @property
    def dropped(self) -> int:
        """Messages for a subscribed topic that the hand-off had no room for (or came after stop)."""
        return self._dropped

    @property
    def queued(self) -> int:
        """Messages waiting for the publisher thread."""
        return len(self._queue)

    @property
    def subscribed(self) -> frozenset[str]:
        return self._live

    @property
    def clients(self) -> int:
        """Clients subscribed to at least one channel."""
        return sum(1 for n in self._client_subs.values() if n > 0)

    # -- lifecycle -------------------------------------------------------------------------------------------------
    def start(self) -> int:
        """Bind and serve; returns the bound port. A bind failure raises ``OSError``."""
        import foxglove
        from foxglove.websocket import Capability

        # Our own context: nothing else in the process logs to these channels or this server. Kept: the SDK's
        # channels stop reaching the server once their context is garbage.
        context = self._context = foxglove.Context()
        self._fox = [
            foxglove.Channel(
                c.topic,
                schema=foxglove.Schema(
                    name=c.schema_name,
                    encoding="jsonschema",
                    data=json.dumps(c.schema, separators=(",", ":")).encode(),
                ),
                message_encoding="json",
                context=context,
            )
            for c in self.channels
        ]
        capabilities = [Capability.Time]
        if self.parameters is not None:
            capabilities.append(Capability.Parameters)
        try:
            self._server = foxglove.start_server(
                name=self.name,
                host=self.host,
                port=self.port,
                capabilities=capabilities,
                server_listener=cast("ServerListener", _Listener(self)),
                context=context,
            )
        except RuntimeError as exc:  # the SDK's FoxgloveError, e.g. "Failed to bind port"
            for channel in self._fox:
                channel.close()
            self._fox, self._context = [], None
            raise OSError(f"live view on {self.host}:{self.port}: {exc}") from exc
        self.port = self._server.port
        self._thread = threading.Thread(target=self._run, name="phplc-live", daemon=True)
        self._thread.start()
        return self.port

    def stop(self) -> None:
        """Publish what is queued (at most ~2 s), then close the server. Never raises."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(_STOP_DRAIN_S + 1.0)
            self._thread = None
        server, self._server = self._server, None
        if server is not None:
            try:
                server.stop()
            except Exception as exc:  # shutdown must finish
                _log.error("live_stop_failed", error=str(exc))
        for channel in self._fox:
            channel.close()
        self._fox = []
        self._context = None

    def status(self, message: str, *, warning: bool = True) -> None:
        """A status line to every connected client (Foxglove shows it in its problems list)."""
        from foxglove.websocket import StatusLevel

        server = self._server
        if server is not None:
            server.publish_status(message, StatusLevel.Warning if warning else StatusLevel.Info)

    # -- the publisher thread --------------------------------------------------------------------------------------
    def _run(self) -> None:
        queue, channels, server = self._queue, self._fox, self._server
        assert server is not None
        deadline: float | None = None
        next_params = 0.0
        while True:
            if self.param_subscribers and time.monotonic() >= next_params:
                next_params = time.monotonic() + _PARAMS_EVERY_S
                self._push_parameters(server)
            last = None
            while queue:
                index, log_time, message = queue.popleft()
                try:
                    data = message if type(message) is bytes else encode_json(message)  # type: ignore[arg-type]
                except (TypeError, ValueError, OverflowError, RecursionError):
                    self.encode_errors += 1
                    continue
                channels[index].log(data, log_time=log_time)
                self.published += 1
                last = log_time
            if last is not None:
                server.broadcast_time(last)  # Capability.Time: the app's clock follows the published log time
            if self._stop.is_set():
                if not queue:
                    return
                deadline = deadline or time.monotonic() + _STOP_DRAIN_S
                if time.monotonic() > deadline:
                    with self._drop_lock:
                        self._dropped += len(queue)
                    queue.clear()
                    return
                continue
            self._stop.wait(_POLL_S)

    def _push_parameters(self, server: WebSocketServer) -> None:
        """Parameter values to subscribed clients when they changed (the mode, the setpoint target, the outputs)."""
        params = self.parameters
        if params is None:
            return
        values = params.values()
        if values and values != self._pushed:
            self._pushed = values
            server.publish_parameter_values(params.get([]))

    # -- the listener's part -------------------------------------------------------------------------------------
    def _subscribe(self, client: int, topic: str, delta: int) -> None:
        with self._sub_lock:
            self._subscribers[topic] += delta
            self._client_subs[client] += delta
            self._live = frozenset(t for t, n in self._subscribers.items() if n > 0)


class _Listener:
    """foxglove-sdk's ``ServerListener``: subscriptions, and the parameters when there are any."""

    def __init__(self, server: LiveServer) -> None:
        self.server = server

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        self.server._subscribe(client.id, channel.topic, +1)

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        self.server._subscribe(client.id, channel.topic, -1)

    def on_parameters_subscribe(self, param_names: list[str]) -> None:
        self.server.param_subscribers += len(param_names)

    def on_parameters_unsubscribe(self, param_names: list[str]) -> None:
        self.server.param_subscribers = max(0, self.server.param_subscribers - len(param_names))

    def on_client_advertise(self, client: Client, channel: object) -> None:
        return None  # no ClientPublish capability: never called, present for the protocol

    def on_client_unadvertise(self, client: Client, client_channel_id: int) -> None:
        return None

    def on_message_data(self, client: Client, client_channel_id: int, data: bytes) -> None:
        return None

    def on_connection_graph_subscribe(self) -> None:
        return None

    def on_connection_graph_unsubscribe(self) -> None:
        return None

    def on_get_parameters(
        self, client: Client, param_names: list[str], request_id: str | None = None
    ) -> list[foxglove.Parameter]:
        params = self.server.parameters
        return [] if params is None else params.get(param_names)

    def on_set_parameters(
        self, client: Client, parameters: list[foxglove.Parameter], request_id: str | None = None
    ) -> list[foxglove.Parameter]:
        params = self.server.parameters
        if params is None:
            return []
        from foxglove import Parameter

        requested = {p.name: p.get_value() for p in parameters}
        reason = params.set(requested, client=client.id)
        values = params.values()
        if reason is None:  # accepted: the answer is the request, which the next scan puts in force
            values.update(requested)
        else:
            self.server.status(f"phplc refused the parameter change: {reason}")
        return [Parameter(k, value=v) for k, v in values.items()]


class LiveParameters:
    """The operator door of the live view: setpoint, mode and the manual outputs as Foxglove parameters."""

    NAMES: Final = ("setpoint", "mode", *_FLOAT_PARAMS[1:])

    def __init__(self, cfg: Config, engine: ScanEngine, *, writable: bool) -> None:
        self.cfg = cfg
        self.engine = engine
        self.writable = writable
        self.accepted = 0
        self.refused = 0

    def values(self) -> dict[str, Any]:
        """What is in force, from the last scan (empty before the first)."""
        rec = self.engine.last_record
        if rec is None:
            return {}
        return {
            "setpoint": float(rec["sp_target"]),
            "mode": str(rec["mode"]),
            "acid_valve_manual": float(rec["acid_valve"]),
            "base_valve_manual": float(rec["base_valve"]),
        }

    def get(self, names: Sequence[str]) -> list[foxglove.Parameter]:
        from foxglove import Parameter

        values = self.values()
        return [Parameter(k, value=v) for k, v in values.items() if not names or k in names]

    def set(self, requested: Mapping[str, Any], *, client: int = 0) -> str | None:
        """Validate and post one request of parameter values; None if accepted, else the reason it was refused."""
        try:
            new = self._decide(requested)
        except RequestRefused as exc:
            self.refused += 1
            _log.warning("live_write_refused", client=client, request=_loggable(requested), reason=exc.reason)
            return exc.reason
        rec = self.engine.last_record
        assert rec is not None  # _decide refuses before the first scan
        post_request(self.engine, new, rec, via="live")
        self.accepted += 1
        return None

    def _decide(self, requested: Mapping[str, Any]) -> dict[str, float]:
        def refuse(reason: str) -> RequestRefused:
            return RequestRefused(reason)

        if not self.writable:
            raise refuse("live.writable is false: the live view is read-only")
        rec = self.engine.last_record
        if rec is None:
            raise refuse("no scan yet")
        new: dict[str, float] = {}
        for name, value in requested.items():
            if name == "mode":
                if not isinstance(value, str) or value not in _MODE_REQUESTS:
                    raise refuse(f"mode {value!r}: one of {', '.join(_MODE_REQUESTS)}")
                new["mode_request"] = float(_MODE_REQUESTS[value])
            elif name in _FLOAT_PARAMS:
                if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
                    raise refuse(f"{name} {value!r}: a finite number")
                new[name] = float(value)
            else:
                raise refuse(f"no parameter {name!r} (there are {', '.join(self.NAMES)})")
        if not new:
            raise refuse("no value given")
        check_request(self.cfg, new, Mode(rec["mode"]))
        return new


def _loggable(values: Mapping[str, Any]) -> dict[str, str]:
    return {str(k): repr(v)[:40] for k, v in values.items()}


class LiveTee:
    """The engine's recorder when the live view is on: every message to the recorder (if any) and to the live view.

    With a recorder, the live view gets each message from the recorder's writer thread, as the bytes it has just
    encoded for the file (``Recorder.on_encoded``): one encoding for both, and the live bytes are the file's. Without
    one, or once it has failed, the tee hands the live view the message object and the publisher encodes it with the
    same ``encode_json``. ``/stats`` gets the live view's drop count (``live_dropped``) on its way to both.
    """

    def __init__(self, recorder: Recorder | None, live: LiveServer) -> None:
        self.recorder = recorder
        self.live = live
        self._direct = recorder is None or not hasattr(recorder, "on_encoded")
        if not self._direct:
            recorder.on_encoded = live.write  # type: ignore[union-attr]

    def write(self, topic: str, log_time_ns: int, message: Mapping[str, Any]) -> bool:
        if topic == STATS_TOPIC:
            message = {**message, "live_dropped": self.live.dropped}
        recorder = self.recorder
        if recorder is None:
            self.live.write(topic, log_time_ns, message)
            return True
        if self._direct or getattr(recorder, "failed", None) is not None:
            self.live.write(topic, log_time_ns, message)
        return recorder.write(topic, log_time_ns, message)

    def poll_failure(self) -> str | None:
        return self.recorder.poll_failure() if self.recorder is not None else None

    @property
    def dropped(self) -> int:
        """The recorder's drops (``record_dropped``); the live view's are ``live.dropped``."""
        return self.recorder.dropped if self.recorder is not None else 0


def start_live(cfg: Config, engine: ScanEngine) -> LiveServer:
    """Serve ``engine``'s messages live (``[live]``) and put the tee in front of its recorder; returns the server."""
    require_sdk()
    live_cfg = cfg.live
    params = LiveParameters(cfg, engine, writable=live_cfg.writable)
    server = LiveServer(
        log_channels(cfg),
        host=live_cfg.host,
        port=live_cfg.port,
        queue_size=live_cfg.queue_size,
        name=f"phplc {cfg.plant.name}",
        parameters=params,
    )
    server.start()
    engine.recorder = LiveTee(engine.recorder, server)
    return server
