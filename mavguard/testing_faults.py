"""Faults on the link, for tests and ``bench/fuzz.py``: an in-path UDP relay, a fuzzer, a
GCS that flies through a vehicle reboot, and the checks a faulted flight is judged by.

The parts are the modules of ``mavguard.faults`` (``fuzz``: the datagrams and their
sender; ``relay``: the fault relay and its handle; ``gcs``: ``FaultGcs``;
``recordings``: ``check_recordings``; ``stack``: ``start_fault_stack``).  This module
flies the paper's circle with fuzz into both sides of the guard (``fuzz_flight``) and
judges it (``check_fuzz``); the names of ``__all__`` are importable from here.

The relay is a process (``python -m mavguard.testing_faults relay``)::

    client (vehicle or GCS) --udp--> relay (a: udpin) ... relay (b) --udp--> guard

(``mavguard/faults/relay.py`` says what it does).  Everything is loopback; every process
is stopped by pid (``RelayProcess.stop``).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Callable, Optional

from .faults.fuzz import FUZZ_SYSIDS, fuzz_datagrams, udp_queues
from .faults.gcs import FaultGcs, MissionClock, mission_samples, telemetry_rate_min
from .faults.recordings import check_recordings
from .faults.relay import RelayProcess, relay_main, start_relay
from .faults.stack import FaultStack, circle_scenario, start_fault_stack

__all__ = ["FUZZ_SYSIDS", "fuzz_datagrams", "RelayProcess", "start_relay", "udp_queues", "MissionClock",
           "FaultGcs", "mission_samples", "check_recordings", "telemetry_rate_min", "relay_main",
           "circle_scenario", "FaultStack", "start_fault_stack", "fuzz_flight", "check_fuzz"]


def _quiet(relay: RelayProcess, key: str, quiet: float = 0.3, timeout: float = 5.0) -> None:
    """Wait (bounded) until the relay's ``key`` direction has received nothing for ``quiet`` s."""
    deadline = time.monotonic() + timeout
    last, since = None, time.monotonic()
    while time.monotonic() < deadline:
        n = relay.control()[key]["rx"]
        if n != last:
            last, since = n, time.monotonic()
        elif time.monotonic() - since >= quiet:
            return
        time.sleep(0.05)


def _missing(sent: list, got: list, after: float = -math.inf) -> list:
    """The frames of ``sent`` ([t, "msgid:digest"]) from ``after`` on that are not in ``got``."""
    from collections import Counter

    have = Counter(d for _, d in got)
    out = []
    for t, d in sent:
        if t < after:
            continue
        if have[d] > 0:
            have[d] -= 1
        else:
            out.append([round(t - after, 3), d])
    return out


def _delay_spread(samples: list, w0, w1, speed: float) -> Optional[float]:
    """max - min of (receive wall - vehicle time / speed) over the samples received during
    the fuzz: how much later than the earliest one the latest sample arrived [s]."""
    if w1 is None:
        return None
    d = [s[3] - s[0] / speed for s in samples if w0 <= s[3] <= w1]
    return round(max(d) - min(d), 4) if d else None


