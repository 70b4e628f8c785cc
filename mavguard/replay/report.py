"""The replay's report: one paragraph on what was analysed, the timeline, the tables."""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from .analysis import metrics, onsets, transitions
from .inventory import inventory, inventory_lines, msg_name
from .run import Replay


def _dur(s: Optional[float]) -> str:
    if s is None or not math.isfinite(s):
        return "?"
    return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min"


def paragraph(rep: Replay, reference_note: str = "") -> str:
    """What the file held, what could be analysed with which reference, what could not and why."""
    info = rep.info
    parts = []
    span = None if info.wall_start is None else info.wall_end - info.wall_start
    ver = []
    if info.frames_v1:
        ver.append(f"{info.frames_v1} MAVLink 1")
    if info.frames_v2:
        ver.append(f"{info.frames_v2} MAVLink 2")
    parts.append(f"{info.path}: {info.format} file, {info.records} records over {_dur(span)} "
                 f"({', '.join(ver) or 'no'} frames"
                 + (f", {info.signed} signed" if info.signed else "")
                 + (f", {info.garbage} non-frame byte runs" if info.garbage else "") + ").")
    skipped = reading_sentence(info)
    if skipped:
        parts.append(skipped)
    if info.error is not None:
        parts.append(f"The file breaks at byte offset {info.error_offset} ({info.error}); "
                     f"everything before it was analysed.")
    if not rep.vehicles:
        parts.append("No vehicle was found in it (no HEARTBEAT from an autopilot and no "
                     "LOCAL_POSITION_NED): nothing could be analysed.")
    for sysid, vr in sorted(rep.vehicles.items()):
        c = vr.counters
        tr = vr.track
        s = f"Vehicle {sysid} ({vr.autopilot}): {c['telemetry_samples']} LOCAL_POSITION_NED samples"
        if tr is not None and tr.n > 1:
            dt = np.diff(tr.t)
            dt = dt[dt > 0]
            rate = 1.0 / np.median(dt) if dt.size else float("nan")
            gaps = int(np.sum(dt > 0.5))
            gap_s = f", {gaps} gap{'s' if gaps > 1 else ''} > 0.5 s between analysed samples" if gaps else ""
            s += f" (median {rate:.0f} Hz{gap_s})"
        if c["reboots"]:
            s += f", {c['reboots']} reboot{'s' if c['reboots'] > 1 else ''}"
        s += "; reference: "
        if c["setpoints"] > c["setpoints_unusable"]:
            s += (f"the GCS's setpoints (SET_POSITION_TARGET_LOCAL_NED, {c['setpoints']} received"
                  + (f", {c['setpoints_unusable']} unusable" if c['setpoints_unusable'] else "") + ")")
        elif c["setpoints"]:
            s += f"none usable ({c['setpoints']} setpoints, all unusable: {', '.join(vr.ref_problems) or '?'})"
        else:
            s += "none (the log has no SET_POSITION_TARGET_LOCAL_NED or _GLOBAL_INT from a GCS)"
        s += "."
        est = c["estimated"]
        if est:
            s += (f" Analysed: {est} samples ({100.0 * est / max(1, c['telemetry_samples']):.0f}%), "
                  f"engine in {vr.mode} mode, {vr.engine_us:.0f} us a sample.")
        not_why = [f"{n} x {r}" for r, n in sorted(vr.pauses.items(), key=lambda kv: -kv[1])]
        if est < c["telemetry_samples"]:
            if not_why:
                s += f" Not analysed: {c['telemetry_samples'] - est} samples, while: {'; '.join(not_why[:4])}."
            elif not est:
                s += " Not analysed: the estimator needs the reference the vehicle tracks and none came."
            else:
                s += (f" Not analysed: {c['telemetry_samples'] - est} samples before the estimator first ran "
                      f"(the vehicle not yet tracking the GCS's setpoints, or no setpoint yet).")
        if c["out_of_order"]:
            s += f" {c['out_of_order']} samples out of order were ignored."
        parts.append(s)
    if reference_note:
        parts.append(reference_note)
    return " ".join(parts)


