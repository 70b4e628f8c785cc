"""End to end through the real stack: scripted GCS or MAVSDK -> mavguard -> attacker -> mock vehicle.

Every process is started on free loopback ports by the shipped fixtures
(``mavguard.testing``) and stopped by them.  Run with ``-s`` to see the figures:

    python -m pytest tests/proxy/test_e2e.py -q -s
"""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest
from mcap.reader import make_reader
from pymavlink import mavutil

from mavguard.recording import iter_mcap_records
from mavguard.testing import fly_scenario, start_stack

pytestmark = pytest.mark.slow

SPEED = 5.0
# The paper's sequences (Section 6): attack first, AUD added; AUD first, attack added.
EXPECTED = {"paper-bias": [0, 1, 3], "paper-hybrid": [0, 1, 3],
            "paper-aud-bias": [0, 2, 3], "paper-aud-hybrid": [0, 2, 3]}


@pytest.fixture(scope="module")
def flights(tmp_path_factory):
    """Each (scenario, mode, autopilot) flown once per module; the stack is stopped after it."""
    cache = {}

    def fly(scenario, mode, autopilot="px4", record=True, **kw):
        key = (scenario, mode, autopilot)
        if key not in cache:
            d = tmp_path_factory.mktemp(f"{scenario}-{mode}-{autopilot}")
            t0 = time.monotonic()
            # the hybrid attack needs ~115 m/s^2 of correction, more than an autopilot takes as
            # acceleration feed-forward (the mock refuses > 100): the position-offset fallback
            delivery = "offset" if "hybrid" in scenario else None
            st = start_stack(scenario=scenario, speed=SPEED, mode=mode, autopilot=autopilot, work_dir=d,
                             delivery=delivery, record=d / "g.mcap" if record else None,
                             tlog=d / "g.tlog" if record else None, **kw)
            try:
                res = fly_scenario(st)
            finally:
                st.stop()
            res["wall"] = time.monotonic() - t0
            res["dir"] = d
            res["vehicle_final"] = st.final.get("vehicle")
            cache[key] = res
        return cache[key]

    return fly


def _first(flags, pred, after):
    return next((f["t"] for f in flags if pred(f["flag"]) and f["t"] >= after), None)


def _report(res) -> str:
    m = res["metrics"]
    ph = "  ".join(f"{p['from'] - res['t0']:g}-{p['to'] - res['t0']:g}s: {p['mae_p']:.4f}" for p in m["phases"])
    fl = ", ".join(f"{f['tau']:.2f}s:{f['flag']}{'c' if f['compensated'] else ''}" for f in res["flags"])
    return (f"{res['scenario']} {res['mode']} ({res['autopilot']}, speed {res['speed']:g}, {res['wall']:.1f} s wall): "
            f"flags [{fl}]; Y_p {m['mae_p']:.4f} m, G_p {m['std_p']:.4f} m ({ph})")


@pytest.mark.parametrize("scenario", list(EXPECTED))
def test_paper_scenarios_flags_and_detection(flights, scenario):
    res = flights(scenario, "compensate")
    print("\n" + _report(res))
    assert res["sequence"] == EXPECTED[scenario]
    assert res["detection"]["false_flags_before_first_event"] == 0
    attack_onset = res["onset"]
    aud_onset = min(m for m in res["marks"] if m != attack_onset)
    flags = res["flags"]
    # the attack is flagged (1 or 3) within 1 s of its onset, the AUD (2 or 3) within 1 s of its own
    t_attack = _first(flags, lambda f: f in (1, 3), attack_onset)
    assert t_attack is not None and t_attack - attack_onset <= 1.0
    if aud_onset < attack_onset:
        t_aud = _first(flags, lambda f: f in (2, 3), aud_onset)
        assert t_aud is not None and t_aud - aud_onset <= 1.0
    assert not [f for f in flags if f["t"] < min(res["marks"]) and f["flag"] != 0]
    c = res["vehicle_final"]["counters"]
    assert c["setpoints_rejected"] == 0, "the vehicle refused setpoints"
    assert res["guard"]["guard"]["stage_errors"] == 0  # a stage that raised is skipped live: none may


