"""The model from the vehicle: parameter table, the params stage's requests and precedence,
the detect stage's rebuild (deferred while compensating), and one flight through the
real stack (slow)."""

import json
import math
import struct
import time

import pytest
from pymavlink.dialects.v20 import ardupilotmega as M

from mavguard import vehicle_params as vp
from mavguard.config import ConfigError, GuardConfig
from mavguard.estimation.engine import Engine
from mavguard.options import guard_gains
from mavguard.protocol.messages import ParamValue
from mavguard.proxy.detect import DetectStage, Estimators
from mavguard.proxy.events import Telemetry, VehicleDatagram
from mavguard.proxy.guard import VEHICLE
from mavguard.proxy.params import ParamsStage, config_model, model_values_of
from mavguard.replay.run import guard_calls

from .helpers import Harness, heartbeat, lpn, pack, setpoint
from .test_stages import FakeEngine

# PX4's stock values of the names the model needs (the *_params.yaml defaults)
PX4_STOCK = {"MPC_XY_P": 0.95, "MPC_XY_VEL_P_ACC": 1.8, "MPC_XY_VEL_I_ACC": 0.4, "MPC_XY_VEL_D_ACC": 0.2,
             "MPC_Z_P": 1.0, "MPC_Z_VEL_P_ACC": 4.0, "MPC_Z_VEL_I_ACC": 2.0, "MPC_Z_VEL_D_ACC": 0.0,
             "MPC_XY_VEL_MAX": 12.0, "MPC_Z_VEL_MAX_UP": 3.0, "MPC_Z_VEL_MAX_DN": 1.5,
             "MPC_TILTMAX_AIR": 45.0, "MPC_THR_MIN": 0.12, "MPC_THR_MAX": 1.0, "MPC_THR_HOVER": 0.5,
             "MC_ROLL_P": 4.0, "MC_PITCH_P": 4.0}
KP_SOURCE = "vehicle:MPC_XY_P,MPC_XY_VEL_P_ACC,MPC_Z_P,MPC_Z_VEL_P_ACC"
REAL32 = M.MAV_PARAM_TYPE_REAL32


