"""Live view: the guard's decoded channels over the Foxglove WebSocket protocol (``--foxglove``).

``mavguard proxy --foxglove [HOST:]PORT`` serves, while it runs, the JSON channels that
``--record`` writes to MCAP (``recording/schemas.py``): the same topics, schema names,
JSON schemas and documents -- ``/guard/state``, ``/guard/reference``,
``/guard/forwarded``, ``/guard/flag``, ``/guard/estimate``, ``/guard/residuals``,
``/guard/status``, ``/guard/events`` -- so a Foxglove layout made on a recording works on
the live guard and back (docs/foxglove-layout.json).  Each message's log time is the
MCAP's (the guard-clock wall time of the sample), and its document carries ``t_vehicle``
and ``sysid``.  The raw frame channels (``/mavlink/...``, an encoding Foxglove does not
decode) and ``/guard/garbage`` are recording-only.

The server is the ``foxglove-sdk`` package's (imported only with the option; it speaks
the protocol as ``foxglove.sdk.v1``, the renamed ``foxglove.websocket.v1``).  It runs
off the forwarding thread twice over: the hooks here only build the document and
append it to a bounded queue (no lock, no wake-up, no JSON); a thread of this stage
drains the queue every ``interval`` wall seconds, serialises and hands each message to
the SDK, whose own threads do the networking.  A full queue (a stalled viewer thread)
drops the newest document and counts it; with no client subscribed to a channel its
documents are counted and not serialised.  The counters are in every ``/guard/status``
(``liveview``) and in the summary line.
"""

from __future__ import annotations

import json
import threading
from collections import deque
from typing import Optional

from mavguard.recording.jsonenc import dumps
from mavguard.recording.schemas import SCHEMA_NAMES, SCHEMAS

from .clock import us_of
from . import channels

__all__ = ["LiveViewStage", "LiveViewError", "TOPICS", "parse_address", "DEFAULT_HOST"]

#: the channels served: every decoded MCAP channel but the recording-only /guard/garbage
TOPICS = tuple(t for t in SCHEMAS if t != "/guard/garbage")
DEFAULT_HOST = "127.0.0.1"


class LiveViewError(ValueError):
    """A bad ``--foxglove`` address, or the server could not listen."""


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` (``8765``, ``0.0.0.0:8765``, ``[::1]:8765``; port 0: a free one)."""
    s = str(text).strip()
    host, sep, port = s.rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    elif host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if sep and not host:
        raise LiveViewError(f"--foxglove {text!r}: no host before ':' (HOST:PORT or PORT)")
    if ":" in host and not (s.startswith("[")):
        raise LiveViewError(f"--foxglove {text!r}: an IPv6 host goes in brackets, [::1]:8765")
    try:
        p = int(port)
    except ValueError:
        raise LiveViewError(f"--foxglove {text!r}: the port must be a number 0..65535 ([HOST:]PORT)") from None
    if not 0 <= p <= 65535:
        raise LiveViewError(f"--foxglove {text!r}: the port must be 0..65535")
    return host, p


class LiveViewStage:
    """Serve the decoded channels on a Foxglove WebSocket server at ``host:port``."""

    def __init__(self, host: str, port: int, estimators=None, *, max_queue: int = 4096,
                 interval: float = 0.02, name: str = "mavguard"):
        try:
            import foxglove  # only with --foxglove: every other start pays nothing for it
        except ImportError as exc:  # pragma: no cover - a dependency of mavguard
            raise LiveViewError(f"--foxglove needs the foxglove-sdk package (pip install foxglove-sdk): {exc}") from None
        self.estimators = estimators  # detect.Estimators: the flag channel says the engine's mode
        self.guard = None
        self.interval = float(interval)
        self.max_queue = int(max_queue)
        self._ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=name, host=host, port=port, context=self._ctx)
        except Exception as exc:  # noqa: BLE001 - the SDK raises RuntimeError(FoxgloveError ...)
            text = str(exc).replace("FoxgloveError: ", "")
            raise LiveViewError(f"--foxglove {host}:{port}: cannot listen: {text}") from None
        self.host, self.port = host, int(self.server.port)
        self.channels = {}
        try:
            for topic in TOPICS:
                schema = foxglove.Schema(name=SCHEMA_NAMES[topic], encoding="jsonschema",
                                         data=json.dumps(SCHEMAS[topic]).encode())
                self.channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="json",
                                                        context=self._ctx)
        except BaseException:
            self.server.stop()
            raise
        self._q: deque = deque()
        self.counts = {t: 0 for t in TOPICS}  # documents handed to the SDK, per topic
        self.queued = 0
        self.dropped = 0  # the queue was full
        self.unsubscribed = 0  # no client subscribed to the channel: not serialised
        self.errors = 0
        self.max_depth = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="mavguard-liveview", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def attach(self, guard) -> None:
        self.guard = guard

    # -- the guard's thread: build the document, queue it ----------------------------
    def _put(self, topic: str, doc: dict, t_ns: Optional[int]) -> None:
        q = self._q
        if len(q) >= self.max_queue:
            self.dropped += 1
            return
        q.append((topic, doc, t_ns))
        self.queued += 1

    @staticmethod
    def _ns(wall: float) -> int:
        return us_of(wall) * 1000

    def state(self, v, msg, wall: float) -> None:
        doc, t = channels.state(v, msg)
        self._put("/guard/state", channels.with_time(doc, t), self._ns(wall))

    def reference(self, v, sp, ref, wall: float) -> None:
        doc, t = channels.reference(v, sp, ref, wall)
        self._put("/guard/reference", channels.with_time(doc, t), self._ns(wall))

    def forwarded(self, v, sp, wall: float) -> None:
        doc, t = channels.forwarded(v, sp, wall)
        self._put("/guard/forwarded", channels.with_time(doc, t), self._ns(wall))

    def estimate(self, v, out, smp) -> None:
        now = self.guard.clock()
        t_ns = self._ns(now)
        docs, t = channels.estimate(v, out, smp, now, None if self.estimators is None else self.estimators.get(v.sysid))
        for topic, doc in docs:
            self._put(topic, channels.with_time(doc, t), t_ns)

    def status(self, doc: dict) -> None:
        # the counters ride in the status document itself (this stage runs before the record
        # stage, so /guard/status in the MCAP has them too); the live copy is a snapshot
        doc["liveview"] = self.document()
        self._put("/guard/status", dict(doc), None)

    def event(self, ev: dict) -> None:
        doc, t = channels.event(ev)
        self._put("/guard/events", channels.with_time(doc, t), None)

    # -- the stage's thread: serialise, hand to the SDK --------------------------------
    def _drain(self) -> None:
        q = self._q
        depth = len(q)
        if depth > self.max_depth:
            self.max_depth = depth
        channels, counts = self.channels, self.counts
        while q:
            topic, doc, t_ns = q.popleft()
            ch = channels[topic]
            try:
                if not ch.has_sinks():
                    self.unsubscribed += 1
                    continue
                ch.log(dumps(doc), log_time=t_ns)
                counts[topic] += 1
            except Exception:  # noqa: BLE001 - the view must never take the guard down
                self.errors += 1

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self._drain()
        self._drain()

    # -- reporting, shutdown -----------------------------------------------------------
    def document(self) -> dict:
        return {"url": self.url, "sent": sum(self.counts.values()), "queued": self.queued,
                "dropped": self.dropped, "unsubscribed": self.unsubscribed, "errors": self.errors,
                "max_queue_depth": self.max_depth, "counts": dict(self.counts)}

    def done(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        try:
            self.server.stop()
        except Exception:  # noqa: BLE001 - shutting down anyway
            pass
