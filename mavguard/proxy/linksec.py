"""Link security: the signing key, its timestamp across restarts, and the gate that
decides which GCS frames may reach a signed vehicle.

Key (``load_key_file``): a file holding either 64 hex digits (the 32-byte key) or a
passphrase, hashed as MAVProxy's ``signing setup`` does (``MAVProxy/modules/
mavproxy_signing.py``, ``SigningModule.passphrase_to_key``: SHA-256 of the ASCII
passphrase), so ``signing setup PASSPHRASE`` on the vehicle and the same passphrase in
the guard's key file give the same key.  A file that group or others can read is
accepted with a warning (the key is the link's only secret).

Timestamp (``SigningState``): the spec ("Message Signing", Timestamp Handling) asks a
signer to store its timestamp regularly (at least once a minute) and to start from
the larger of its clock and the stored value.  The guard writes the largest
timestamp it signed or accepted every ``interval`` wall seconds and at exit (atomic:
a temporary file, fsync, rename) and starts from ``max(now, stored + margin)``, the
margin covering what it may have signed after the last write before a crash
(``margin_ticks``).  So a restarted guard never signs below what it signed before,
even if the clock went back, and the vehicle never takes its frames for replays.

Gate (``GcsGate``): with a key, every frame from the GCS side is checked before the
forwarding loop sees it (so before it is forwarded, recorded or estimated on):

    signed, signature good, timestamp newer than its stream's    forwarded unchanged
    unsigned                                                      dropped ("unsigned"),
                                                                  or with the "local" policy
                                                                  signed by the guard
    signature does not match the key (forged, another key)        dropped ("bad_signature")
    timestamp not newer than its stream's last (a replay)         dropped ("replayed")
    a new stream more than a minute behind local time             dropped ("old_timestamp")
    a link id the configuration does not list                     dropped ("unknown_link")
    SETUP_SIGNING (it carries a key)                              dropped ("setup_signing")
    bytes that are no frame                                       dropped ("not_a_frame")

A stream is the spec's (sysid, compid, link id): several GCS links (link ids) each
keep their own replay state (``protocol.signing.Verifier``).  SETUP_SIGNING is
dropped from both sides with or without a key (``strip_setup_signing``): a key is
provisioned over a wire to the vehicle, never through the proxy, and never recorded.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import tempfile
from typing import Callable, Optional

from mavguard.protocol.errors import LocalProtocolError
from mavguard.protocol.frames import MAGIC_V2, CrcStatus, Frame, split
from mavguard.protocol.signing import (
    TICKS_PER_SECOND,
    Signer,
    Verdict,
    Verifier,
    mavlink_timestamp,
    signature_valid,
)

__all__ = ["SETUP_SIGNING", "DROP_REASONS", "POLICIES", "SigningError", "passphrase_to_key", "parse_key_text",
           "load_key_file", "SigningState", "margin_ticks", "start_timestamp", "GcsGate", "VehicleGate",
           "GatedLink", "SigningStage"]

SETUP_SIGNING = 256
#: msgid 256 as it appears in a v2 header (little-endian, 3 bytes): no frame of that id
#: can be in a datagram that lacks these bytes
_SETUP_BYTES = (SETUP_SIGNING).to_bytes(3, "little")
DROP_REASONS = ("unsigned", "bad_signature", "replayed", "old_timestamp", "unknown_link", "setup_signing",
                "not_a_frame")
#: the unsigned-GCS-frame policy: "reject" (default) or "local"
POLICIES = ("reject", "local")
#: the link id the guard signs accepted unsigned GCS frames with (policy "local"); its
#: own frames use 1 (to the vehicle) and 2 (to the GCS), guard.py
LINK_ON_BEHALF = 3
_VERDICT_REASON = {Verdict.UNSIGNED: "unsigned", Verdict.BAD_SIGNATURE: "bad_signature",
                   Verdict.REPLAY: "replayed", Verdict.TOO_OLD: "old_timestamp",
                   Verdict.TOO_NEW: "old_timestamp", Verdict.MALFORMED: "not_a_frame"}


class SigningError(ValueError):
    """A key or state file cannot be used (the user's to fix): one line."""


# -- the key ---------------------------------------------------------------------------

def passphrase_to_key(passphrase: str) -> bytes:
    """MAVProxy's ``signing setup``: SHA-256 of the ASCII passphrase."""
    try:
        raw = passphrase.encode("ascii")
    except UnicodeEncodeError:
        raise SigningError("a signing passphrase must be ASCII (MAVProxy's signing setup hashes its ASCII bytes)") \
            from None
    return hashlib.sha256(raw).digest()


def parse_key_text(text: str, what: str) -> bytes:
    """64 hex digits -> those 32 bytes; any other non-empty line -> ``passphrase_to_key``."""
    s = text.strip()
    if not s:
        raise SigningError(f"{what} is empty: put 64 hex digits or a passphrase in it")
    if "\n" in s:
        raise SigningError(f"{what} holds more than one line: put 64 hex digits or a passphrase on one line")
    if len(s) == 64:
        try:
            return bytes.fromhex(s)
        except ValueError:
            pass
    return passphrase_to_key(s)


def load_key_file(path: str) -> tuple[bytes, list[str]]:
    """(key, warnings) from a key file; ``SigningError`` if it cannot be used."""
    try:
        st = os.stat(path)
        with open(path, encoding="utf-8") as f:
            text = f.read(4096)
    except FileNotFoundError:
        raise SigningError(f"signing key file {path!r} does not exist") from None
    except IsADirectoryError:
        raise SigningError(f"signing key file {path!r} is a directory") from None
    except UnicodeDecodeError:
        raise SigningError(f"signing key file {path!r} is not text: put 64 hex digits or a passphrase in it") from None
    except OSError as exc:
        raise SigningError(f"cannot read signing key file {path!r}: {exc.strerror}") from None
    key = parse_key_text(text, f"signing key file {path!r}")
    warnings = []
    if st.st_mode & (stat.S_IRGRP | stat.S_IROTH):
        who = " and ".join(w for w, bit in (("group", stat.S_IRGRP), ("others", stat.S_IROTH)) if st.st_mode & bit)
        warnings.append(f"signing key file {path} is readable by {who} (mode {stat.S_IMODE(st.st_mode):o}); "
                        f"chmod 600 it")
    return key, warnings


# -- the timestamp across restarts -------------------------------------------------------

def margin_ticks(interval: float) -> int:
    """What a guard may have signed beyond its last stored timestamp before a crash:
    timestamps follow the clock (``Signer``: max(clock, previous + 1)), so at most the
    wall time of one write interval, plus one second for the write itself; after a
    clock step back they advance one tick per frame, far less."""
    return int((interval + 1.0) * TICKS_PER_SECOND)


def start_timestamp(stored: Optional[int], interval: float, now: Optional[int] = None) -> int:
    """The first timestamp a (re)started guard may sign with: max(now, stored + margin)."""
    now = mavlink_timestamp() if now is None else now
    return now if stored is None else max(now, stored + margin_ticks(interval))


class SigningState:
    """The signing timestamp on disk: one small JSON file, replaced atomically."""

    def __init__(self, path: str):
        self.path = path
        self.saved: Optional[int] = None
        self.error: Optional[str] = None

    def load(self) -> Optional[int]:
        """The stored timestamp, None if there is no file yet; ``SigningError`` if it is unreadable
        (starting from the clock could sign below it: the user decides)."""
        try:
            with open(self.path, encoding="utf-8") as f:
                doc = json.load(f)
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            why = getattr(exc, "strerror", None) or "not the guard's JSON"
            raise SigningError(f"cannot read signing state {self.path!r} ({why}); remove it to start "
                            f"from the clock") from None
        ts = doc.get("timestamp") if isinstance(doc, dict) else None
        if not isinstance(ts, int) or isinstance(ts, bool) or not 0 <= ts < 1 << 48:
            raise SigningError(f"signing state {self.path!r} has no valid timestamp; remove it to start from the clock")
        self.saved = ts
        return ts

    def save(self, timestamp: int) -> bool:
        """Write ``timestamp`` (never below what was written); False on an I/O error."""
        if self.saved is not None and timestamp <= self.saved:
            return True
        d = os.path.dirname(os.path.abspath(self.path))
        tmp = None
        try:
            fd, tmp = tempfile.mkstemp(prefix=".signing-", dir=d)
            with os.fdopen(fd, "w") as f:
                json.dump({"timestamp": int(timestamp), "units": "10 us since 2015-01-01 UTC"}, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
            tmp = None
        except OSError as exc:
            self.error = f"{exc.strerror or exc}"
            return False
        finally:
            if tmp is not None:
                try:
                    os.unlink(tmp)
                except OSError:
                    pass
        self.saved = int(timestamp)
        self.error = None
        return True


# -- the gates ----------------------------------------------------------------------------

class _Counts:
    def __init__(self):
        self.dropped = dict.fromkeys(DROP_REASONS, 0)
        self.forwarded = 0  # frames checked and passed
        self.signed_on_behalf = 0  # unsigned frames the guard signed (policy "local")

    def total_dropped(self) -> int:
        return sum(self.dropped.values())


def strip_setup_signing(data: bytes, counts: _Counts) -> Optional[bytes]:
    """``data`` without SETUP_SIGNING frames (and, in a datagram that has the id's bytes,
    without non-frame bytes, which could be a damaged one); None if nothing is left."""
    if _SETUP_BYTES not in data:
        return data
    items = split(data)
    kept = []
    for it in items:
        if type(it) is not Frame:
            counts.dropped["not_a_frame"] += 1
        elif it.msgid == SETUP_SIGNING:
            counts.dropped["setup_signing"] += 1
        else:
            kept.append(it.raw)
    if len(kept) == len(items):
        return data
    return b"".join(kept) or None


class VehicleGate:
    """Vehicle -> GCS: only SETUP_SIGNING is dropped (the GCS verifies the rest itself)."""

    def __init__(self):
        self.counts = _Counts()

    def __call__(self, data: bytes) -> Optional[bytes]:
        return strip_setup_signing(data, self.counts)


class GcsGate:
    """GCS -> vehicle: with a key, only authenticated frames pass (module docstring)."""

    def __init__(self, key: Optional[bytes] = None, *, policy: str = "reject", local: bool = False,
                 link_ids=(), initial_timestamp: int = 0, clock=None):
        if policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}")
        self.key = key
        self.policy = policy
        self.local = local
        #: unsigned frames are signed and passed: the "local" policy on a local link
        self.sign_unsigned = key is not None and policy == "local" and local
        self.link_ids = frozenset(int(x) for x in link_ids)
        self.verifier = Verifier(key, clock=clock) if key is not None else None
        self.signer = (Signer(key, LINK_ON_BEHALF, clock=clock, initial_timestamp=initial_timestamp)
                       if self.sign_unsigned else None)
        self.counts = _Counts()

    def __call__(self, data: bytes) -> Optional[bytes]:
        ver = self.verifier
        if ver is None:
            return strip_setup_signing(data, self.counts)
        n = len(data)
        # the common case: one signed MAVLink 2 frame per datagram (and each stream frame)
        if n >= 25 and data[0] == MAGIC_V2 and data[2] == 1 and n == 25 + data[1]:
            msgid = data[7] | (data[8] << 8) | (data[9] << 16)
            return data if self._frame_ok(Frame(data, 0, n, msgid, CrcStatus.UNKNOWN)) else None
        items = split(data)
        out = []
        changed = False
        for it in items:
            if type(it) is not Frame:
                self.counts.dropped["not_a_frame"] += 1
                changed = True
                continue
            if not it.signed and it.msgid != SETUP_SIGNING and self.signer is not None:
                try:
                    out.append(self.signer.sign(it.raw))
                except LocalProtocolError:  # MAVLink 1, or an id whose CRC_EXTRA is unknown
                    self.counts.dropped["unsigned"] += 1
                else:
                    self.counts.signed_on_behalf += 1
                changed = True
                continue
            if self._frame_ok(it):
                out.append(it.raw)
            else:
                changed = True
        if not changed:
            return data
        return b"".join(out) or None

    def _frame_ok(self, frame: Frame) -> bool:
        d = self.counts.dropped
        if frame.msgid == SETUP_SIGNING:
            d["setup_signing"] += 1
            return False
        if not frame.signed:
            d["unsigned"] += 1
            return False
        if self.link_ids and frame.link_id not in self.link_ids:
            d["bad_signature" if not signature_valid(frame, self.key) else "unknown_link"] += 1
            return False
        verdict = self.verifier.verify(frame)
        if verdict is Verdict.OK:
            self.counts.forwarded += 1
            return True
        d[_VERDICT_REASON[verdict]] += 1
        return False

    @property
    def streams(self) -> int:
        return 0 if self.verifier is None else len(self.verifier.streams)


class GatedLink:
    """A transport whose received datagrams pass a gate first (``gate(data) -> data | None``).

    The forwarding loop uses it as the transport itself: what the gate drops is never
    forwarded, queued for the stages or recorded."""

    MAX_DROPS_PER_CALL = 64  # the loop returns to its other descriptors during a flood

    def __init__(self, inner, gate: Callable[[bytes], Optional[bytes]]):
        self.inner = inner
        self.gate = gate

    def __getattr__(self, name):  # url, peers, local_address, fileno, send, close, endpoint ...
        return getattr(self.inner, name)

    def fileno(self) -> int:
        return self.inner.fileno()

    def send(self, data: bytes) -> None:
        self.inner.send(data)

    def recv_one(self) -> Optional[bytes]:
        recv, gate = self.inner.recv_one, self.gate
        for _ in range(self.MAX_DROPS_PER_CALL):
            data = recv()
            if data is None:
                return None
            data = gate(data)
            if data is not None:
                return data
        return None

    def recv(self, limit: int = 64) -> list:
        out = []
        for data, addr in self.inner.recv(limit):
            data = self.gate(data)
            if data is not None:
                out.append((data, addr))
        return out

    def counters(self) -> dict:
        c = self.inner.counters()
        counts = getattr(self.gate, "counts", None)
        if counts is not None:
            c["dropped"] = dict(counts.dropped)
        return c


# -- the stage: persistence, status, reports ------------------------------------------------

class SigningStage:
    """Writes the signing timestamp (every ``interval`` wall s and at exit), puts the
    gates' counts in the status document (``status`` hook: add it before the record
    stage) and reports drops (a log event when the counts change, at most every
    ``report_interval``; a STATUSTEXT to the GCS the first time each reason drops)."""

    def __init__(self, gcs_gate: GcsGate, vehicle_gate: VehicleGate, state: Optional[SigningState] = None,
                 interval: float = 10.0, report_interval: float = 5.0, key_source: Optional[str] = None):
        self.gcs_gate = gcs_gate
        self.vehicle_gate = vehicle_gate
        # not "state": the guard calls a stage's attribute of a hook's name on every sample
        self.timestamps = state
        self.interval = interval
        self.report_interval = report_interval
        self.key_source = key_source
        self.guard = None
        self._next_save: Optional[float] = None
        self._next_report = 0.0
        self._reported: dict = {}
        self._told: set = set()
        self._save_warned = False

    def attach(self, guard) -> None:
        self.guard = guard

    def timestamp(self) -> int:
        """The largest timestamp the guard signed or accepted so far."""
        g = self.guard
        vals = [0]
        for s in (getattr(g, "signer_vehicle", None), getattr(g, "signer_gcs", None), self.gcs_gate.signer):
            if s is not None:
                vals.append(s.timestamp)
        for v in (getattr(g, "verifier", None), self.gcs_gate.verifier):
            if v is not None:
                vals.append(v.timestamp)
        return max(vals)

    def save(self) -> None:
        st = self.timestamps
        if st is None:
            return
        if not st.save(self.timestamp()) and not self._save_warned and self.guard is not None:
            self._save_warned = True
            self.guard.event("signing_state_unwritable",
                             f"mavguard: cannot write signing state {st.path}: {st.error}"[:150], "error",
                             statustext=False, path=st.path, error=st.error)

    def document(self) -> dict:
        gg, vg = self.gcs_gate, self.vehicle_gate
        return {"key": self.key_source, "policy": gg.policy, "local_link": gg.local,
                "signs_unsigned": gg.sign_unsigned, "link_ids": sorted(gg.link_ids) or None,
                "streams": gg.streams, "forwarded_verified": gg.counts.forwarded,
                "signed_on_behalf": gg.counts.signed_on_behalf,
                "dropped_from_gcs": dict(gg.counts.dropped), "dropped_from_vehicle": dict(vg.counts.dropped),
                "timestamp": self.timestamp(), "state_file": None if self.timestamps is None else self.timestamps.path,
                "state_saved": None if self.timestamps is None else self.timestamps.saved}

    # -- hooks ------------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        if self.timestamps is not None:
            if self._next_save is None:
                self._next_save = now + self.interval
            elif now >= self._next_save:
                self._next_save = now + self.interval
                self.save()
        if now >= self._next_report:
            self._report(now)

    def _report(self, now: float) -> None:
        g = self.guard
        cur = {"gcs": dict(self.gcs_gate.counts.dropped), "vehicle": dict(self.vehicle_gate.counts.dropped)}
        if g is None or cur == self._reported or not (any(cur["gcs"].values()) or any(cur["vehicle"].values())):
            return
        self._reported = cur
        self._next_report = now + self.report_interval
        new = [r for r, n in cur["gcs"].items() if n and r not in self._told]
        self._told.update(new)
        total = sum(cur["gcs"].values())
        parts = ", ".join(f"{r} {n}" for r, n in cur["gcs"].items() if n)
        g.event("signing_dropped", f"mavguard: dropped {total} GCS frames ({parts})"[:150],
                "warning", statustext=bool(new), dropped_from_gcs=cur["gcs"], dropped_from_vehicle=cur["vehicle"])

    def status(self, doc: dict) -> None:
        doc["signing"] = self.document()

    def done(self) -> None:
        self.save()


# -- what the daemon builds -----------------------------------------------------------------

class Signing:
    """The signing set-up of one proxy run (``setup``): key, first timestamp, gates, stage."""

    def __init__(self, key, source, state, start_ts, gcs_gate, vehicle_gate, stage, warnings):
        self.key = key
        self.source = source  # "file PATH", "--signing-key", None
        self.state = state
        self.start_timestamp = start_ts
        self.gcs_gate = gcs_gate
        self.vehicle_gate = vehicle_gate
        self.stage = stage
        self.warnings = warnings

    def info(self) -> dict:
        """For the ready line: where the key came from (never the key), the policy, the state."""
        g = self.gcs_gate
        return {"signing": self.key is not None, "signing_key": self.source, "unsigned_gcs": g.policy,
                "unsigned_gcs_signed": g.sign_unsigned,
                "signing_state": None if self.state is None else self.state.path}


def _hex_key(text: str) -> bytes:
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise SigningError("--signing-key must be 64 hex digits (32 bytes)") from None
    if len(key) != 32:
        raise SigningError(f"--signing-key must be 64 hex digits (32 bytes), got {len(text)} digits")
    return key


def setup(key_hex: Optional[str], key_file: Optional[str], state_file: Optional[str], section,
          config_dir: Optional[str], local_link: bool) -> Signing:
    """The key (``--signing-key`` HEX, ``--signing-key-file``, else ``[signing] key_file``),
    the state file (``--signing-state``, ``[signing] state_file``, else KEY_FILE.state),
    the first timestamp and the gates.  ``SigningError`` for the user's mistakes."""
    def rel(p):
        return p if not p or os.path.isabs(p) or config_dir is None else os.path.join(config_dir, p)

    policy = getattr(section, "unsigned_gcs", "reject")
    link_ids = getattr(section, "link_ids", None) or ()
    interval = float(getattr(section, "state_interval", 10.0))
    if key_hex is not None and key_file is not None:
        raise SigningError("give --signing-key or --signing-key-file, not both")
    warnings: list[str] = []
    key = source = None
    if key_hex is not None:
        key, source = _hex_key(key_hex), "--signing-key"
    else:
        if key_file is None:
            key_file = rel(getattr(section, "key_file", None))
        if key_file:
            key, warnings = load_key_file(key_file)
            source = f"file {key_file}"
    if state_file is None:
        state_file = rel(getattr(section, "state_file", None)) or (key_file + ".state" if key_file and key else None)
    state = None
    start = 0
    if key is not None:
        if state_file:
            d = os.path.dirname(os.path.abspath(state_file))
            if not os.path.isdir(d):
                raise SigningError(f"cannot keep the signing state in {state_file}: directory {d} does not exist")
            state = SigningState(state_file)
            start = start_timestamp(state.load(), interval)
            if not state.save(start):
                warnings.append(f"cannot write signing state {state_file}: {state.error}; timestamps are not "
                                "kept across restarts")
        else:
            start = mavlink_timestamp()
            warnings.append("no signing state file: a restarted guard may sign below its last timestamp "
                            "(give --signing-state FILE or [signing] state_file)")
        if policy == "local" and not local_link:
            warnings.append("[signing] unsigned_gcs = 'local' but the GCS link is reachable from other "
                            "machines: unsigned GCS frames are dropped")
    elif state_file and key_hex is None and key_file is None:
        state_file = None
    gcs_gate = GcsGate(key, policy=policy, local=local_link, link_ids=link_ids, initial_timestamp=start)
    vehicle_gate = VehicleGate()
    stage = SigningStage(gcs_gate, vehicle_gate, state, interval=interval, key_source=source)
    return Signing(key, source, state, start, gcs_gate, vehicle_gate, stage, warnings)