def wire(x: float) -> float:
    """``x`` as it crosses the link (PARAM_VALUE's float32)."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


def param_value(name, value, ptype=REAL32, sysid=1, compid=1, index=0):
    return pack(M.MAVLink_param_value_message(name.encode(), value, ptype, 100, index), sysid, compid)


# -- the table -------------------------------------------------------------------------------

def test_px4_stock_defaults_give_px4_gains():
    got = vp.model_values("px4", {n: vp.param_float("px4", wire(x), REAL32) for n, x in PX4_STOCK.items()})
    assert got["kp"] == pytest.approx([0.95 * 1.8, 0.95 * 1.8, 1.0 * 4.0], rel=1e-12)
    assert got["kp"][0] == pytest.approx(1.71, rel=1e-12)
    assert got["kv"] == [1.8, 1.8, 4.0]
    assert got["ki"] == [0.4, 0.4, 2.0] and got["kd"] == [0.2, 0.2, 0.0]
    assert got["vel_max"] == [12.0, 3.0, 1.5] and got["max_tilt_deg"] == 45.0
    g = vp.G
    assert got["az_min"] == pytest.approx(g * (1 - 1.0 / 0.5)) and got["az_max"] == pytest.approx(g * (1 - 0.12 / 0.5))
    assert got["att_p"] == [4.0, 4.0]
    assert set(vp.names("px4")) == set(PX4_STOCK)


def test_ardupilot_units_are_converted_and_incomplete_keys_left_out():
    p = {"PSC_POSXY_P": 1.0, "PSC_VELXY_P": 2.0, "PSC_POSZ_P": 1.0, "PSC_VELZ_P": 5.0, "ANGLE_MAX": 3000.0,
         "WPNAV_SPEED": 1000.0, "WPNAV_SPEED_UP": 250.0, "WPNAV_SPEED_DN": 150.0, "WPNAV_ACCEL": 250.0,
         "PSC_JERK_XY": 5.0, "MOT_THST_HOVER": 0.35}
    got = vp.model_values("ardupilot", p)
    assert got["kp"] == [2.0, 2.0, 5.0] and got["kv"] == [2.0, 2.0, 5.0]
    assert got["max_tilt_deg"] == 30.0 and got["vel_max"] == [10.0, 2.5, 1.5] and got["accel_max_xy"] == 2.5
    assert got["jerk_max_xy"] == 5.0 and got["az_min"] == pytest.approx(vp.G * (1 - 1 / 0.35))
    assert "ki" not in got and vp.missing("ardupilot", p)["ki"] == ["PSC_VELXY_I", "PSC_VELZ_I"]
    # ArduPilot casts an integer parameter into the float; PX4 sends its bytes
    assert vp.param_float("ardupilot", 3000.0, M.MAV_PARAM_TYPE_INT16) == 3000.0
    bytewise = struct.unpack("<f", struct.pack("<i", 10016))[0]
    assert vp.param_float("px4", bytewise, M.MAV_PARAM_TYPE_INT32) == 10016.0
    with pytest.raises(ValueError, match="autopilot must be one of"):
        vp.model_values("inav", p)


def test_the_paper_mock_faces_parameters_give_the_papers_gains():
    # the mock's faces serve P_pos = kp / kv and P_vel = kv (sitl_mock/faces.py add_gain_params)
    kp, kv = (6.0, 6.0, 6.0), (8.0, 8.0, 15.0)
    for ap, names in (("px4", ("MPC_XY_P", "MPC_XY_VEL_P_ACC", "MPC_Z_P", "MPC_Z_VEL_P_ACC")),
                      ("ardupilot", ("PSC_POSXY_P", "PSC_VELXY_P", "PSC_POSZ_P", "PSC_VELZ_P"))):
        sent = dict(zip(names, (kp[0] / kv[0], kv[0], kp[2] / kv[2], kv[2])))
        got = vp.model_values(ap, {n: vp.param_float(ap, wire(x), REAL32) for n, x in sent.items()})
        assert got["kp"] == list(kp) and got["kv"] == list(kv)  # exactly: float32 read back as set


# -- the configuration -------------------------------------------------------------------------

def test_explicit_keys_are_the_files_and_the_new_keys_validate(tmp_path):
    f = tmp_path / "g.toml"
    f.write_text('[vehicle]\nkp = [5.0, 5.0, 5.0]\nvel_max = [10.0, inf, 2.0]\n[telemetry]\nrate = 40.0\n')
    cfg = GuardConfig.load(str(f))
    assert cfg.explicit == {"vehicle.kp", "vehicle.vel_max", "telemetry.rate"}
    assert GuardConfig.load(None).explicit == frozenset()
    assert "compensation.delivery" in cfg.updated("compensation", delivery="offset").explicit
    vm = cfg.with_vehicle({"kv": [2.0, 2.0, 3.0], "structure": "px4"})
    assert "vehicle.kv" not in vm.explicit and vm.vehicle_model().structure == "px4"
    assert list(vm.vehicle_model().vel_max) == [10.0, math.inf, 2.0]
    assert cfg.resolved_structure(vp.MAV_AUTOPILOT_ARDUPILOTMEGA) == "ardupilot"
    assert cfg.resolved_structure(0) == "paper" and cfg.resolved_structure(None) == "paper"
    for bad, msg in (('structure = "betaflight"', "vehicle.structure"), ("ki = [-1.0, 0.0, 0.0]", "ki and"),
                     ("vel_max = [0.0, 1.0, 1.0]", "vel_max"), ("att_p = [4.0]", "att_p"),
                     ("params = 1", "params"), ("az_min = 20.0", "az_min")):
        f.write_text(f"[vehicle]\n{bad}\n")
        with pytest.raises(ConfigError, match=msg):
            GuardConfig.load(str(f))


# -- the stage, in process -------------------------------------------------------------------------

GAINS = guard_gains(None)


class Events:
    """The guard's events, as the alert and record stages receive them."""

    def __init__(self):
        self.all = []

    def event(self, ev):
        self.all.append(ev)

    def __call__(self, kind):
        return [e for e in self.all if e["event"] == kind]


