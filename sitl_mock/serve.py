"""The vehicle's I/O loop: a sans-I/O ``vehicle.Vehicle`` on one ``links.Link``, in wall time.

Wall time maps onto the vehicle clock by ``speed``; ``StopFlag`` is how a signal handler
(``cli``) ends the loop cleanly.
"""

from __future__ import annotations

import json
import select
import sys
import time
from typing import Optional

from .vehicle import STEP_US, Vehicle


class StopFlag:
    """Set from a signal handler; polled by the loops."""

    def __init__(self):
        self.reason: Optional[str] = None

    def set(self, reason: str) -> None:
        self.reason = self.reason or reason

    def __bool__(self) -> bool:
        return self.reason is not None


MAX_CATCHUP_WALL = 0.25  # wall seconds of backlog after which the vehicle clock slips


def serve(vehicle: Vehicle, link, speed: float, duration: Optional[float], stop: StopFlag,
          status_interval: Optional[float] = None, log=None) -> str:
    """Run the vehicle on ``link`` until ``duration`` vehicle seconds, or ``stop``.

    Wall time maps onto the vehicle clock as t_vehicle = speed * t_wall (from the
    start of the loop).  If the process falls more than MAX_CATCHUP_WALL behind (a
    loaded machine, a stopped process), the vehicle clock slips rather than running
    a burst of steps: the clock stays consistent, only slower than ``speed`` for a
    moment, and ``clock_slips`` counts it.
    """
    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    end_us = None if duration is None else int(round(duration * 1e6))
    wall0 = time.monotonic()
    t0 = vehicle.t_us
    slips = 0
    next_status = wall0 + status_interval if status_interval else None
    fd = link.fileno()
    while not stop:
        now = time.monotonic()
        target = t0 + int((now - wall0) * speed * 1e6)
        if end_us is not None and vehicle.t_us >= end_us:
            stop.set("duration")
            break
        n = 0
        while vehicle.t_us + STEP_US <= target and n < 100:
            if end_us is not None and vehicle.t_us >= end_us:
                break
            try:
                vehicle.step()
            except Exception as exc:  # a bug must not take the vehicle off the link
                errors = vehicle.counters["internal_errors"] = vehicle.counters.get("internal_errors", 0) + 1
                if errors <= 3:
                    log(f"sitl-mock vehicle: internal error at t={vehicle.t:.3f}: {exc!r}")
                vehicle.t_us += STEP_US
                vehicle.steps += 1
                vehicle._diverged()
            n += 1
        out = vehicle.take_outbox()
        for buf in out:
            link.send(buf, now)
        backlog = (target - vehicle.t_us) / (speed * 1e6)
        if backlog > MAX_CATCHUP_WALL:
            wall0 += backlog - STEP_US / (speed * 1e6)
            slips += 1
            vehicle.counters["clock_slips"] = slips
        if n >= 100:
            timeout = 0.0
        else:
            timeout = max(0.0, (vehicle.t_us + STEP_US - target) / (speed * 1e6))
        try:
            ready, _, _ = select.select([fd], [], [], min(timeout, 0.05))
        except InterruptedError:
            continue
        if ready:
            for data, addr in link.recv():
                if vehicle.receive(data):
                    link.learn(addr)
            for buf in vehicle.take_outbox():
                link.send(buf)
        if next_status is not None and now >= next_status:
            next_status = now + status_interval
            log(json.dumps({"event": "status", **vehicle.summary()}))
    # what was delivered before the stop is still received (and logged): a sender that
    # stopped just before us must find every datagram it sent in our setpoint log
    for data, addr in link.recv():
        if vehicle.receive(data):
            link.learn(addr)
    for buf in vehicle.take_outbox():
        link.send(buf)
    return stop.reason or "stopped"
