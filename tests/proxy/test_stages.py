"""The stages driven without sockets: entries in, outbox / log lines / state out."""

import time

import numpy as np
import pytest

from mavguard.estimation.engine import Output
from mavguard.protocol import Frame, decode, mavlink_timestamp, sign_frame, signature_valid, split
from mavguard.proxy.alert import AlertStage, flag_severity
from mavguard.proxy.compensate import CompensateStage
from mavguard.proxy.detect import DetectStage, Estimators
from mavguard.proxy.events import Setpoint, vehicle_datagram
from mavguard.proxy.guard import GCS, VEHICLE
from mavguard.proxy.telemetry import TelemetryStage

from .helpers import PX4_HOLD, PX4_OFFBOARD, Harness, attitude, heartbeat, lpn, setpoint


class FakeEngine:
    """Engine stand-in: flags from a schedule, forward() adds ``u`` when compensating."""

    def __init__(self, mode, schedule=(), u=(1.0, -2.0, 0.5), fail_at=None):
        self.mode = mode
        self.schedule = list(schedule)  # [(t_from, flag, compensating)]
        self.u = np.array(u)
        self.fail_at = fail_at
        self.t = None
        self.restarts = 0
        self.compensating = False
        self.calls = []
        self.sent = []

    def restart(self):
        self.restarts += 1
        self.t = None

    def forwarded(self, ref, t=None):
        self.sent.append(ref)

    def coast(self, t, p, v):
        self.coasted = getattr(self, "coasted", 0) + 1

    def step(self, t, p, v, ref, attitude=None):
        self.calls.append((t, tuple(p), ref, attitude))
        if self.fail_at is not None and t >= self.fail_at:
            raise RuntimeError("boom")
        self.t = t
        flag, comp = 0, False
        for t_from, f, c in self.schedule:
            if t >= t_from:
                flag, comp = f, c
        self.compensating = comp and self.mode == "compensate"
        u = self.u if self.compensating else np.zeros(3)
        z = np.zeros(3)
        return Output(t, flag, comp, self.compensating, u.copy(), u.copy(), z, np.zeros(6), 0.0,
                      np.zeros(6), np.zeros(6), z)

    def forward(self, ref, t=None):
        if not self.compensating:
            return ref
        return ref.shifted(da=self.u) if ref.position is None else type(ref)(ref.position, ref.v(),
                                                                              ref.a() + self.u, ref.yaw)


class Engines(list):
    """The engines a factory made; ``fail_at`` applies to the ones made from now on."""

    fail_at = None


def make(mode="compensate", schedule=(), fail_at=None, stages=(), **opts):
    engines = Engines()
    engines.fail_at = fail_at

    def factory(m):
        e = FakeEngine(m, schedule, fail_at=engines.fail_at)
        engines.append(e)
        return e

    est = Estimators(factory, mode)
    comp = CompensateStage(est, mode == "compensate", opts.get("signing_key"), refresh=opts.pop("refresh", True))
    telemetry = TelemetryStage(50.0)
    h = Harness([DetectStage(est), comp, telemetry, AlertStage(est), *stages], mode=mode, **opts)
    h.estimators, h.telemetry = est, telemetry
    return h, comp, engines


class _View:
    """One vehicle as the tests read it: the guard's state and the stages' (estimator, requests)."""

    def __init__(self, h, sysid):
        self._v, self._e, self._h = h.guard.vehicles[sysid], h.estimators.get(sysid), h

    def __getattr__(self, name):
        if name == "requests":
            return self._h.telemetry._state(self._v).count
        if name == "engine_mode":
            return self._h.estimators.get(self._v.sysid).mode
        est = self._h.estimators.get(self._v.sysid)
        if hasattr(est, name):
            return getattr(est, name)
        return getattr(self._v, name)


def fly(h, t0, t1, dt=0.02, wall_step=0.02, sp_every=1, p=(0.75, 0.0, -1.0), with_setpoint=True):
    """Telemetry (and the GCS's setpoint) every dt of vehicle time; the wall clock follows."""
    n = int(round((t1 - t0) / dt))
    for k in range(n):
        t = t0 + k * dt
        h.clock.t += wall_step
        if with_setpoint and k % sp_every == 0:
            h.from_gcs(setpoint(p=p, t=t))
        h.from_vehicle(attitude(t), lpn(t, p))