def real_stack(cfg=None):
    """The daemon's wiring (daemon.build): detect + params, real engines on the vehicle's model."""
    cfg = cfg or GuardConfig.load(None)
    made = []

    def make_engine(mode):
        return Engine(cfg.engine_config(GAINS, compensation="none"))

    def model_engine(mode, values):
        made.append(values)
        return Engine(cfg.with_vehicle(values).engine_config(GAINS, compensation="none"))

    est = Estimators(make_engine, "monitor", model_engine, base_model=model_values_of(cfg))
    stage = ParamsStage(cfg, est)
    events = Events()
    h = Harness([DetectStage(est), stage, events], mode="monitor")
    h.estimators, h.stage, h.made, h.ev = est, stage, made, events
    return h


def requests(h):
    out = []
    for direction, msg in h.decoded_outbox():
        assert direction == VEHICLE
        if msg.get_type() == "PARAM_REQUEST_READ":
            assert (msg.target_system, msg.target_component, msg.param_index) == (1, 1, -1)
            out.append(msg.param_id)
    return out


def answer(h, values, autopilot="px4"):
    for i, (n, x) in enumerate(values.items()):
        h.from_vehicle(param_value(n, x, index=i))


def test_requests_go_out_by_name_with_retries_then_a_timeout_warns_once():
    h = real_stack()
    h.from_vehicle(heartbeat())
    assert sorted(requests(h)) == sorted(PX4_STOCK)  # one each, by name
    answer(h, {"MPC_XY_P": 0.95, "MPC_XY_VEL_P_ACC": 1.8})
    h.clock.t += 0.2
    h.guard.tick(h.clock.t)
    assert requests(h) == []  # not yet: every 0.5 s
    h.clock.t += 0.3
    h.guard.tick(h.clock.t)
    again = requests(h)
    assert sorted(again) == sorted(set(PX4_STOCK) - {"MPC_XY_P", "MPC_XY_VEL_P_ACC"})
    sent = 1 + 1
    for _ in range(10):
        h.clock.t += 0.5
        h.guard.tick(h.clock.t)
        if requests(h):
            sent += 1
    assert sent == 5  # five tries per name
    warn = h.ev("params_unanswered")
    assert len(warn) == 1 and warn[0]["severity"] == 4  # WARNING, once
    assert "MPC_Z_P" in warn[0]["names"] and "kp" in warn[0]["keys"] and "kv" in warn[0]["keys"]
    doc = h.guard.summary(h.guard.vehicles[1])
    assert doc["params"]["state"] == "timeout" and len(doc["params"]["unanswered"]) == 15
    assert doc["model"]["kp"] == {"value": [6.0, 6.0, 6.0], "source": "default"}  # incomplete: the default
    # a PX4 HEARTBEAT, but no velocity-loop parameter reported: Eq. 5
    assert doc["model"]["structure"] == {"value": "paper",
                                         "source": "vehicle:HEARTBEAT (no velocity-loop parameters reported)"}
    for _ in range(4):
        h.clock.t += 1.0
        h.guard.tick(h.clock.t)
    assert requests(h) == [] and len(h.ev("params_unanswered")) == 1