def test_paper_bias_compensation_against_monitoring(flights):
    """Upsilon_p from onset: >= 1 m unguarded, the in-process figure (+ 2 cm) guarded, and
    <= 5 cm while the attack acts alone (5-15 s; the AUD from 15 s is not an attack and the
    estimator does not cancel it, in process either)."""
    from mavguard import paths
    from mavguard.config import GuardConfig
    from mavguard.estimation.gains import load_gains
    from mavguard.sim import guard_for, run_arm
    from sitl_mock.scenario import load_scenario

    mon = flights("paper-bias", "monitor")
    comp = flights("paper-bias", "compensate", record=True)
    print("\n" + _report(mon) + "\n" + _report(comp))
    sc = load_scenario("paper-bias")
    cfg = guard_for(sc, GuardConfig.load(str(paths.shipped(paths.DEFAULT_GUARD))), False, None)
    lock = run_arm(sc, cfg, load_gains(str(paths.shipped(paths.DEFAULT_GAINS))), "ismsc")
    print(f"in process (mavguard sim, rigid body, 50 Hz): Y_p {lock.mae_p:.4f} m, phases "
          + "  ".join(f"{p['from']:g}-{p['to']:g}s: {p['mae_p']:.4f}" for p in lock.phases))
    assert mon["metrics"]["mae_p"] >= 1.0
    assert comp["metrics"]["phases"][0]["mae_p"] <= 0.05
    assert comp["metrics"]["mae_p"] <= lock.mae_p + 0.02
    assert mon["sequence"] == [0, 1, 3]


def test_recordings_of_a_flight_open_with_pymavlink_and_mcap(flights):
    comp = flights("paper-bias", "compensate", record=True)
    g = comp["guard"]
    d = comp["dir"]
    # tlog: pymavlink's own reader returns every frame that was written
    conn = mavutil.mavlink_connection(str(d / "g.tlog"), dialect="ardupilotmega")
    n, links = 0, {}
    while True:
        m = conn.recv_match()
        if m is None:
            break
        if m.get_type() == "BAD_DATA":
            raise AssertionError(f"pymavlink could not read record {n}")
        n += 1
        links[m._link] = links.get(m._link, 0) + 1
    fr = g["frames"]
    assert n == g["recording"]["tlog"]["records"]
    assert links.get(0, 0) == fr["frames_vehicle_to_gcs"]
    assert links.get(1, 0) == fr["setpoints_rewritten"]
    assert links.get(3, 0) == fr["frames_gcs_to_vehicle"] + fr["guard_frames_to_vehicle"]
    assert links.get(2, 0) == fr["guard_frames_to_gcs"]
    # MCAP: the mcap library's reader; messages = raw frames + decoded records
    with open(d / "g.mcap", "rb") as f:
        reader = make_reader(f)
        total = sum(1 for _ in reader.iter_messages())
        stats = reader.get_summary().statistics
    rec = g["recording"]["mcap"]
    raw = sum(v for k, v in rec["counts"].items() if k.startswith("/mavlink/"))
    assert raw == (fr["frames_gcs_to_vehicle"] + fr["frames_vehicle_to_gcs"] + fr["setpoints_rewritten"]
                   + fr["guard_frames_to_vehicle"] + fr["guard_frames_to_gcs"])
    assert total == stats.message_count == rec["messages"]
    print(f"\ntlog: {n} records (links {dict(sorted(links.items()))}); MCAP: {total} messages = {raw} frames "
          f"+ {total - raw} decoded records")
    flags = [p for _, _, p in iter_mcap_records(d / "g.mcap", ["/guard/flag"])]
    assert {p["flag"] for p in flags} >= {0, 1, 3}


def test_ardupilot_face_guided(flights):
    res = flights("paper-bias", "compensate", "ardupilot")
    print("\n" + _report(res))
    assert res["sequence"] == [0, 1, 3]
    assert res["detection"]["delay"] <= 1.0
    assert res["metrics"]["phases"][0]["mae_p"] <= 0.05
    req = res["guard"]["vehicles"]["1"]["rate_requests"]
    assert req >= 1 and res["guard"]["vehicles"]["1"]["telemetry_rate_hz"] == pytest.approx(50.0, rel=0.05)


# --------------------------------------------------------------------------------------
# MAVSDK-Python flies the offboard circle through the guard and the attacker
# --------------------------------------------------------------------------------------

MAVSDK_SPEED = 2.0
MAVSDK_END = 15.0  # paper time: the attack acts alone from 5 s to 15 s