# -- telemetry rate -------------------------------------------------------------------

def test_px4_gets_set_message_interval_from_the_guard_identity():
    h, _, _ = make("monitor")
    h.from_vehicle(heartbeat())
    out = h.decoded_outbox()
    cmds = [m for d, m in out if d == VEHICLE and m.get_type() == "COMMAND_LONG"]
    assert [(c.command, c.param1, c.param2) for c in cmds] == [(511, 32.0, 20000.0), (511, 30.0, 20000.0)]
    assert all((c.target_system, c.target_component) == (1, 1) for c in cmds)
    assert all((c.get_srcSystem(), c.get_srcComponent()) == (255, 191) for c in cmds)


def test_ardupilot_gets_request_data_stream():
    h, _, _ = make("monitor")
    h.from_vehicle(heartbeat(custom_mode=4, autopilot=3))
    msgs = [m for d, m in h.decoded_outbox() if d == VEHICLE]
    assert [(m.get_type(), m.req_stream_id, m.req_message_rate, m.start_stop) for m in msgs] == [
        ("REQUEST_DATA_STREAM", 6, 50, 1), ("REQUEST_DATA_STREAM", 10, 50, 1)]


def test_low_rate_is_requested_again_and_warned_about():
    h, _, _ = make("monitor")
    h.from_vehicle(heartbeat())
    h.outbox()
    for k in range(40):  # 10 Hz of vehicle time, real time
        h.clock.t += 0.1
        h.from_vehicle(attitude(0.1 * k), lpn(0.1 * k))
        h.guard.tick(h.clock.t)
    v = _View(h, 1)
    assert v.rate.rate() == pytest.approx(10.0)
    assert v.requests >= 2
    warn = h.events("rate_low")
    assert warn and warn[0]["rate_hz"] == pytest.approx(10.0)
    texts = [m.text for d, m in h.decoded_outbox() if d == GCS and m.get_type() == "STATUSTEXT"]
    assert any("telemetry 10 Hz" in t for t in texts)


def test_rate_requests_again_after_a_reboot():
    h, _, _ = make("monitor")
    h.from_vehicle(heartbeat())
    fly(h, 5.0, 6.0, with_setpoint=False)
    h.outbox()
    h.from_vehicle(lpn(0.1))  # time_boot_ms went back: a reboot
    assert h.guard.vehicles[1].reboots == 1
    assert h.events("reboot")
    h.from_vehicle(heartbeat())
    cmds = [m for d, m in h.decoded_outbox() if d == VEHICLE and m.get_type() == "COMMAND_LONG"]
    assert len(cmds) == 2


# -- detect: gating, newest sample, attitude -------------------------------------------

def test_estimator_runs_only_while_the_vehicle_tracks_setpoints():
    h, _, engines = make("monitor")
    h.from_vehicle(heartbeat(custom_mode=PX4_HOLD))
    fly(h, 1.0, 1.5)
    v = _View(h, 1)
    assert not v.active and "not tracking setpoints" in v.pause_reason
    assert engines[0].calls == []
    h.from_vehicle(heartbeat(custom_mode=PX4_OFFBOARD))
    fly(h, 1.5, 2.0)
    assert v.active and len(engines[0].calls) == 25
    # the GCS stops: after ref_timeout (1 s of vehicle time) the estimator pauses
    fly(h, 2.0, 3.5, with_setpoint=False)
    assert not v.active and v.pause_reason == "setpoints stopped"
    assert h.events("estimator_paused")


