"""When a setpoint the vehicle was sent is in force there (docs/theory.md, section 17).

The guard reports every setpoint it sends with the vehicle time it estimates for the
send (``Engine.forwarded``); the setpoint reaches the vehicle ``latency`` later, and is
in force from then until the next one arrives.  Over the step from one telemetry
sample to the next the vehicle therefore flies a sequence of setpoints, each for a part
of the step.  The observers' discretisation takes the command over a step at its two
ends (a first-order hold); with the setpoint changing within the step, each end takes
the time-weighted mean of the commands of the setpoints in force, weighted by the part
of the step each was in force.  That mean is exact for the step's velocity increment
(the integral of the command) and leaves a position error of at most
|du| h^2 / 8 (h the step, du the change of the command), against |du| h / 2 in
velocity when a whole step is given to one setpoint, as the rule before this one did
(the last one sent before the step's middle).

That matters for the compensation: the correction of sample k leaves the guard after
it, and arrives a link latency later.  Taken in force for the whole step, its late part
reads as an attack of the same size, which the next correction cancels: a loop whose
gain is the late fraction of the step.  In process (docs/theory.md 17) a delivery
0.4 of a step late rings at 7-8 Hz, and 0.8 of a step late diverges.
"""

from __future__ import annotations

import math

__all__ = ["over"]


def over(events: list, t0: float, t1: float, fwd, latency: float = 0.0, horizon: float = math.inf):
    """The setpoints in force over the step (t0, t1].

    ``events``: (t_sent, setpoint) in the order sent; ``fwd`` the one in force at t0
    (None: the GCS's own, until the first report).  A setpoint sent at t_sent is in
    force from t_sent + ``latency`` on.  Returns (segments, in force at t1, the rest of
    the queue): segments ((weight, setpoint), ...) in time order, the weights the
    parts of the step, summing to 1; one segment (1.0, fwd) when nothing changed
    within the step.  Setpoints arriving at or after t1 stay queued (less any stamped
    more than ``horizon`` after t1: a clock that went back under them, ``calllog.take``).
    """
    h = t1 - t0
    keep = []
    segs = []
    cur, tc = fwd, t0
    late = t1 + horizon
    for te, f in events:
        ta = te + latency
        if ta <= t0:
            cur = f  # arrived before the step
        elif ta < t1:
            if ta > tc:
                segs.append(((ta - tc) / h, cur))
                tc = ta
            cur = f
        elif te <= late:
            keep.append((te, f))
    if not segs:
        return ((1.0, cur),), cur, keep
    segs.append(((t1 - tc) / h, cur))
    return tuple(segs), cur, keep