def test_param_values_rebuild_the_estimator_and_unsolicited_ones_are_followed():
    h = real_stack()
    h.from_vehicle(heartbeat())
    requests(h)
    built = len(h.made)  # a PX4 HEARTBEAT, its velocity loop not reported yet: Eq. 5, no rebuild
    assert not h.made or h.made[-1]["structure"] == "paper"
    # the whole answer in one batch of events: one rebuild
    h.guard.process([VehicleDatagram(h.clock(), 0, None, tuple(
        Telemetry(22, 1, 1, ParamValue(wire(x), 17, i, n, REAL32)) for i, (n, x) in enumerate(PX4_STOCK.items())))])
    assert len(h.made) == built + 1 and h.made[-1]["structure"] == "px4"  # the velocity loop reported
    est = h.estimators.get(1)
    assert list(est.engine.cfg.model.kp) == pytest.approx([1.71, 1.71, 4.0]) and list(est.engine.cfg.model.kv) == [1.8, 1.8, 4.0]
    assert est.engine.cfg.envelope.max_tilt == pytest.approx(math.radians(45.0))
    values, sources = h.estimators.model(1)
    assert sources["kp"] == KP_SOURCE and sources["vel_max"].startswith("vehicle:MPC_XY_VEL_MAX")
    assert sources["lag_wn"] == "default"
    assert h.guard.summary(h.guard.vehicles[1])["params"]["state"] == "done"
    # a GCS's PARAM_SET is answered with a PARAM_VALUE nobody asked the guard about
    h.from_vehicle(param_value("MPC_XY_P", 1.2))
    assert list(h.estimators.get(1).engine.cfg.model.kp) == pytest.approx([1.2 * 1.8, 1.2 * 1.8, 4.0])
    ev = h.ev("model")[-1]
    assert ev["model"]["kp"]["source"] == KP_SOURCE and ev["model"]["kp"]["value"][0] == pytest.approx(2.16)
    n = len(h.made)
    h.from_vehicle(param_value("MPC_XY_P", 1.2))  # the same value again: nothing to rebuild
    h.from_vehicle(param_value("MPC_YAW_MODE", 3.0))  # not a model parameter
    h.from_vehicle(param_value("MPC_XY_P", 2.0, compid=100))  # a camera's, not the autopilot's
    assert len(h.made) == n


def test_config_keys_override_the_vehicle_and_the_rest_falls_back_to_defaults(tmp_path):
    f = tmp_path / "g.toml"
    f.write_text('[vehicle]\nkp = [3.0, 3.0, 3.0]\nstructure = "paper"\n')
    h = real_stack(GuardConfig.load(str(f)))
    h.from_vehicle(heartbeat())
    answer(h, {"MPC_XY_P": 0.95, "MPC_XY_VEL_P_ACC": 1.8, "MPC_Z_P": 1.0, "MPC_Z_VEL_P_ACC": 4.0})
    m = h.guard.summary(h.guard.vehicles[1])["model"]
    assert m["kp"] == {"value": [3.0, 3.0, 3.0], "source": "config"}
    assert m["kv"] == {"value": [1.8, 1.8, 4.0], "source": "vehicle:MPC_XY_VEL_P_ACC,MPC_Z_VEL_P_ACC"}
    assert m["ki"] == {"value": [0.0, 0.0, 0.0], "source": "default"}
    assert m["vel_max"] == {"value": [None, None, None], "source": "default"}  # inf: no limit
    assert m["structure"] == {"value": "paper", "source": "config"}
    model = h.estimators.get(1).engine.cfg.model
    assert list(model.kp) == [3.0, 3.0, 3.0] and list(model.kv) == [1.8, 1.8, 4.0] and model.structure == "paper"


def test_params_false_reads_nothing_and_a_bad_vehicle_value_is_not_used(tmp_path):
    f = tmp_path / "g.toml"
    f.write_text("[vehicle]\nparams = false\n")
    h = real_stack(GuardConfig.load(str(f)))
    h.from_vehicle(heartbeat())
    answer(h, {"MPC_XY_P": 0.95, "MPC_XY_VEL_P_ACC": 1.8, "MPC_Z_P": 1.0, "MPC_Z_VEL_P_ACC": 4.0})
    assert requests(h) == [] and h.guard.summary(h.guard.vehicles[1])["model"]["kp"]["source"] == "default"
    h = real_stack()
    h.from_vehicle(heartbeat())
    answer(h, {"MPC_XY_P": 0.0, "MPC_XY_VEL_P_ACC": 1.8, "MPC_Z_P": 1.0, "MPC_Z_VEL_P_ACC": 4.0})
    m = h.guard.summary(h.guard.vehicles[1])["model"]
    assert m["kp"]["source"] == "default" and m["kv"]["source"].startswith("vehicle:")
    bad = h.ev("vehicle_value_rejected")
    assert len(bad) == 1 and bad[0]["key"] == "kp"