def test_every_sample_of_a_batch_is_estimated_in_order():
    """No sample is dropped when several arrive in one batch: the estimator's decisions
    must not depend on how the loop happened to batch entries (a replay of the recording
    processes them one by one and must reach the same state)."""
    h, _, engines = make("monitor")
    h.from_vehicle(heartbeat())
    h.from_gcs(setpoint())
    g = h.guard
    entries = [vehicle_datagram(lpn(1.0 + 0.02 * k), h.clock(), time.time_ns()) for k in range(5)]
    g.process(entries)
    g.idle(h.clock() + 1.0)  # the last one waits for its ATTITUDE until the deadline
    assert [c[0] for c in engines[0].calls] == [pytest.approx(1.0 + 0.02 * k) for k in range(5)]
    assert g.vehicles[1].samples == 5 and h.estimators.get(1).steps == 5


def test_attitude_of_the_same_time_is_awaited_then_extrapolated():
    h, _, engines = make("monitor", attitude_wait=0.002)
    h.from_vehicle(heartbeat())
    h.from_gcs(setpoint())
    h.from_vehicle(attitude(0.98, (0.1, 0.0, 0.0), (1.0, 0.0, 0.0)))
    h.from_vehicle(lpn(1.0))  # the ATTITUDE of t = 1.0 is not there yet: the sample waits
    assert engines[0].calls == []
    h.from_vehicle(attitude(1.0, (0.2, 0.0, 0.0), (0.0, 0.0, 0.0)))
    assert engines[0].calls[-1][3][0] == pytest.approx(0.2)
    # no ATTITUDE comes: after the wait the nearest one is extrapolated with its rates
    h.from_vehicle(attitude(1.0, (0.2, 0.0, 0.0), (1.0, 0.0, 0.0)))  # same t: ignored
    h.from_vehicle(lpn(1.02))
    h.clock.t += 0.01
    h.guard.idle(h.clock.t)
    assert engines[0].calls[-1][0] == pytest.approx(1.02)
    assert engines[0].calls[-1][3][0] == pytest.approx(0.2)  # rate 0 sample kept (first of t = 1.0)


def test_after_a_reboot_the_estimator_waits_for_a_new_setpoint():
    h, _, engines = make("monitor")
    h.from_vehicle(heartbeat())
    fly(h, 1.0, 2.0)
    v = _View(h, 1)
    assert v.active and len(engines[0].calls) > 0
    n = len(engines[0].calls)
    fly(h, 0.1, 0.5, with_setpoint=False)  # rebooted: the old setpoint is not the reference
    assert v.reboots == 1 and not v.active and v.pause_reason == "no setpoint from the GCS yet"
    assert len(engines[0].calls) == n
    fly(h, 0.5, 1.0)
    assert v.active and len(engines[0].calls) > n


def test_out_of_order_sample_is_dropped_not_a_reboot():
    h, _, engines = make("monitor")
    h.from_vehicle(heartbeat())
    h.from_vehicle(lpn(2.0), lpn(1.98))
    v = _View(h, 1)
    assert v.out_of_order == 1 and v.reboots == 0


# -- alerts ------------------------------------------------------------------------------

def test_flag_transitions_become_statustext_by_severity_and_rate_limited():
    sched = [(2.0, 1, True), (2.2, 0, False), (2.4, 2, False), (2.6, 3, True), (2.8, 1, False)]
    h, _, _ = make("compensate", schedule=sched, alert_interval=1.0)
    h.from_vehicle(heartbeat())
    h.outbox()
    fly(h, 1.0, 3.0, wall_step=0.001)  # 2 wall seconds for 5 transitions
    texts = [(m.severity, m.text, m.get_srcSystem(), m.get_srcComponent())
             for d, m in h.decoded_outbox() if d == GCS and m.get_type() == "STATUSTEXT"]
    assert len(texts) == 3  # the burst; the rest waits
    assert texts[0][:2] == (4, "mavguard: attack compensated |F|=2.3")
    assert all(t[2:] == (1, 191) for t in texts)
    flags = [e["flag"] for e in h.events("flag")]
    assert flags == [1, 0, 2, 3, 1]  # every transition after the 1 s warm-up is logged
    h.clock.t += 1.0
    h.guard.tick(h.clock.t)
    later = [m.text for d, m in h.decoded_outbox() if m.get_type() == "STATUSTEXT"]
    assert later == ["mavguard: ATTACK on setpoints |F|=0.0"]  # the newest state, not the skipped ones