def fuzz_flight(work: Path, n: int, seed: int = 1, *, mode: str = "compensate", record: bool = True,
                readback: bool = True,
                queue_limit: int = 64 * 1024, max_seconds: float = 600.0, speed: float = 1.0,
                log: Callable[[str], None] = lambda s: None) -> dict:
    """The paper's circle through GCS -> relay -> guard -> relay -> vehicle while each
    relay sends ``n`` fuzz datagrams (``fuzz_datagrams``, seeds ``seed`` and ``seed`` + 1)
    into the guard from the guard's trusted peer on its side.  Returns the figures: the
    fuzz rates, the GCS's lowest telemetry rate during the fuzz (1 s windows), the trusted
    frames each way and how many of them did not arrive, the guard's health and the
    kernel's drops on every socket of the path."""
    work = Path(work)
    st = start_fault_stack(work, speed=speed, mode=mode, duration=max_seconds + 60.0, gcs_relay=True,
                           account=True, absorb=True, seed=seed, record=record)
    out: dict = {"n_per_side": n, "seed": seed, "mode": mode, "record": record}
    g = st.guard
    ports = [g.port, g.vehicle_port, st.relay.port, st.relay.b_port, st.gcs_relay.port, st.gcs_relay.b_port]
    state = {"started": None, "done": None, "next_poll": 0.0, "results": {}}
    relays = {"gcs": st.gcs_relay, "vehicle": st.relay}

    def hook(t: float) -> bool:
        now = time.monotonic()
        if state["started"] is None and t >= st.t0 + 1.0:
            for k, (side, r) in enumerate(relays.items()):
                r.control({"fuzz": {"n": n, "seed": seed + k, "side": side, "watch": ports,
                                    "queue_limit": queue_limit, "max_seconds": max_seconds,
                                    "out": str(work / f"fuzz-{side}.json")}})
            state["started"] = now
            state["t_started"] = t
            log(f"fuzz started at flight time {t:.2f} s: {n} datagrams into each side")
        elif state["started"] is not None and state["done"] is None and now >= state["next_poll"]:
            state["next_poll"] = now + 0.5
            for side, r in relays.items():
                f = r.control().get("fuzz", {})
                if f.get("state") == "done":
                    state["results"][side] = f
            if len(state["results"]) == 2:
                state["done"] = now
                state["t_done"] = t
                log(f"fuzz done after {now - state['started']:.1f} s wall")
        return state["done"] is not None and now - state["done"] >= 2.0

    gcs = FaultGcs(st.gcs_url, speed_hint=speed)
    try:
        try:
            flight = gcs.fly_with(st.lead_in.at, st.t0 + max_seconds + 30.0, hook,
                                  timeout=max_seconds + 120.0)
        finally:
            gcs.close()
        queues_end = udp_queues(ports)
        guard_alive = st.guard.alive()
        # the tail: nothing more from the vehicle, then let what is on its way arrive
        _quiet(st.relay, "b2a")
        st.vehicle_finals.append(st.vehicle.stop())
        st.vehicle = None
        _quiet(st.gcs_relay, "b2a")
        queues_end = udp_queues(ports) or queues_end
    finally:
        final = st.stop()
    summary = final["guards"][0] if final["guards"] else None
    dumps = {side: json.loads((work / f"relay-{side}.json").read_text()) for side in ("gcs", "vehicle")}
    gcs_sent, veh_got = dumps["gcs"]["a2b"], dumps["vehicle"]["b2a"]
    veh_sent, gcs_got = dumps["vehicle"]["a2b"], dumps["gcs"]["b2a"]
    # the vehicle talks before the GCS does: until the guard has a GCS it has nowhere to send
    gcs_known = gcs_sent[0][0] + 0.1 if gcs_sent else math.inf
    miss_up, miss_down = _missing(gcs_sent, veh_got), _missing(veh_sent, gcs_got, gcs_known)
    samples = flight.samples
    w0, w1 = state["started"], state["done"]
    fz = {side: r.get("result", {}) for side, r in state["results"].items()}
    g = st.guards[0][0]
    out.update({
        "fuzz": fz,
        "fuzz_wall_s": None if w1 is None else round(w1 - w0, 2),
        "telemetry_hz_min": None if w1 is None else telemetry_rate_min(samples, w0, w1),
        "telemetry_samples_during": None if w1 is None else sum(1 for s in samples if w0 <= s[3] <= w1),
        "trusted_frames": {"gcs_to_vehicle": len(gcs_sent),
                           "vehicle_to_gcs": sum(1 for t, _ in veh_sent if t >= gcs_known)},
        "trusted_frames_during_fuzz": {"gcs_to_vehicle": sum(1 for t, _ in gcs_sent if w0 <= t <= (w1 or w0)),
                                       "vehicle_to_gcs": sum(1 for t, _ in veh_sent if w0 <= t <= (w1 or w0))},
        "missing": {"gcs_to_vehicle": len(miss_up), "vehicle_to_gcs": len(miss_down)},
        "missing_frames": {"gcs_to_vehicle": miss_up[:20], "vehicle_to_gcs": miss_down[:20]},
        "guard_alive_at_end": guard_alive,
        "guard_returncode": g.proc.returncode,
        "guard_traceback": "Traceback" in g.stderr_text(),
        "stage_errors": None if summary is None else summary["guard"]["stage_errors"],
        "guard_health": None if summary is None else {k: v for k, v in summary["guard"].items()
                                                      if not isinstance(v, (dict, list))},
        "telemetry_delay_spread_s": _delay_spread(samples, w0, w1, speed),
        "flags": None if summary is None else summary["flags"],
        "kernel_drops": {p: q[1] for p, q in queues_end.items()},
        "guard_frames": None if summary is None else {k: v for k, v in summary["frames"].items()
                                                      if not isinstance(v, dict)},
        "link_dropped": None if summary is None else summary.get("link", {}).get("dropped"),
        "relays": {k: final.get(k, {}).get("counters") if final.get(k) else None for k in ("relay", "gcs_relay")},
    })
    if record and summary is not None:
        mcap, tlog = st.guards[0][1], st.guards[0][2]
        out["recording_sizes"] = {"mcap_bytes": mcap.stat().st_size, "tlog_bytes": tlog.stat().st_size,
                                  "mcap_messages": summary["recording"]["mcap"]["messages"],
                                  "tlog_records": summary["recording"]["tlog"]["records"]}
        if readback:
            out["recordings"] = check_recordings(mcap, tlog, summary)
    out["_stack"] = st
    out["_samples"] = samples
    return out


def check_fuzz(res: dict) -> None:
    """The fuzz's acceptance (tests/proxy/test_fuzz_flight.py and bench/fuzz.py): every
    datagram sent, no crash, the GCS's telemetry >= 45 Hz in every second of the fuzz,
    every valid frame of the trusted peers forwarded, no kernel drop, no flag."""
    n = res["n_per_side"]
    for side in ("gcs", "vehicle"):
        f = res["fuzz"].get(side, {})
        assert f.get("sent") == n and f.get("errors") == 0, (side, f)
    assert res["guard_alive_at_end"] and res["guard_returncode"] == 0 and not res["guard_traceback"]
    assert res["stage_errors"] == 0
    assert res["telemetry_hz_min"] is not None and res["telemetry_hz_min"] >= 45.0, res["telemetry_hz_min"]
    assert res["missing"] == {"gcs_to_vehicle": 0, "vehicle_to_gcs": 0}, res["missing_frames"]
    assert min(res["trusted_frames_during_fuzz"].values()) > 100, res["trusted_frames_during_fuzz"]
    assert not any(res["kernel_drops"].values()), res["kernel_drops"]
    assert [f for f in res["flags"] if f["flag"] != 0] == [], res["flags"]


if __name__ == "__main__":
    sys.exit(relay_main(sys.argv[1:]))
