"""The live view (``mavguard proxy --foxglove``): the MCAP's decoded channels over Foxglove's WebSocket.

The end-to-end test flies the paper's bias scenario at real time (50 Hz telemetry)
through the guard with ``--foxglove 127.0.0.1:0 --record``, connects a minimal
Foxglove WebSocket client (the ``websockets`` package; the protocol's JSON control
messages and binary message frames), subscribes to every advertised channel and
counts what arrives; then checks the documents against the MCAP the same guard wrote.
"""

from __future__ import annotations

import asyncio
import json
import re
import struct
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from mavguard.proxy.liveview import TOPICS, LiveViewError, LiveViewStage, parse_address
from mavguard.recording.schemas import REQUIRED, SCHEMA_NAMES

#: the SDK's name of the protocol first, then the protocol's original name
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
OP_MESSAGE_DATA = 0x01


@pytest.mark.parametrize("text, want", [
    ("8765", ("127.0.0.1", 8765)), ("0", ("127.0.0.1", 0)), ("0.0.0.0:9000", ("0.0.0.0", 9000)),
    ("localhost:1", ("localhost", 1)), ("[::1]:8765", ("::1", 8765)),
])
def test_addresses(text, want):
    assert parse_address(text) == want


@pytest.mark.parametrize("text", ["", "abc", "host:", ":8765", "1.2.3.4:65536", "::1:8765", "-1"])
def test_bad_addresses_say_what_is_wrong(text):
    with pytest.raises(LiveViewError, match="--foxglove"):
        parse_address(text)


def test_a_port_in_use_is_a_clear_error():
    first = LiveViewStage("127.0.0.1", 0)
    try:
        with pytest.raises(LiveViewError, match=f"127.0.0.1:{first.port}: cannot listen: .*in use"):
            LiveViewStage("127.0.0.1", first.port)
    finally:
        first.done()


def test_a_full_queue_drops_and_counts_and_never_blocks():
    live = LiveViewStage("127.0.0.1", 0, max_queue=2, interval=3600.0)  # its thread never drains
    try:
        live.attach(SimpleNamespace(clock=time.time))
        t0 = time.perf_counter()
        for k in range(5):
            live.event({"event": "warning", "severity": 4, "text": f"w{k}", "t_vehicle": None})
        assert time.perf_counter() - t0 < 0.05
        doc = {}
        live.status(doc)  # the counters ride in the status document
        assert doc["liveview"]["dropped"] == 3 and doc["liveview"]["queued"] == 2
        assert doc["liveview"]["url"] == live.url == f"ws://127.0.0.1:{live.port}"
    finally:
        live.done()
    assert live.unsubscribed == 2 and live.document()["sent"] == 0  # no client: not serialised


LAYOUT = Path(__file__).resolve().parents[2] / "docs" / "foxglove-layout.json"


def layout_paths() -> list[tuple[str, str]]:
    """(topic, first field) of every message path in docs/foxglove-layout.json."""
    doc = json.loads(LAYOUT.read_text())
    out = []
    for cfg in doc["configById"].values():
        values = [p["value"] for p in cfg.get("paths", [])] + [cfg[k] for k in ("path", "topicPath") if k in cfg]
        for v in values:
            m = re.fullmatch(r"(/[\w/]+)(\{[^}]*\})?(?:\.(\w+))?.*", v)
            assert m, v
            out.append((m.group(1), m.group(3)))
    return out


def test_the_layout_is_whole_and_names_served_topics():
    doc = json.loads(LAYOUT.read_text())

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(doc["layout"])) == sorted(doc["configById"])
    assert doc["globalVariables"]["sysid"] == 1  # the {sysid==$sysid} filters
    for topic, _ in layout_paths():
        assert topic in TOPICS


# --------------------------------------------------------------------------------------
# end to end
# --------------------------------------------------------------------------------------