def test_no_verdict_during_the_warm_up_after_a_pause():
    h, _, _ = make("monitor", schedule=[(1.0, 1, False)])
    h.from_vehicle(heartbeat())
    fly(h, 1.0, 2.5)
    assert [e["flag"] for e in h.events("flag")] == [1]
    h.from_vehicle(heartbeat(custom_mode=PX4_HOLD))  # leaves OFFBOARD: paused
    fly(h, 2.5, 3.0)
    h.from_vehicle(heartbeat())
    fly(h, 3.0, 3.9)  # restarted: warming up, nothing reported
    assert [e["flag"] for e in h.events("flag")] == [1]
    assert h.estimators.get(1).started_t == pytest.approx(3.0)


def test_severity_table():
    assert [flag_severity(f, c) for f, c in ((0, False), (1, False), (1, True), (2, False), (3, False))] == [
        5, 2, 4, 4, 2]


# -- compensate and fail-open -----------------------------------------------------------

def _rewrite(comp, h, frame_bytes):
    item = split(frame_bytes)[0]
    return item, comp.transform(Setpoint(item), h.clock())


def test_setpoints_are_rewritten_while_compensating_keeping_header_and_crc():
    h, comp, _ = make("compensate", schedule=[(1.5, 1, True)])
    h.from_vehicle(heartbeat())
    fly(h, 1.0, 1.4)
    item, new = _rewrite(comp, h, setpoint(seq=77))
    assert new is None  # not compensating yet
    fly(h, 1.4, 1.6)
    item, new = _rewrite(comp, h, setpoint(a=(0.1, 0.2, 0.3), seq=77))
    f = split(new)[0]
    assert type(f) is Frame and f.crc_ok() and (f.seq, f.sysid, f.compid) == (77, 255, 190)
    msg = decode(f)
    np.testing.assert_allclose((msg.afx, msg.afy, msg.afz), (1.1, -1.8, 0.8), rtol=1e-6)
    assert (msg.x, msg.y, msg.z, msg.type_mask) == (decode(item).x, decode(item).y, decode(item).z, 3072)


def test_position_only_setpoint_gets_zero_velocity_and_the_correction():
    h, comp, _ = make("compensate", schedule=[(1.0, 1, True)])
    h.from_vehicle(heartbeat())
    fly(h, 1.0, 1.2)
    _, new = _rewrite(comp, h, setpoint(mask=3576, v=(9.0, 9.0, 9.0), a=(9.0, 9.0, 9.0)))
    msg = decode(split(new)[0])
    assert msg.type_mask == 3072
    assert (msg.vx, msg.vy, msg.vz) == (0.0, 0.0, 0.0)
    np.testing.assert_allclose((msg.afx, msg.afy, msg.afz), (1.0, -2.0, 0.5))