def _ids(counts: dict) -> str:
    return ", ".join(f"{msg_name(k) if k < 1 << 16 else k} (id {k}) x{v}" for k, v in
                     sorted(counts.items(), key=lambda kv: -kv[1])[:6]) + (" ..." if len(counts) > 6 else "")


def reading_sentence(info) -> str:
    """What reading skipped or could not verify, by kind (docs/replay.md, Real logs); "" if nothing."""
    parts = []
    if info.other_dialect:
        n = sum(info.other_dialect.values())
        parts.append(f"{n} frame{'s' if n > 1 else ''} of another dialect (a CRC_EXTRA not this dialect's: "
                     f"{_ids(info.other_dialect)})")
    if info.corrupt:
        parts.append(f"{info.corrupt} corrupt record{'s' if info.corrupt > 1 else ''}")
    if info.truncated:
        parts.append(f"{info.truncated} truncated record{'s' if info.truncated > 1 else ''}")
    if info.format == "tlog" and info.garbage:
        parts.append(f"{info.garbage} run{'s' if info.garbage > 1 else ''} of bytes that are no record")
    out = ""
    if parts:
        out = f"Reading skipped {'; '.join(parts)}: {info.skipped_bytes} bytes, and went on after each."
    if info.unknown_ids:
        n = sum(info.unknown_ids.values())
        out += (" " if out else "") + (f"{n} frame{'s' if n > 1 else ''} of ids this dialect does not know "
                                       f"were kept unverified: {_ids(info.unknown_ids)}.")
    return out


def contents(rep: Replay) -> Optional[dict]:
    """What the log holds (``inventory``), the guard's reboot counts with it."""
    if rep.info.contents is None:
        return None
    return inventory(rep.info.contents(), {s: vr.counters["reboots"] for s, vr in rep.vehicles.items()})


def vehicle_tables(rep: Replay) -> dict:
    """Per vehicle: transitions, metrics for the whole flight and from each onset."""
    out = {}
    for sysid, vr in sorted(rep.vehicles.items()):
        tr = vr.track
        if tr is None:
            out[sysid] = {"transitions": [], "metrics": {}, "onsets": []}
            continue
        ons = onsets(tr)
        whole = metrics(tr)
        per = []
        for k, t in enumerate(ons):
            end = ons[k + 1] if k + 1 < len(ons) else None
            per.append(metrics(tr, t, end))
        out[sysid] = {"transitions": transitions(tr), "onsets": ons, "metrics": {"whole": whole, "from_onset": per},
                      "restarts": tr.restarts}
    return out


def _f(x) -> str:
    return "       -" if x is None else f"{x:8.4f}"


def print_report(rep: Replay, tables: dict, out, reference_note: str = "", held: Optional[dict] = None) -> None:
    print(paragraph(rep, reference_note), file=out)
    if held is not None:
        print("", file=out)
        for line in inventory_lines(held):
            print(line, file=out)
    for sysid, tb in tables.items():
        print(f"\nvehicle {sysid}: flag timeline (vehicle clock)", file=out)
        if not tb["transitions"]:
            print("  (nothing analysed)", file=out)
            continue
        for f in tb["transitions"]:
            comp = ", compensated" if f["compensated"] else ""
            print(f"  t = {f['t']:8.2f} s  flag {f['flag']}  {f['name']}{comp}", file=out)
        print(f"  {'window':<26}{'samples':>8}{'Y_p [m]':>9}{'G_p [m]':>9}{'Y_xi':>9}{'G_xi':>9}", file=out)
        rows = [("whole flight", tb["metrics"]["whole"])]
        for m in tb["metrics"]["from_onset"]:
            end = "end" if m["to"] is None else f"{m['to']:.1f} s"
            rows.append((f"onset {m['from']:.2f} s -> {end}", m))
        for name, m in rows:
            print(f"  {name:<26}{m['samples']:>8}{_f(m['mae_p'])} {_f(m['std_p'])} {_f(m['mae_att'])} "
                  f"{_f(m['std_att'])}", file=out)
