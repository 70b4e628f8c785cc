"""Ground-station gotos (SET_POSITION_TARGET_GLOBAL_INT) through the real stack.

A pymavlink script (what MAVProxy's ``guided``, QGroundControl's "go to location" and
DroneKit's ``simple_goto`` send: one SET_POSITION_TARGET_GLOBAL_INT per target,
GLOBAL_RELATIVE_ALT_INT, position only) flies an ArduPilot GUIDED vehicle through the
guard and the in-path attacker, which shifts lat_int / lon_int by a bias of a few
metres.  The vehicle is the ArduPilot face flying the paper's vehicle (plant "paper"):
the guard's model of the stock ArduCopter controller is being reworked, and these
tests are about the setpoint forms, not that model.

    python -m pytest tests/proxy/test_e2e_goto.py -q -s
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from pymavlink import mavutil

from mavguard.recording import iter_mcap_records
from mavguard.testing import replay_against_live, start_stack, transitions
from sitl_mock.location import ardupilot_offset, ardupilot_vector_from_origin_ne

pytestmark = pytest.mark.slow

SPEED = 5.0
BIAS = (2.0, 1.5, 0.0)  # NED m: the attacker's shift, 2.5 m on the ground
ALT = 5.0  # m above home
LEGS = ((3.0, 0.0), (3.0, 3.0), (0.0, 3.0))  # north, east of the origin
LEG_S = 8.0  # vehicle seconds per leg
T_FIRST = 4.0  # vehicle time of the first goto (the guard has the origin and its warm-up by then)


class Gcs:
    """A pymavlink ground station: heartbeats, the vehicle clock, the origin, gotos."""

    def __init__(self, url: str):
        self.m = mavutil.mavlink_connection(url, source_system=255, source_component=190, dialect="ardupilotmega")
        self.t = None  # vehicle time of the newest LOCAL_POSITION_NED
        self.p = None
        self.origin = None
        self.texts = []
        self._hb = 0.0

    def pump(self, timeout: float = 0.05) -> None:
        now = time.monotonic()
        if now - self._hb >= 1.0:
            self._hb = now
            self.m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        end = now + timeout
        while True:
            msg = self.m.recv_match(blocking=True, timeout=max(0.0, end - time.monotonic()))
            if msg is None:
                return
            kind = msg.get_type()
            if kind == "LOCAL_POSITION_NED" and msg.get_srcSystem() == 1:
                self.t, self.p = msg.time_boot_ms / 1000.0, (msg.x, msg.y, msg.z)
            elif kind == "GPS_GLOBAL_ORIGIN":
                self.origin = (msg.latitude, msg.longitude)
            elif kind == "STATUSTEXT":
                self.texts.append((self.t, msg.text))

    def wait_until(self, t_vehicle: float, deadline_s: float = 60.0) -> None:
        end = time.monotonic() + deadline_s
        while self.t is None or self.t < t_vehicle:
            assert time.monotonic() < end, f"vehicle time {t_vehicle} not reached (at {self.t})"
            self.pump()

    def ask_origin(self) -> tuple:
        end = time.monotonic() + 20.0
        while self.origin is None:
            assert time.monotonic() < end, "no GPS_GLOBAL_ORIGIN"
            self.m.mav.command_long_send(1, 1, 512, 0, 49, 0, 0, 0, 0, 0, 0)
            self.pump(0.3)
        return self.origin

    def goto(self, lat: int, lon: int, alt: float) -> None:
        self.m.mav.set_position_target_global_int_send(
            0, 1, 1, mavutil.mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 0xDF8, lat, lon, alt,
            0, 0, 0, 0, 0, 0, 0, 0)

    def close(self) -> None:
        self.m.close()


def _fly(tmp_path, mode: str, onset: float, legs, leg_s: float = LEG_S, record=None, tlog=None) -> dict:
    st = start_stack(scenario=None, autopilot="ardupilot", speed=SPEED, mode=mode, t0=0.0, work_dir=tmp_path,
                     record=record, tlog=tlog,
                     attack={"kind": "step", "magnitude": list(BIAS), "onset": onset},
                     vehicle_kwargs={"airborne": True, "initial_position": (0.0, 0.0, -ALT), "plant": "paper"})
    gcs = None
    out = {"ends": [], "goals": [], "sent": []}
    try:
        gcs = Gcs(st.gcs_url)
        gcs.wait_until(1.0)
        o_lat, o_lon = gcs.ask_origin()
        for k, (n, e) in enumerate(legs):
            t_send = T_FIRST + k * leg_s
            gcs.wait_until(t_send)
            lat, lon = ardupilot_offset(o_lat, o_lon, n, e)
            gcs.goto(lat, lon, ALT)
            out["sent"].append(gcs.t)
            gn, ge = ardupilot_vector_from_origin_ne(o_lat, o_lon, lat, lon)  # where ArduPilot flies
            out["goals"].append((gn, ge, -ALT))
            gcs.wait_until(t_send + leg_s - 0.05)
            out["ends"].append(gcs.p)
        out["texts"] = gcs.texts
    finally:
        if gcs is not None:
            gcs.close()
        out["final"] = st.stop()
    out["flags"] = out["final"]["guard"]["flags"]
    return out


def _miss(end, goal) -> float:
    return math.dist(end, goal)


@pytest.mark.parametrize("mode", ["monitor", "compensate"])
def test_three_leg_guided_route_with_global_int_gotos(mode, tmp_path):
    t_leg2 = T_FIRST + LEG_S
    res = _fly(tmp_path, mode, onset=t_leg2 - 0.1, legs=LEGS)
    flags = res["flags"]
    misses = [_miss(e, g) for e, g in zip(res["ends"], res["goals"])]
    first = next((f["t"] for f in flags if f["flag"] in (1, 3)), None)
    bias = math.hypot(*BIAS)
    print(f"\n{mode}: goto sent at {[round(t, 2) for t in res['sent']]} s; first attack flag "
          f"{None if first is None else round(first - res['sent'][1], 2)} s after the tampered goto; "
          f"misses per leg {[round(m, 3) for m in misses]} m (bias {bias:.2f} m); flags "
          f"{[(round(f['t'], 2), f['flag'], f['compensated']) for f in flags]}")
    assert not [f for f in flags if f["flag"] != 0 and f["t"] < res["sent"][1]], "a flag before the attack"
    assert first is not None and first - res["sent"][1] <= 1.5
    assert misses[0] <= 0.3
    if mode == "compensate":
        assert max(misses) <= 0.3
    else:
        for m in misses[1:]:
            assert m == pytest.approx(bias, abs=0.15)


def test_one_shot_goto_is_protected(tmp_path):
    """DroneKit's simple_goto sends once: the guard re-sends the corrected target itself.
    "Compensated": the correction in force reaches 90 % of the attack it cancels
    (|u_c| >= 0.9 kp |bias|, kp = 6 on the paper's vehicle)."""
    rec = tmp_path / "g.mcap"
    res = _fly(tmp_path, "compensate", onset=T_FIRST - 0.5, legs=((4.0, 2.0),), leg_s=12.0, record=rec,
               tlog=tmp_path / "g.tlog")
    flags = res["flags"]
    t_sent = res["sent"][0]
    need = 0.9 * 6.0 * math.hypot(*BIAS)
    comp = next((d["t_vehicle"] for _, _, d in iter_mcap_records(rec, ["/guard/estimate"])
                 if math.hypot(*d["u_c"]) >= need), None)
    first = next((f["t"] for f in flags if f["flag"] in (1, 3)), None)
    miss = _miss(res["ends"][0], res["goals"][0])
    v = res["final"]["guard"]["vehicles"]["1"]
    print(f"\none-shot: flagged {None if first is None else round(first - t_sent, 2)} s, compensated "
          f"{None if comp is None else round(comp - t_sent, 2)} s after the goto; miss {miss:.3f} m; "
          f"guard rewrote {v.get('rewritten')} GCS frames (the goto went before the flag) and re-sent the "
          f"corrected target itself; flags {[(round(f['t'], 2), f['flag'], f['compensated']) for f in flags]}")
    assert first is not None and first - t_sent <= 1.5
    assert comp is not None and comp - t_sent <= 2.0
    assert miss <= 0.3
    # the recording replays to the live guard's decisions: the global goto, the origin it is
    # converted with and the guard's own global refreshes are read from the files
    for which in ("g.mcap", "g.tlog"):
        r = replay_against_live(rec, tmp_path / which)
        assert len(r["live"]) > 100 and len(r["replay"]) == len(r["live"]), which
        assert transitions(r["replay"]) == transitions(r["live"]), which
        np.testing.assert_allclose(r["replay_F_hat"], r["live_F_hat"], rtol=1e-9, atol=1e-9, err_msg=which)
