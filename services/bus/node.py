"""A process's attachment to the bus: publishers, one inbox, liveliness, bad-message counting.

Two ways in. ``subscribe``: zenoh callbacks run on a zenoh thread and compete for the GIL, so
they only decode and push ``(kind, msg, recv_ns, key)`` into one thread-safe inbox; the
process's main loop does the work (the channel, the cloud, control messages).
``subscribe_callback``: the handler runs right on the callback thread (the edge's step, the
world's intent collection), sparing a thread hand-over per message on the critical path.
Either way undecodable or wrong-version messages are counted in ``bad_messages`` and dropped.
"""
from __future__ import annotations

import queue
import threading
import time

import zenoh

from . import schemas
from .keys import Keys
from .session import BLOCK


# A final report is sent again this often until the launcher's receipt comes, for at most FINAL_ACK_S.
FINAL_RESEND_S = 0.5
FINAL_ACK_S = 5.0


class Node:
    def __init__(self, session: "zenoh.Session", keys: Keys, role: str, raw_tap=None):
        self.session = session
        self.keys = keys
        self.role = role
        self.inbox: "queue.Queue[tuple[str, dict, int, str]]" = queue.Queue()
        self.bad_messages = 0
        self.received = 0
        self.handler_errors = 0
        self.last_error: str | None = None
        self._pubs: dict[str, "zenoh.Publisher"] = {}
        self._subs = []
        self._alive: set[str] = set()
        self._alive_lock = threading.Lock()
        self._alive_events: "queue.Queue[tuple[str, bool]]" = queue.Queue()
        self._token = None
        self._raw_tap = raw_tap

    # ------------------------------------------------------------ publishing
    def declare(self, *keys: str) -> None:
        """Declare publishers up front (before announcing), so the first step does not pay for
        the declaration round trips."""
        for key in keys:
            if key not in self._pubs:
                self._pubs[key] = self.session.declare_publisher(key, congestion_control=BLOCK)

    def publish(self, key: str, kind: str, **fields) -> int:
        return self.publish_raw(key, schemas.encode(kind, **fields))

    def publish_raw(self, key: str, data: bytes) -> int:
        """Publish already-encoded bytes (encode a whole fan-out first, then send it in one go)."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self.session.declare_publisher(key, congestion_control=BLOCK)
            self._pubs[key] = pub
        pub.put(data)
        return len(data)

    def publish_final(self, source: str, wait_s: float = FINAL_ACK_S, **fields) -> bool:
        """The process's final report on the run's metrics key, sent again every
        :data:`FINAL_RESEND_S` until the launcher acknowledges it (``keys.final_ack``), at most
        ``wait_s``. A put made just before the session closes can be lost: one edge's report of
        64 did not reach the launcher in a 1,000-step soak, and only it holds that edge's counts.
        The receipt's subscriber is declared before the first put, so it reaches the router
        first. True if acknowledged."""
        got = threading.Event()
        sub = self.session.declare_subscriber(self.keys.final_ack(source), lambda sample: got.set())
        try:
            data = schemas.encode(schemas.Kind.METRICS, t=-1, source=source, final=True, **fields)
            deadline = time.monotonic() + wait_s
            while True:
                self.publish_raw(self.keys.metrics, data)
                left = deadline - time.monotonic()
                if got.wait(max(0.0, min(FINAL_RESEND_S, left))) or left <= FINAL_RESEND_S:
                    return got.is_set()
        finally:
            try:
                sub.undeclare()
            except Exception:
                pass

    # ------------------------------------------------------------ receiving
    def _decode(self, sample) -> dict | None:
        """The sample's message, or None for a bad one (counted in ``bad_messages``)."""
        try:
            msg = schemas.decode(sample.payload.to_bytes())
        except schemas.WireError:
            self.bad_messages += 1
            return None
        self.received += 1
        return msg

    def subscribe(self, key: str) -> None:
        def on_sample(sample, _inbox=self.inbox):
            now = time.time_ns()
            msg = self._decode(sample)
            if msg is not None:
                msg["_bus_ns"] = router_ns(sample, now)
                _inbox.put((msg["k"], msg, now, str(sample.key_expr)))

        self._subs.append(self.session.declare_subscriber(key, on_sample))

    def subscribe_callback(self, key: str, handler) -> None:
        """Decode on zenoh's callback thread and call ``handler(kind, msg, recv_ns)`` right there.

        For the step's critical path: handing every message to the main thread costs one more
        thread wake-up per message, which on a loaded 2-core box is most of a fan-out's latency.
        The handler must be quick and thread-safe. An exception in it is counted in
        ``handler_errors`` (the last one kept in ``last_error``) and the message is dropped."""
        def on_sample(sample):
            now = time.time_ns()
            msg = self._decode(sample)
            if msg is None:
                return
            msg["_bus_ns"] = router_ns(sample, now)
            try:
                handler(msg["k"], msg, now)
            except Exception as e:  # never let one message kill the subscriber
                self.handler_errors += 1
                self.last_error = f"{type(e).__name__}: {e}"

        self._subs.append(self.session.declare_subscriber(key, on_sample))

    def get(self, timeout: float | None) -> tuple[str, dict, int, str] | None:
        try:
            return self.inbox.get(timeout=timeout) if timeout is None or timeout > 0 else self.inbox.get_nowait()
        except queue.Empty:
            return None

    # ------------------------------------------------------------ liveliness
    def announce(self, name: str | None = None) -> None:
        """Say this process is ready for step 0 (a liveliness token). What its first step would
        otherwise import lazily is imported first (:func:`warm_lazy_imports`)."""
        warm_lazy_imports()
        self._token = self.session.liveliness().declare_token(self.keys.alive(name or self.role))

    def watch_alive(self) -> None:
        prefix = self.keys.alive("")

        def on_token(sample):
            name = str(sample.key_expr)[len(prefix):]
            up = sample.kind == zenoh.SampleKind.PUT
            with self._alive_lock:
                (self._alive.add if up else self._alive.discard)(name)
            self._alive_events.put((name, up))

        self._subs.append(self.session.liveliness().declare_subscriber(self.keys.alive_all, on_token, history=True))

    def alive(self) -> set[str]:
        with self._alive_lock:
            return set(self._alive)

    def alive_events(self) -> list[tuple[str, bool]]:
        out = []
        while True:
            try:
                out.append(self._alive_events.get_nowait())
            except queue.Empty:
                return out

    def wait_alive(self, names: set[str], timeout: float) -> set[str]:
        """Block until every name is alive; returns the missing ones on timeout."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            missing = names - self.alive()
            if not missing:
                return set()
            time.sleep(0.01)
        return names - self.alive()

    def close(self) -> None:
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:
                pass
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:
                pass
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:
                pass
        self._subs.clear()
        self._pubs.clear()


def warm_lazy_imports() -> None:
    """Import what NumPy imports only on first use, before a process announces itself.

    ``np.unique`` imports ``numpy.ma`` on its first call (NumPy 2.x: 15-50 ms of CPU). An edge
    first calls it in its step-0 d2d fan-out, so with 64 edges on two cores step 0 carried about
    a second of import work, charged to its deadlines: step 0 was late in every soak.
    (tests/test_hidden_states.py: an edge's first step imports no module.)"""
    import numpy.ma  # noqa: F401


def router_ns(sample, recv_ns: int) -> int:
    """When the router passed ``sample`` on (its zenoh timestamp, stamped by the router on this
    host's clock), else ``recv_ns``. Time dilation charges a message's bus transport from its
    send to this stamp: the wait of the receiving process for a core after it (a shared host's
    contention, which a robot with its own CPU does not have) is not transport."""
    ts = sample.timestamp
    if ts is None:
        return recv_ns
    try:
        stamp = int(ts.get_time_as_ntp64().as_nanos())
    except Exception:  # (an unreadable stamp: the receive time, as without one)
        return recv_ns
    return min(stamp, recv_ns)