def test_a_reboot_reads_the_parameters_again():
    h = real_stack()
    h.from_vehicle(heartbeat())
    assert len(requests(h)) == len(PX4_STOCK)
    answer(h, PX4_STOCK)
    h.from_vehicle(lpn(100.0), heartbeat())
    assert requests(h) == []  # done: no new read at the next HEARTBEAT
    h.from_vehicle(lpn(1.0))  # time_boot back by 99 s: the autopilot rebooted
    h.from_vehicle(heartbeat())
    assert sorted(requests(h)) == sorted(PX4_STOCK)
    assert h.guard.summary(h.guard.vehicles[1])["params"]["reads"] == 2


def test_a_rebuild_is_deferred_while_compensating_and_applied_when_idle():
    schedule = [(0.0, 0, False), (2.0, 1, True), (3.0, 0, False)]  # an attack compensated from 2 to 3 s
    made = []

    def make_engine(mode):
        e = FakeEngine(mode, schedule)
        made.append(("config", e))
        return e

    def model_engine(mode, values):
        e = FakeEngine(mode, schedule)
        made.append((values["kp"], e))
        return e

    cfg = GuardConfig.load(None)
    est = Estimators(make_engine, "compensate", model_engine, base_model=model_values_of(cfg))
    h = Harness([DetectStage(est), ParamsStage(cfg, est), Events()], mode="compensate")
    h.ev = h.guard.stages[-1]
    h.from_vehicle(heartbeat())  # PX4, its velocity loop not reported yet: Eq. 5, the base model
    assert len(made) == 1

    def fly(t0, t1):
        _fly(h, t0, t1)

    fly(1.0, 2.5)
    assert est.get(1).compensating
    engine = est.get(1).engine
    answer(h, {"MPC_XY_P": 0.5, "MPC_XY_VEL_P_ACC": 2.0, "MPC_Z_P": 1.0, "MPC_Z_VEL_P_ACC": 4.0})
    assert est.get(1).engine is engine and est.get(1).compensating  # not dropped
    ev = h.ev("model_deferred")
    assert len(ev) == 1 and ev[0]["model"]["kp"]["value"] == [1.0, 1.0, 4.0]
    assert h.guard.summary(h.guard.vehicles[1])["model"]["pending"]["kp"]["value"] == [1.0, 1.0, 4.0]
    fly(2.5, 2.9)
    assert est.get(1).engine is engine  # still compensating: still waiting
    fly(2.9, 3.3)  # the attack is over (flag 0): the next sample rebuilds
    assert est.get(1).engine is not engine and made[-1][0] == [1.0, 1.0, 4.0]
    applied = h.ev("model")[-1]
    assert applied["how"] == "applied after deferral" and applied["model"]["kp"]["source"] == KP_SOURCE
    assert "pending" not in h.guard.summary(h.guard.vehicles[1])["model"]


def test_replay_runs_the_stage_on_recorded_param_values_and_sends_nothing():
    def dg(t, *tel):
        return VehicleDatagram(t, int(t * 1e9), None, tel)

    hb = M.MAVLink_heartbeat_message(2, 12, 0x81, 6 << 16, 4, 3)
    from mavguard.protocol.messages import Heartbeat
    stream = [[dg(10.0, Telemetry(0, 1, 1, Heartbeat(hb.custom_mode, 2, 12, 0x81, 4, 3)))],
              # a reader that decodes the raw char[16] hands the name over as bytes
              [dg(10.1, *(Telemetry(22, 1, 1, ParamValue(wire(x), 17, i, n.encode().ljust(16, b"\0"), REAL32))
                          for i, (n, x) in enumerate(PX4_STOCK.items())))]]
    _, events = guard_calls(stream)
    model = [e for e in events if e["event"] == "model"][-1]
    assert model["how"] == "recorded" and model["model"]["kp"]["source"] == KP_SOURCE
    assert model["model"]["kp"]["value"] == pytest.approx([1.71, 1.71, 4.0])


