"""Transports with one interface: publish bytes on a key, receive them from a subscription queue.

* :class:`InProcessTransport` - a hub shared by the agents of one process (unit tests, in-memory runs).
* :class:`ZenohTransport` - Eclipse Zenoh.  Defaults keep a run on this machine: peer mode,
  explicit ``tcp/127.0.0.1:PORT`` endpoints, multicast scouting off.  ``connect``/``listen``
  endpoints, client mode towards a router, or a full Zenoh JSON5 config file serve
  multi-machine deployments (TLS and user/password authentication live in that file).

Design rules for Zenoh: subscriber callbacks only enqueue (blocking there stalls delivery);
sessions are opened in the process that uses them (never inherited through fork); close()
undeclares first and runs under a watchdog; a caller waits for every peer's liveliness token
before the first publication (earlier ones are lost while peers discover each other).

Keys, namespaced by run: ``voltzone/<run>/step``, ``voltzone/<run>/zone/<z>/boundary``,
``voltzone/<run>/zone/<z>/decision``, ``voltzone/<run>/zone/<z>/heartbeat``, and the
liveliness tokens ``voltzone/<run>/alive/<name>``.
"""

from __future__ import annotations

import fnmatch
import json
import queue
import re
import socket
import threading
import time
from dataclasses import dataclass
from typing import Protocol

from voltzone.errors import InputError

ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/\S+$")
"""the form of a Zenoh endpoint, e.g. ``tcp/127.0.0.1:7447``"""


