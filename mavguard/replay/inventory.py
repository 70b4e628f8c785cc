"""What a log holds, whatever the guard could analyse in it: systems, modes, rates, setpoints.

A replay needs the GCS's SET_POSITION_TARGET_LOCAL_NED as the reference; many real
logs have none (a mission flown in AUTO, a manual flight).  This module reports
what such a log does hold, from the frames the reader kept (``Contents``: one row
per frame, the arrays the tlog index already has; an MCAP's frames are collected one
by one):

* the systems, by their HEARTBEATs: sysid/compid, autopilot, vehicle type (a vehicle:
  autopilot not INVALID and type not GCS);
* the modes each vehicle flew and for how long (HEARTBEAT custom_mode, PX4's and
  ArduPilot's names: ``proxy.autopilot.mode_name``, pymavlink's ``*_MODE`` enums for
  ArduPilot's planes, rovers, subs and trackers) and armed time;
* message counts and mean rates per sender and id;
* setpoint sources (which sender sent which setpoint message) and mission items;
* the vehicles' echoes of the target they fly (POSITION_TARGET_LOCAL_NED,
  POSITION_TARGET_GLOBAL_INT, ATTITUDE_TARGET);
* signed frames, and reboots (the guard's count, from time_boot_ms going back).

It decides nothing the guard decides; it only counts.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as _dialect

from ..protocol.messages import Heartbeat
from ..proxy.autopilot import AUTOPILOT_ARDUPILOT, AUTOPILOT_INVALID, MAV_TYPE_GCS, mode_name

__all__ = ["Contents", "inventory", "inventory_lines", "SETPOINT_IDS", "ECHO_IDS", "MISSION_IDS"]

SETPOINT_IDS = {84: "SET_POSITION_TARGET_LOCAL_NED", 86: "SET_POSITION_TARGET_GLOBAL_INT",
                82: "SET_ATTITUDE_TARGET"}
ECHO_IDS = {85: "POSITION_TARGET_LOCAL_NED", 87: "POSITION_TARGET_GLOBAL_INT", 83: "ATTITUDE_TARGET"}
MISSION_IDS = {39: "MISSION_ITEM", 73: "MISSION_ITEM_INT"}
_ARMED = 0x80
_PLANE_TYPES = frozenset((1, 19, 20, 21, 22, 23, 24, 25))  # fixed wing, the VTOLs
_ARDU_ENUM = {**{t: "PLANE_MODE" for t in _PLANE_TYPES}, 10: "ROVER_MODE", 11: "ROVER_MODE",
              12: "SUB_MODE", 5: "TRACKER_MODE"}


def _enum_name(enum: str, value: Optional[int], prefix: str) -> str:
    e = _dialect.enums.get(enum, {}).get(value)
    return e.name[len(prefix):].lower() if e is not None and e.name.startswith(prefix) else str(value)


def msg_name(msgid: int) -> str:
    cls = _dialect.mavlink_map.get(msgid)
    return cls.msgname if cls is not None else f"UNKNOWN_{msgid}"


def _mode(autopilot: int, mav_type: int, custom_mode: int) -> str:
    enum = _ARDU_ENUM.get(mav_type) if autopilot == AUTOPILOT_ARDUPILOT else None
    if enum is not None:
        e = _dialect.enums[enum].get(custom_mode)
        return e.name[len(enum) + 1:].lower() if e is not None else f"mode {custom_mode}"
    return mode_name(autopilot, mav_type, custom_mode)


@dataclass
class Contents:
    """One row per frame kept by the reader, in file order; HEARTBEATs decoded."""

    t: np.ndarray  # receive time [s, epoch]
    msgid: np.ndarray
    sysid: np.ndarray
    compid: np.ndarray
    signed: np.ndarray  # bool
    hb_rows: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # rows of the HEARTBEATs
    heartbeats: list = field(default_factory=list)  # their messages (protocol.messages.Heartbeat)


class ContentsBuilder:
    """Frames one by one (an MCAP's) -> ``Contents``."""

    def __init__(self):
        self.rows: list = []
        self.hb_rows: list = []
        self.heartbeats: list = []

    def add(self, t: float, frame) -> None:
        if frame.msgid == Heartbeat.MSG_ID:
            try:
                self.heartbeats.append(Heartbeat.from_payload(frame.payload))
            except Exception:  # a HEARTBEAT that does not decode is still a frame
                pass
            else:
                self.hb_rows.append(len(self.rows))
        self.rows.append((t, frame.msgid, frame.sysid, frame.compid, bool(frame.signed)))

    def build(self) -> Contents:
        a = np.array(self.rows, dtype=np.float64).reshape(-1, 5)
        return Contents(a[:, 0], a[:, 1].astype(np.int64), a[:, 2].astype(np.int64), a[:, 3].astype(np.int64),
                        a[:, 4] > 0, np.array(self.hb_rows, np.int64), self.heartbeats)


def _who(s: int, c: int) -> str:
    return f"{s}/{c}"


def _modes(t: np.ndarray, hbs: list, t_end: float) -> list[dict]:
    """Stretches of one mode and arming state, from one vehicle's HEARTBEATs."""
    out: list[dict] = []
    for tk, hb in zip(t.tolist(), hbs):
        key = (_mode(hb.autopilot, hb.type, hb.custom_mode), bool(hb.base_mode & _ARMED))
        if out and (out[-1]["mode"], out[-1]["armed"]) == key:
            continue
        if out:
            out[-1]["seconds"] = round(tk - out[-1]["from"], 3)
        out.append({"mode": key[0], "armed": key[1], "from": round(tk, 3), "seconds": 0.0})
    if out:
        out[-1]["seconds"] = round(max(0.0, t_end - out[-1]["from"]), 3)
    return out


def inventory(c: Contents, reboots: Optional[dict] = None) -> dict:
    """What the log holds (JSON-ready); ``reboots``: sysid -> the guard's reboot count."""
    n = int(c.t.size)
    t0 = float(c.t[0]) if n else None
    span = float(c.t[-1] - c.t[0]) if n > 1 else 0.0
    systems: dict = {}  # "sysid/compid" -> what its HEARTBEATs say
    by_sender: dict = {}
    hb_t = c.t[c.hb_rows] if c.hb_rows.size else np.zeros(0)
    hb_who = list(zip(c.sysid[c.hb_rows].tolist(), c.compid[c.hb_rows].tolist()))
    for (s, comp), hb in zip(hb_who, c.heartbeats):
        by_sender.setdefault((s, comp), []).append(hb)
    for (s, comp), hbs in by_sender.items():
        last = hbs[-1]
        vehicle = last.autopilot != AUTOPILOT_INVALID and last.type != MAV_TYPE_GCS
        systems[_who(s, comp)] = {
            "sysid": s, "compid": comp, "role": "vehicle" if vehicle else ("gcs" if last.type == MAV_TYPE_GCS
                                                                          else "other"),
            "autopilot": _enum_name("MAV_AUTOPILOT", last.autopilot, "MAV_AUTOPILOT_"),
            "type": _enum_name("MAV_TYPE", last.type, "MAV_TYPE_"), "heartbeats": len(hbs)}
    vehicles = {v["sysid"] for v in systems.values() if v["role"] == "vehicle"}
    modes = {}
    for (s, comp), hbs in by_sender.items():
        if systems[_who(s, comp)]["role"] != "vehicle":
            continue
        rows = [k for k, w in enumerate(hb_who) if w == (s, comp)]
        stretches = _modes(hb_t[rows] - t0, hbs, span)
        totals: dict = {}
        for st in stretches:
            totals[st["mode"]] = totals.get(st["mode"], 0.0) + st["seconds"]
        armed = sum(st["seconds"] for st in stretches if st["armed"])
        modes[_who(s, comp)] = {"stretches": stretches, "seconds_by_mode": totals, "armed_seconds": armed}
    # counts per (sender, msgid), one pass over the rows
    key = (c.sysid << 32) | (c.compid << 24) | c.msgid
    keys, counts = np.unique(key, return_counts=True) if n else (np.zeros(0, np.int64), np.zeros(0, np.int64))
    rates: dict = {}
    setpoints: dict = {}
    missions: dict = {}
    echoes: dict = {}
    for k, cnt in zip(keys.tolist(), counts.tolist()):
        s, comp, mid = k >> 32, (k >> 24) & 0xFF, k & 0xFFFFFF
        who, name = _who(s, comp), msg_name(mid)
        rates.setdefault(who, {})[name] = {"msgid": mid, "count": cnt,
                                           "hz": round(cnt / span, 3) if span > 0 else None}
        if mid in SETPOINT_IDS:
            setpoints.setdefault(who, {})[name] = cnt
        if mid in MISSION_IDS:
            missions.setdefault(who, {})[name] = cnt
        if mid in ECHO_IDS:
            echoes.setdefault(who, {})[name] = cnt
    for who in setpoints:
        s = int(who.split("/")[0])
        setpoints[who] = {"from_vehicle": s in vehicles, "messages": setpoints[who]}
    return {"frames": n, "span_s": round(span, 3), "systems": systems, "modes": modes, "rates": rates,
            "setpoint_sources": setpoints, "missions": missions, "echoes": echoes,
            "signed": int(c.signed.sum()), "reboots": {str(k): v for k, v in (reboots or {}).items()}}


def _dur(s: float) -> str:
    return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min"


def inventory_lines(inv: dict, top: int = 8) -> list[str]:
    """The inventory as text, one line per fact."""
    out = [f"The log holds {inv['frames']} frames over {_dur(inv['span_s'])}"
           + (f", {inv['signed']} signed" if inv["signed"] else ", none signed") + "."]
    for who, s in sorted(inv["systems"].items(), key=lambda kv: (kv[1]["sysid"], kv[1]["compid"])):
        out.append(f"  system {who}: {s['role']}, autopilot {s['autopilot']}, type {s['type']}, "
                   f"{s['heartbeats']} HEARTBEATs")
    for who, m in inv["modes"].items():
        flown = ", ".join(f"{k} {_dur(v)}" for k, v in sorted(m["seconds_by_mode"].items(), key=lambda kv: -kv[1]))
        out.append(f"  vehicle {who} modes: {flown or 'none'}; armed {_dur(m['armed_seconds'])}; "
                   f"{len(m['stretches'])} mode stretch{'es' if len(m['stretches']) != 1 else ''}")
    for s, n in inv["reboots"].items():
        if n:
            out.append(f"  vehicle {s}: {n} reboot{'s' if n > 1 else ''} (time_boot_ms going back)")
    if inv["setpoint_sources"]:
        for who, sp in inv["setpoint_sources"].items():
            msgs = ", ".join(f"{k} {v}" for k, v in sp["messages"].items())
            out.append(f"  setpoints from {who}{' (a vehicle)' if sp['from_vehicle'] else ''}: {msgs}")
    else:
        out.append("  setpoints: none (no SET_POSITION_TARGET_* or SET_ATTITUDE_TARGET from any sender)")
    for who, ms in inv["missions"].items():
        out.append(f"  mission items from {who}: " + ", ".join(f"{k} {v}" for k, v in ms.items()))
    for who, e in inv["echoes"].items():
        out.append(f"  target echoes from {who}: " + ", ".join(f"{k} {v}" for k, v in e.items()))
    for who, r in sorted(inv["rates"].items(), key=lambda kv: -sum(x["count"] for x in kv[1].values())):
        items = sorted(r.items(), key=lambda kv: -kv[1]["count"])
        shown = ", ".join(f"{k} {v['hz']:g} Hz" if v["hz"] is not None else f"{k} x{v['count']}"
                          for k, v in items[:top])
        more = f" (+{len(items) - top} more ids)" if len(items) > top else ""
        out.append(f"  rates from {who} ({sum(v['count'] for v in r.values())} frames, {len(items)} ids): "
                   f"{shown}{more}")
    return out