def test_the_configs_model_for_the_ready_line():
    doc = config_model(GuardConfig.load("configs/guard.toml"))
    assert doc["structure"] == {"value": "auto", "source": "config"}
    assert doc["kp"] == {"value": [6.0, 6.0, 6.0], "source": "default"}  # left to the vehicle
    assert doc["lag_wn"]["source"] == "config" and doc["params"] is True
    json.dumps(doc, allow_nan=False)


# -- through the real stack ----------------------------------------------------------------------

def _json_lines(text):
    out = []
    for line in text.splitlines():
        if line.startswith("{"):
            try:
                out.append(json.loads(line))
            except ValueError:
                pass
    return out


@pytest.mark.slow
def test_the_guard_reads_the_px4_mocks_parameters_and_follows_a_gcs_param_set(mavguard_stack, tmp_path):
    from pymavlink import mavutil

    st = mavguard_stack(scenario=None, attacker=False, work_dir=tmp_path, record=tmp_path / "p.mcap",
                        vehicle_kwargs={"params": {"MPC_XY_P": 1.2}})
    kv = None

    def model_event(pred, timeout=20.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for e in _json_lines(st.guard.stderr_text()):
                if e.get("event") == "model" and pred(e):
                    return e
            time.sleep(0.05)  # polling the guard's log, bounded by the deadline
        raise AssertionError(f"no such model event; guard log: {st.guard.stderr_text()[-1500:]}")

    ev = model_event(lambda e: e["model"]["kp"]["source"] == KP_SOURCE)
    kv = ev["model"]["kv"]["value"]
    assert ev["model"]["kp"]["value"][:2] == pytest.approx([1.2 * kv[0]] * 2)
    # the shipped guard.toml says "auto": the paper's vehicle reports Eq. 5's gains only
    assert ev["model"]["structure"] == {"value": "paper",
                                        "source": "vehicle:HEARTBEAT (no velocity-loop parameters reported)"}
    # a GCS through the guard: PARAM_SET; the vehicle's PARAM_VALUE reaches the GCS and the guard follows it
    gcs = mavutil.mavlink_connection("udpout:" + st.guard.gcs_url.split(":", 1)[1], source_system=255,
                                     source_component=190, dialect="ardupilotmega")
    try:
        echoed = None
        deadline = time.monotonic() + 15.0
        next_set = 0.0
        while echoed is None and time.monotonic() < deadline:
            if time.monotonic() >= next_set:
                gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                gcs.mav.param_set_send(1, 1, b"MPC_XY_P", 0.5, REAL32)
                next_set = time.monotonic() + 0.5
            m = gcs.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.2)
            if m is not None and m.param_id == "MPC_XY_P" and abs(m.param_value - 0.5) < 1e-6:
                echoed = m
        assert echoed is not None, "the vehicle's PARAM_VALUE did not reach the GCS through the guard"
    finally:
        gcs.close()
    ev = model_event(lambda e: e["model"]["kp"]["value"][0] == pytest.approx(0.5 * kv[0]))
    assert ev["model"]["kp"]["source"] == KP_SOURCE
    final = st.stop()
    summary = final["guard"]
    model = summary["vehicles"]["1"]["model"]
    assert model["kp"]["source"] == KP_SOURCE and model["kp"]["value"][0] == pytest.approx(0.5 * kv[0])
    assert summary["guard"]["stage_errors"] == 0


# -- the daemon's background build --------------------------------------------------------------

class _Gate:
    """A model_engine whose builds wait until the test lets them finish."""

    def __init__(self, schedule):
        import threading
        self.release = threading.Event()
        self.started = threading.Event()
        self.schedule = schedule
        self.made = []
        self.threads = []

    def __call__(self, mode, values):
        import threading
        self.threads.append(threading.current_thread())
        self.started.set()
        assert self.release.wait(10.0), "the test never released the build"
        e = FakeEngine(mode, self.schedule)
        self.made.append((values["kp"], e))
        return e


def _fly(h, t0, t1):
    t = t0
    while t < t1 - 1e-9:
        h.clock.t += 0.02
        h.from_gcs(setpoint(t=t))
        h.from_vehicle(lpn(t))
        t += 0.02