def free_loopback_port() -> int:
    """A TCP port on 127.0.0.1 that is free now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def key(run: str, *parts: object) -> str:
    return "/".join(["voltzone", run, *map(str, parts)])


class Subscription(Protocol):
    queue: queue.Queue

    def close(self) -> None: ...


class Transport(Protocol):
    def publish(self, key: str, data: bytes) -> None: ...

    def subscribe(self, pattern: str) -> Subscription: ...

    def wait(self, timeout_s: float) -> None:
        """Block until a message arrives on one of this transport's subscriptions (it may have been
        taken already), or for ``timeout_s``: an idle agent waits here instead of sleeping."""
        ...

    def declare_alive(self, name: str, run: str) -> None: ...

    def alive(self, run: str) -> set[str]: ...

    def watch_alive(self, run: str) -> AliveSet: ...

    def close(self) -> None: ...


def _matches(pattern: str, k: str) -> bool:
    """Zenoh-style: ``*`` one chunk, ``**`` any number of chunks."""
    return fnmatch.fnmatchcase(k, pattern.replace("**", "\0").replace("*", "[!/]*").replace("\0", "*"))


@dataclass
class _QueueSubscription:
    queue: queue.Queue
    pattern: str
    hub: InProcessHub | None = None
    arrived: threading.Event | None = None
    """set after every delivery (the owning transport's :meth:`wait`)"""

    def close(self) -> None:
        if self.hub is not None:
            self.hub.remove(self)


class AliveSet:
    """The names whose liveliness token is visible, kept current by the transport (thread-safe)."""

    def __init__(self) -> None:
        self._names: set[str] = set()
        self._lock = threading.Lock()
        self.close_hook = None

    def names(self) -> set[str]:
        with self._lock:
            return set(self._names)

    def _put(self, name: str) -> None:
        with self._lock:
            self._names.add(name)

    def _delete(self, name: str) -> None:
        with self._lock:
            self._names.discard(name)

    def close(self) -> None:
        if self.close_hook is not None:
            self.close_hook()


class _HubAliveSet(AliveSet):
    def __init__(self, transport: InProcessTransport, run: str) -> None:
        super().__init__()
        self.transport, self.run = transport, run

    def names(self) -> set[str]:
        return self.transport.alive(self.run)


class InProcessHub:
    """Shared message switch of the in-process transports."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.subs: list[_QueueSubscription] = []
        self.tokens: set[str] = set()

    def remove(self, sub: _QueueSubscription) -> None:
        with self.lock:
            if sub in self.subs:
                self.subs.remove(sub)

    def deliver(self, k: str, data: bytes) -> None:
        with self.lock:
            targets = [s for s in self.subs if _matches(s.pattern, k)]
        for s in targets:
            s.queue.put((k, data))
            if s.arrived is not None:
                s.arrived.set()


def _wait(arrived: threading.Event, timeout_s: float) -> None:
    # cleared before the caller drains its queues: a message after the drain sets it again
    arrived.wait(timeout_s)
    arrived.clear()


class InProcessTransport:
    lossless = True
    """every message published reaches every subscription (nothing to repeat)"""

    def __init__(self, hub: InProcessHub) -> None:
        self.hub = hub
        self.my_tokens: set[str] = set()
        self.arrived = threading.Event()

    def publish(self, key: str, data: bytes) -> None:
        self.hub.deliver(key, data)

    def wait(self, timeout_s: float) -> None:
        _wait(self.arrived, timeout_s)

    def subscribe(self, pattern: str) -> _QueueSubscription:
        sub = _QueueSubscription(queue.Queue(), pattern, self.hub, self.arrived)
        with self.hub.lock:
            self.hub.subs.append(sub)
        return sub

    def declare_alive(self, name: str, run: str) -> None:
        token = key(run, "alive", name)
        self.my_tokens.add(token)
        with self.hub.lock:
            self.hub.tokens.add(token)

    def alive(self, run: str) -> set[str]:
        prefix = key(run, "alive", "")
        with self.hub.lock:
            return {t[len(prefix):] for t in self.hub.tokens if t.startswith(prefix)}

    def watch_alive(self, run: str) -> AliveSet:
        return _HubAliveSet(self, run)

    def close(self) -> None:
        with self.hub.lock:
            self.hub.tokens -= self.my_tokens


@dataclass(frozen=True)
class ZenohSettings:
    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: str | None = None
    """a full Zenoh JSON5 config (multi-machine: routers, TLS, authentication); overrides the rest"""
    multicast_scouting: bool = False
    tls: dict | None = None
    """Zenoh's ``transport/link/tls`` section (mutual TLS: :meth:`voltzone.bus.pki.Credentials.tls`);
    every endpoint must then be ``tls/...``"""
    access_control: dict | None = None
    """Zenoh's ``access_control`` section (:func:`voltzone.bus.access.access_control`)"""

    def check(self) -> None:
        """Refuse endpoints that are not Zenoh endpoints, or not TLS ones where TLS is on."""
        for option, ends in (("--listen", self.listen), ("--connect", self.connect)):
            for e in ends:
                if not ENDPOINT.match(e):
                    raise InputError(option, option[2:], e, "not a Zenoh endpoint such as tcp/127.0.0.1:7447")
                if self.tls is not None and not e.startswith("tls/"):
                    raise InputError(option, option[2:], e, "with --pki every endpoint is tls/HOST:PORT")

    def config(self):
        """The Zenoh config of a session."""
        import zenoh

        if self.config_file:
            return zenoh.Config.from_file(self.config_file)
        conf = zenoh.Config()
        conf.insert_json5("mode", f'"{self.mode}"')
        conf.insert_json5("scouting/multicast/enabled", "true" if self.multicast_scouting else "false")
        if self.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.tls is not None:
            conf.insert_json5("transport/link/tls", json.dumps(self.tls))
        if self.access_control is not None:
            conf.insert_json5("access_control", json.dumps(self.access_control))
        return conf


def open_session(settings: ZenohSettings):
    """A Zenoh session; a session that cannot open (a client that reaches no router, an endpoint that
    cannot be bound) is a one-line :class:`~voltzone.errors.InputError`."""
    import zenoh

    settings.check()
    try:
        return zenoh.open(settings.config())
    except zenoh.ZError as exc:
        ends = ", ".join(settings.connect or settings.listen) or "(none)"
        reason = str(exc).split(" at /")[0].strip()
        raise InputError("zenoh", "endpoints", ends, f"cannot open the session: {reason}") from None


class _ZenohSubscription:
    def __init__(self, session, pattern: str, arrived: threading.Event) -> None:
        self.queue: queue.Queue = queue.Queue()
        q = self.queue

        def on_sample(sample) -> None:  # only enqueue: never block Zenoh's thread
            q.put((str(sample.key_expr), sample.payload.to_bytes()))
            arrived.set()

        self._sub = session.declare_subscriber(pattern, on_sample)

    def close(self) -> None:
        self._sub.undeclare()


class ZenohTransport:
    def __init__(self, settings: ZenohSettings) -> None:
        self.session = open_session(settings)
        self.publishers: dict[str, object] = {}
        self.subs: list[_ZenohSubscription] = []
        self.tokens: list[object] = []
        self.arrived = threading.Event()

    def publish(self, key: str, data: bytes) -> None:
        pub = self.publishers.get(key)
        if pub is None:
            pub = self.publishers[key] = self.session.declare_publisher(key)
        pub.put(data)

    def wait(self, timeout_s: float) -> None:
        _wait(self.arrived, timeout_s)

    def subscribe(self, pattern: str) -> _ZenohSubscription:
        sub = _ZenohSubscription(self.session, pattern, self.arrived)
        self.subs.append(sub)
        return sub

    def declare_alive(self, name: str, run: str) -> None:
        self.tokens.append(self.session.liveliness().declare_token(key(run, "alive", name)))

    def alive(self, run: str) -> set[str]:
        prefix = key(run, "alive", "")
        out = set()
        for reply in self.session.liveliness().get(key(run, "alive", "**"), timeout=1.0):
            if reply.ok is not None:
                out.add(str(reply.ok.key_expr)[len(prefix):])
        return out

    def connected(self) -> int:
        """How many Zenoh peers and routers this session is connected to now."""
        info = self.session.info
        return len(list(info.peers_zid())) + len(list(info.routers_zid()))

    def watch_alive(self, run: str) -> AliveSet:
        """Liveliness changes of ``run`` as they happen (tokens already declared included)."""
        import zenoh

        watched = AliveSet()
        prefix = key(run, "alive", "")

        def on_sample(sample) -> None:  # only bookkeeping in the callback: never block Zenoh's thread
            name = str(sample.key_expr)[len(prefix):]
            (watched._put if sample.kind == zenoh.SampleKind.PUT else watched._delete)(name)

        sub = self.session.liveliness().declare_subscriber(key(run, "alive", "**"), on_sample, history=True)
        self.tokens.append(sub)
        watched.close_hook = sub.undeclare
        return watched

    def close(self, timeout_s: float = 5.0) -> None:
        """Undeclare everything, then close the session under a watchdog thread."""
        for item in [*self.subs, *self.tokens, *self.publishers.values()]:
            try:
                (item.close if isinstance(item, _ZenohSubscription) else item.undeclare)()
            except Exception:  # noqa: BLE001 - a dead peer must not keep us from closing
                pass
        closer = threading.Thread(target=self.session.close, daemon=True)
        closer.start()
        closer.join(timeout_s)


def wait_alive(transport: Transport, run: str, names: set[str], timeout_s: float) -> set[str]:
    """Wait until every name's liveliness token is visible; return the ones still missing."""
    deadline = time.monotonic() + timeout_s
    while True:
        missing = names - transport.alive(run)
        if not missing or time.monotonic() > deadline:
            return missing
        time.sleep(0.05)