async def mavsdk_circle(url: str, lead, t_end: float) -> dict:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.offboard import AccelerationNed, OffboardAsync, PositionNedYaw, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    out = {"statustext": []}
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as mavsdk:
        await mavsdk.add_any_connection(url)
        system = await asyncio.wait_for(mavsdk.first_autopilot(20.0), 30.0)
        assert system is not None, "MAVSDK did not discover the vehicle through the guard"
        tel, offboard = TelemetryAsync(system), OffboardAsync(system)
        clock = {"t": None, "wall": None}

        async def watch_clock():
            async for e in tel.subscribe_attitude_euler():
                clock["t"], clock["wall"] = e.timestamp_us * 1e-6, time.monotonic()

        async def watch_text():
            async for s in tel.subscribe_status_text():
                out["statustext"].append((clock["t"], s.text))

        tasks = [asyncio.create_task(watch_clock()), asyncio.create_task(watch_text())]
        deadline = time.monotonic() + 30
        while clock["t"] is None:
            assert time.monotonic() < deadline, "MAVSDK gave no ATTITUDE through the guard in 30 s"
            await asyncio.sleep(0.01)

        def now():
            return clock["t"] + (time.monotonic() - clock["wall"]) * MAVSDK_SPEED

        def setpoint(t):
            p, v, a = lead.at(t)
            return PositionNedYaw(*p, 0.0), VelocityNedYaw(*v, 0.0), AccelerationNed(*a)

        await offboard.set_position_velocity_acceleration_ned(*setpoint(now()))
        await offboard.start()
        while (t := now()) < t_end:
            await offboard.set_position_velocity_acceleration_ned(*setpoint(t))
            await asyncio.sleep(0.02)
        out["offboard_active"] = await offboard.is_active()
        for task in tasks:
            task.cancel()
    return out


@pytest.mark.parametrize("mode", ["monitor", "compensate"])
def test_mavsdk_offboard_circle_through_guard_and_attacker(mode, mavguard_stack, tmp_path):
    try:
        import mavsdk  # noqa: F401
    except ImportError as exc:
        pytest.fail(f"mavsdk cannot be imported ({exc}); pip install 'mavsdk>=4.1' (the test extra)",
                    pytrace=False)
    st = mavguard_stack(scenario="paper-bias", speed=MAVSDK_SPEED, mode=mode, work_dir=tmp_path,
                        record=tmp_path / "m.mcap")
    t0w = time.monotonic()
    try:
        out = asyncio.run(mavsdk_circle(st.mavsdk_url, st.lead_in, st.t0 + MAVSDK_END))
    finally:
        final = st.stop()
    wall = time.monotonic() - t0w
    g = final["guard"]
    onset = st.onset
    res = [(doc["t_vehicle"], doc["e_p"]) for _, _, doc in iter_mcap_records(tmp_path / "m.mcap", ["/guard/residuals"])]
    err = np.array([math.hypot(*e) for t, e in res if onset <= t <= st.t0 + MAVSDK_END])
    flags = g["flags"]
    t_attack = _first(flags, lambda f: f in (1, 3), onset)
    texts = [t for _, t in out["statustext"] if t.startswith("mavguard")]
    print(f"\nMAVSDK {mode} (speed {MAVSDK_SPEED:g}, {wall:.1f} s wall): attack flagged "
          f"{None if t_attack is None else round(t_attack - onset, 2)} s after onset; Y_p from onset "
          f"{err.mean():.4f} m, G_p {err.std(ddof=1):.4f} m (|p - p_d| against the setpoints MAVSDK sent); "
          f"guard STATUSTEXT seen by MAVSDK: {texts}")
    assert out["offboard_active"]
    assert t_attack is not None and t_attack - onset <= 1.0
    assert any("ATTACK" in t or "attack" in t for t in texts), "MAVSDK did not receive the guard's alert"
    if mode == "monitor":
        assert err.mean() >= 1.0
    else:
        assert err.mean() <= 0.05


KEY_HEX = "42" * 32


def test_signed_link_guard_verifies_telemetry_and_resigns_its_rewrites(mavguard_stack, tmp_path):
    """MAVLink 2 signing end to end: the vehicle signs and accepts only signed frames; the
    GCS signs; the attacker here has the key too (the worst case), so only the guard's
    estimate stands between it and the vehicle: the guard verifies the telemetry it
    estimates on, re-signs the setpoints it rewrites, signs its own frames."""
    st = mavguard_stack(scenario="paper-bias", speed=SPEED, mode="compensate", work_dir=tmp_path,
                        signing_key=KEY_HEX, attacker_kwargs={"signing_key": KEY_HEX})
    st.scenario.duration = 12.0
    res = fly_scenario(st, gcs_kwargs={"signing_key": bytes.fromhex(KEY_HEX)})
    v = res["guard"]["vehicles"]["1"]
    c = st.final["vehicle"]["counters"]
    print(f"\nsigned link: flags {[(f['tau'], f['flag']) for f in res['flags']]}, Y_p 5-12 s "
          f"{res['metrics']['mae_p']:.4f} m; vehicle: {c['setpoints']} setpoints accepted, unsigned "
          f"{c['unsigned']}, bad signature {c['bad_signature']}; guard: {v['rewritten']} rewritten, "
          f"unverified telemetry {v['unverified_telemetry']}")
    assert res["sequence"] == [0, 1]
    assert v["unverified_telemetry"] == 0 and v["rewritten"] > 100 and v["fail_open"] is None
    assert c["unsigned"] == 0 and c["bad_signature"] == 0 and c["setpoints_rejected"] == 0
    assert res["metrics"]["mae_p"] <= 0.05