async def _watch(url: str, window: float, deadline: float) -> dict:
    """Connect, subscribe to every advertised channel, count for ``window`` wall seconds from
    the first /guard/state message on; everything by ``deadline`` (monotonic)."""
    import websockets

    out = {"server_info": None, "channels": {}, "messages": {}, "log_times": {}, "docs": {},
           "subprotocol": None}

    async def recv():
        left = deadline - time.monotonic()
        if left <= 0:
            raise AssertionError("timed out waiting for the live view")
        return await asyncio.wait_for(ws.recv(), timeout=left)

    async with websockets.connect(url, subprotocols=SUBPROTOCOLS, proxy=None, open_timeout=10) as ws:
        out["subprotocol"] = ws.subprotocol
        subs = {}
        while set(out["channels"].values()) != set(TOPICS):
            m = await recv()
            if isinstance(m, bytes):
                continue
            d = json.loads(m)
            if d["op"] == "serverInfo":
                out["server_info"] = d
            elif d["op"] == "advertise":
                new = []
                for c in d["channels"]:
                    out["channels"][c["id"]] = c["topic"]
                    subs[len(subs) + 1] = c
                    new.append({"id": len(subs), "channelId": c["id"]})
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
        out["advertised"] = {c["topic"]: c for c in subs.values()}
        start = None
        while start is None or time.monotonic() - start < window:
            m = await recv()
            if not isinstance(m, bytes) or m[0] != OP_MESSAGE_DATA:
                continue
            _, sub_id, log_time = struct.unpack_from("<BIQ", m)
            topic = subs[sub_id]["topic"]
            if topic == "/guard/state" and start is None:
                start = time.monotonic()
            if start is None:
                continue
            out["messages"][topic] = out["messages"].get(topic, 0) + 1
            out["log_times"].setdefault(topic, []).append(log_time)
            out["docs"].setdefault(topic, json.loads(m[13:]))
        out["window"] = time.monotonic() - start
    return out


@pytest.mark.slow
def test_a_foxglove_client_gets_the_channels_live_at_the_telemetry_rate(mavguard_stack, tmp_path):
    from mavguard.recording import iter_mcap_records
    from mavguard.testing import fly_scenario

    mcap = tmp_path / "flight.mcap"
    stack = mavguard_stack(scenario="paper-bias", speed=1.0, mode="compensate", work_dir=tmp_path,
                           record=mcap, guard_args=["--foxglove", "127.0.0.1:0"])
    url = stack.guard.ready["foxglove"]
    assert url.startswith("ws://127.0.0.1:") and not url.endswith(":0")
    done = threading.Event()
    flown: dict = {}

    def fly():
        try:
            flown["result"] = fly_scenario(stack, stop_after=False, stop=done.is_set)
        except BaseException as exc:  # noqa: BLE001 - reported below
            flown["error"] = exc

    gcs = threading.Thread(target=fly, daemon=True)
    gcs.start()
    try:
        got = asyncio.run(_watch(url, window=5.0, deadline=time.monotonic() + 60.0))
    finally:
        done.set()
        gcs.join(timeout=30.0)
    assert not gcs.is_alive(), "the scripted GCS did not stop"
    assert "error" not in flown, flown.get("error")
    summary = stack.stop()["guard"]

    # every channel advertised, with the MCAP's schema
    assert got["subprotocol"] in SUBPROTOCOLS
    for topic in TOPICS:
        c = got["advertised"][topic]
        assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == ("json", SCHEMA_NAMES[topic], "jsonschema")
        assert json.loads(c["schema"])["title"] == SCHEMA_NAMES[topic]
    n, window = got["messages"], got["window"]
    rate = n["/guard/state"] / window
    span = (got["log_times"]["/guard/state"][-1] - got["log_times"]["/guard/state"][0]) / 1e9
    print(f"\nlive view over {window:.2f} s: " + ", ".join(f"{t} {k / window:.1f}/s" for t, k in sorted(n.items()))
          + f"; state log times span {span:.2f} s; guard: {summary['liveview']}")
    assert rate >= 40.0
    for topic in ("/guard/reference", "/guard/forwarded", "/guard/flag", "/guard/estimate", "/guard/residuals"):
        assert n.get(topic, 0) / window >= 20.0, topic
    assert n.get("/guard/status", 0) >= 3
    lv = summary["liveview"]
    assert lv["url"] == url and lv["dropped"] == 0 and lv["errors"] == 0
    assert lv["counts"]["/guard/state"] >= n["/guard/state"]

    # the documents are the MCAP's: the schema's required keys, the same keys, and the same
    # state messages (log time and document) as the recording
    recorded: dict = {}
    for topic, log_time, doc in iter_mcap_records(mcap):
        recorded.setdefault(topic, {})[log_time] = doc
    for topic, doc in got["docs"].items():
        assert REQUIRED[topic] <= set(doc), topic
        if topic != "/guard/status":
            assert "sysid" in doc, topic
            same = [r for r in recorded[topic].values() if topic != "/guard/events" or r["text"] == doc["text"]]
            assert same and set(doc) == set(same[0]), topic
    for topic, field in layout_paths():  # the layout plots fields the guard sends
        assert field is None or field in got["docs"][topic], (topic, field)
    states = recorded["/guard/state"]
    assert set(got["log_times"]["/guard/state"]) <= set(states)
    first = got["docs"]["/guard/state"]
    assert states[got["log_times"]["/guard/state"][0]] == first
    assert "liveview" in next(iter(recorded["/guard/status"].values()))
