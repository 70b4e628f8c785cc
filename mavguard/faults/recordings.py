"""The guard's recordings of a faulted flight read back: every record readable, the
counts the guard's summary gives."""

from __future__ import annotations

import struct
from pathlib import Path

__all__ = ["check_recordings"]


def check_recordings(mcap_path: Path, tlog_path: Path, summary: dict) -> dict:
    """Read the guard's MCAP (the mcap library, and mavguard's reader) and tlog (mavguard's
    reader and pymavlink) back; AssertionError if one does not read to its end or its
    counts differ from what the guard's summary says it wrote.  Returns the figures.

    pymavlink's tlog reader (``mavutil.mavlogfile``) starts each record by reading
    ``bytes_needed()`` bytes, 12 after a MAVLink 2 frame: a MAVLink 1 frame shorter than
    that (payload under 4 bytes: a MAVLink 1 PARAM_REQUEST_LIST, or the fuzz's
    valid-by-chance frames of unknown ids) takes the first byte of the next record's
    timestamp with it and pymavlink loses its place for a record or more.  The guard
    writes those frames as they were flown, so pymavlink reads here a copy without them
    (``short_v1_frames`` counts them): every other record must read, no BAD_DATA."""
    from mcap.reader import make_reader
    from pymavlink import mavutil

    from mavguard.recording import iter_mcap_records
    from mavguard.recording.tlog import iter_tlog

    rec = summary["recording"]
    records = short = 0
    for _, fr in iter_tlog(tlog_path):  # streamed: a 10^6-datagram fuzz records ~10^7 frames
        records += 1
        short += fr[0] == 0xFE and len(fr) < 12
    assert records == rec["tlog"]["records"], (records, rec["tlog"])
    path = Path(tlog_path)
    if short:
        path = path.with_suffix(".without-short-v1.tlog")
        pack = struct.Struct(">Q").pack
        with open(path, "wb") as f:
            for t, fr in iter_tlog(tlog_path):
                if not (fr[0] == 0xFE and len(fr) < 12):
                    f.write(pack(t) + bytes(fr))
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    n = 0
    try:
        while True:
            m = conn.recv_match()
            if m is None:
                break
            assert m.get_type() != "BAD_DATA", f"pymavlink could not read record {n} of {path}"
            n += 1
    finally:
        conn.close()
    assert n == records - short, (n, records, short)
    with open(mcap_path, "rb") as f:
        reader = make_reader(f)
        total = sum(1 for _ in reader.iter_messages())
        stats = reader.get_summary().statistics
    assert total == stats.message_count == rec["mcap"]["messages"], (total, stats.message_count, rec["mcap"])
    json_records = sum(1 for _ in iter_mcap_records(mcap_path))
    return {"tlog_records": records, "mcap_messages": total, "mcap_json_records": json_records,
            "short_v1_frames": short}