def _background_stack(schedule):
    import threading
    cfg = GuardConfig.load(None)
    gate = _Gate(schedule)
    est = Estimators(lambda mode: FakeEngine(mode, schedule), "compensate", gate,
                     base_model=model_values_of(cfg), background=True)
    h = Harness([DetectStage(est), ParamsStage(cfg, est), Events()], mode="compensate")
    h.ev = h.guard.stages[-1]
    h.from_vehicle(heartbeat())
    return h, est, gate, threading.current_thread()


def _wait_built(gate, est, sysid=1):
    job = est._building.get(sysid)
    assert job is not None
    assert job.finished.wait(10.0)


def test_the_daemon_builds_the_vehicles_engine_off_the_guards_thread():
    h, est, gate, me = _background_stack([(0.0, 0, False)])
    _fly(h, 1.0, 1.5)
    engine = est.get(1).engine
    t0 = time.perf_counter()
    answer(h, {"MPC_XY_P": 0.5, "MPC_XY_VEL_P_ACC": 2.0, "MPC_Z_P": 1.0, "MPC_Z_VEL_P_ACC": 4.0})
    assert gate.started.wait(10.0)
    # the guard's thread went on: the build waits for the test, the old engine keeps running
    assert time.perf_counter() - t0 < 5.0 and gate.threads[0] is not me
    _fly(h, 1.5, 2.0)
    assert est.get(1).engine is engine and not h.ev("model")
    assert h.guard.summary(h.guard.vehicles[1])["model"]["pending"]["kp"]["value"] == [1.0, 1.0, 4.0]
    gate.release.set()
    _wait_built(gate, est)
    _fly(h, 2.0, 2.04)  # the next sample installs it
    assert est.get(1).engine is gate.made[-1][1]
    model = h.ev("model")
    assert len(model) == 1 and model[0]["how"] == "applied" and model[0]["model"]["kp"]["source"] == KP_SOURCE
    assert "pending" not in h.guard.summary(h.guard.vehicles[1])["model"]


def test_a_build_that_finishes_during_an_attack_waits_for_the_estimator_to_be_idle():
    schedule = [(0.0, 0, False), (2.0, 1, True), (3.0, 0, False)]  # compensating from 2 to 3 s
    h, est, gate, _ = _background_stack(schedule)
    _fly(h, 1.0, 1.5)
    answer(h, {"MPC_XY_P": 0.5, "MPC_XY_VEL_P_ACC": 2.0, "MPC_Z_P": 1.0, "MPC_Z_VEL_P_ACC": 4.0})
    assert gate.started.wait(10.0)
    _fly(h, 1.5, 2.5)
    engine = est.get(1).engine
    assert est.get(1).compensating
    gate.release.set()
    _wait_built(gate, est)
    _fly(h, 2.5, 2.9)
    assert est.get(1).engine is engine and est.get(1).compensating  # not dropped
    _fly(h, 2.9, 3.3)
    assert est.get(1).engine is gate.made[-1][1]
    assert h.ev("model")[-1]["how"] == "applied after deferral"


def test_a_build_that_fails_leaves_the_old_engine_and_says_so():
    cfg = GuardConfig.load(None)

    def broken(mode, values):
        raise ValueError("no stable gain for these values")

    est = Estimators(lambda mode: FakeEngine(mode, [(0.0, 0, False)]), "monitor", broken,
                     base_model=model_values_of(cfg), background=True)
    h = Harness([DetectStage(est), ParamsStage(cfg, est), Events()], mode="monitor")
    h.ev = h.guard.stages[-1]
    h.from_vehicle(heartbeat())
    _fly(h, 1.0, 1.2)
    engine = est.get(1).engine
    answer(h, {"MPC_XY_P": 0.5, "MPC_XY_VEL_P_ACC": 2.0, "MPC_Z_P": 1.0, "MPC_Z_VEL_P_ACC": 4.0})
    _wait_built(None, est)
    _fly(h, 1.2, 1.3)
    assert est.get(1).engine is engine
    failed = h.ev("model_failed")
    assert len(failed) == 1 and "no stable gain" in failed[0]["text"]