def test_refresh_sends_the_corrected_setpoint_when_it_is_computed():
    h, comp, _ = make("compensate", schedule=[(1.0, 1, True)])
    h.from_vehicle(heartbeat())
    h.outbox()
    fly(h, 1.0, 1.1)
    sps = [m for d, m in h.decoded_outbox() if d == VEHICLE and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
    # the first setpoint only starts the GCS's stream: from the second on, the stream is
    # alive and each estimate's correction is refreshed
    assert len(sps) == 4 and comp.refreshes == 4
    assert all((m.get_srcSystem(), m.get_srcComponent()) == (255, 191) for m in sps)
    assert sps[-1].afx == pytest.approx(1.0) and sps[-1].type_mask == 3072


def _refreshes(h):
    return [m for d, m in h.decoded_outbox() if d == VEHICLE and m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]


def test_refresh_stops_when_the_gcs_stream_stops():
    """The refresh stands in for the GCS's stream between its setpoints, never after it
    stopped: otherwise the vehicle's setpoint-loss failsafe (PX4 COM_OF_LOSS_T) would
    never see a GCS that is gone."""
    h, comp, _ = make("compensate", schedule=[(1.0, 1, True)])
    h.from_vehicle(heartbeat())
    fly(h, 1.0, 2.0, sp_every=2)  # the GCS at 25 Hz, telemetry at 50 Hz
    h.outbox()
    sent_before = comp.refreshes
    assert sent_before >= 45
    fly(h, 2.0, 3.0, with_setpoint=False)  # the GCS is gone
    after = _refreshes(h)
    # the stream's intervals are 40 ms: at most the samples within 40 ms of its last setpoint
    assert len(after) <= 2
    assert comp._withheld[1] >= 48
    fly(h, 3.0, 3.5, sp_every=2)  # back: refreshed again from its second setpoint on
    assert len(_refreshes(h)) >= 20


def test_refresh_keeps_a_target_the_vehicle_holds_without_a_stream():
    """An ArduPilot goto (a position target, sent once): GUIDED holds it with no timeout
    (mode_guided.cpp), so the guard's corrected target is refreshed while the attack lasts."""
    h, comp, _ = make("compensate", schedule=[(1.0, 1, True)])
    h.from_vehicle(heartbeat(custom_mode=4, autopilot=3))
    h.from_gcs(setpoint(mask=3576, t=1.0))
    h.outbox()
    fly(h, 1.0, 2.0, with_setpoint=False)
    assert len(_refreshes(h)) >= 45 and not comp._withheld.get(1)


def test_monitor_mode_never_rewrites():
    h, comp, _ = make("monitor", schedule=[(1.0, 1, True)])
    h.from_vehicle(heartbeat())
    fly(h, 1.0, 1.2)
    assert _rewrite(comp, h, setpoint())[1] is None
    assert not any(m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" for _, m in h.decoded_outbox())


KEY = bytes(range(32))


def _signed_setpoint(seq=5):
    return sign_frame(setpoint(seq=seq), KEY, 0, 123456789)


def test_signed_setpoint_without_key_goes_unchanged_and_fails_open():
    h, comp, engines = make("compensate", schedule=[(1.0, 1, True)])
    h.from_vehicle(heartbeat())
    fly(h, 1.0, 1.2)
    _, new = _rewrite(comp, h, _signed_setpoint())
    assert new is None
    v = _View(h, 1)
    assert v.fail_open and "signing-key" in v.fail_open
    fly(h, 1.2, 1.3)
    assert _rewrite(comp, h, _signed_setpoint(6))[1] is None and v.fail_open  # stays open while signed
    ev = h.events("fail_open")
    assert ev and ev[0]["severity"] == 2
    texts = [m.text for d, m in h.decoded_outbox() if d == GCS and m.get_type() == "STATUSTEXT"]
    assert any("FAIL-OPEN" in t for t in texts)


def test_signed_setpoint_is_resigned_with_the_key():
    h, comp, _ = make("compensate", schedule=[(1.0, 1, True)], signing_key=KEY)
    ts = mavlink_timestamp()
    h.from_vehicle(sign_frame(heartbeat(), KEY, 0, ts))
    for k in range(10):
        t = 1.0 + 0.02 * k
        h.clock.t += 0.02
        h.from_gcs(setpoint(t=t))
        h.from_vehicle(sign_frame(attitude(t), KEY, 0, ts + 1 + 2 * k), sign_frame(lpn(t), KEY, 0, ts + 2 + 2 * k))
    assert h.estimators.get(1).steps == 10
    src = _signed_setpoint(9)
    _, new = _rewrite(comp, h, src)
    f = split(new)[0]
    assert f.signed and signature_valid(f, KEY) and f.timestamp == 123456789 and f.link_id == 0
    # a forged signature is never re-signed
    forged = bytearray(src)
    forged[-1] ^= 0xFF
    _, new = _rewrite(comp, h, bytes(forged))
    assert new is None and "does not verify" in h.estimators.get(1).fail_open


def test_unsigned_telemetry_is_not_used_when_a_key_is_set():
    h, _, engines = make("monitor", signing_key=KEY)
    h.from_vehicle(heartbeat())  # unsigned: ignored
    assert 1 not in h.guard.vehicles or h.guard.vehicles[1].autopilot is None
    assert h.events("telemetry_unverified")


def test_engine_error_fails_open_and_recovers():
    h, comp, engines = make("compensate", schedule=[(1.0, 1, True)], fail_at=1.1, recover_after=0.05)
    # (the fresh engine warms up from its start again: the schedule is absolute, so it compensates)
    h.from_vehicle(heartbeat())
    fly(h, 1.0, 1.12)
    v = _View(h, 1)
    engines[-1].fail_at = engines.fail_at = None  # the monitor engine that replaced it works
    assert _rewrite(comp, h, setpoint())[1] is None
    engines[-1].fail_at = None  # the monitor engine that replaced it works
    fly(h, 1.12, 1.3)
    assert v.fail_open is None and v.engine_mode == "compensate"
    assert h.events("fail_open_cleared")


def test_repeated_errors_switch_estimation_off_for_a_while():
    h, _, engines = make("monitor", fail_at=0.0)
    h.from_vehicle(heartbeat())
    fly(h, 1.0, 1.2)
    v = _View(h, 1)
    assert v.errors == 3 and v.disabled_until > h.clock()
    assert h.events("estimator_disabled")


def _late(h, t, late):
    """A sample of vehicle time ``t`` that waited ``late`` wall s (the clock runs at real time)."""
    h.guard.process([vehicle_datagram(lpn(t), h.clock() - late, time.time_ns())])
    h.guard.idle(h.clock() + 0.003)  # no ATTITUDE came: the loop hands it over at its deadline


def test_staying_behind_fails_open():
    h, comp, _ = make("compensate", schedule=[(1.0, 1, True)], max_behind=0.1)
    h.from_vehicle(heartbeat())
    fly(h, 1.0, 1.2)
    v = _View(h, 1)
    assert v.compensating
    t0 = h.clock()
    k = 0
    while not v.fail_open:  # 0.3 s behind on every sample: the estimator cannot keep up
        _late(h, 1.2 + 0.02 * k, 0.3)
        h.clock.t += 0.02  # and the guard gets to the next one no sooner
        k += 1
        assert k < 100
    assert h.clock() - t0 >= 0.1  # late for max_behind of the guard's time (real time here)
    assert "behind" in v.fail_open
    assert _rewrite(comp, h, setpoint())[1] is None


def test_a_burst_of_late_samples_after_a_stall_does_not_fail_open():
    h, comp, _ = make("compensate", schedule=[(1.0, 1, True)], max_behind=0.1)
    h.from_vehicle(heartbeat())
    fly(h, 1.0, 1.2)
    v = _View(h, 1)
    for k in range(20):  # the process stalled 0.3 s: a burst of late samples, estimated at once ...
        h.clock.t += 0.0003
        _late(h, 1.2 + 0.02 * k, 0.3)
    _late(h, 1.6, 0.0)  # ... and it is current again
    assert v.fail_open is None and v.behind_since is None
    assert _rewrite(comp, h, setpoint())[1] is not None  # still compensating


def test_a_stage_that_raises_does_not_stop_the_others():
    class Broken:
        def estimate(self, v, out, smp):
            raise ValueError("bug")

    h, _, engines = make("monitor", stages=[Broken()])
    h.from_vehicle(heartbeat())
    fly(h, 1.0, 1.2)
    assert len(engines[0].calls) == 10
    assert h.guard.counters["stage_errors"] == 10
    assert len(h.events("stage_error")) == 1


def test_the_engine_hears_what_the_vehicle_was_sent():
    h, comp, engines = make("compensate", schedule=[(1.0, 1, True)], refresh=False)
    h.from_vehicle(heartbeat())
    fly(h, 1.0, 1.2)
    _, new = _rewrite(comp, h, setpoint(seq=9))
    h.from_gcs(setpoint(seq=9), replaced=new)
    np.testing.assert_allclose(engines[-1].sent[-1].acceleration, [1.0, -2.0, 0.5], rtol=1e-6)
    h.from_gcs(setpoint(seq=10))  # forwarded unchanged (fail-open, a signed frame): so it is reported
    np.testing.assert_array_equal(engines[-1].sent[-1].acceleration, [0.0, 0.0, 0.0])
