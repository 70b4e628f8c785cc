"""``mavguard evaluate``: seeded random flights through the daemon's guard and the mock vehicle.

* ``flights.py``: the seeded generator of legitimate flights (``Flight``, ``Segment``);
* ``lockstep.py``: one flight in process, GCS -> guard -> mock vehicle -> guard -> GCS on
  the vehicle's clock, real MAVLink bytes, no sockets (``fly``);
* ``cli.py``: the command, its tables and its JSON document.
"""
