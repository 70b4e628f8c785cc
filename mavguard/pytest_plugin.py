"""The pytest plugin of an installed mavguard: its test fixtures, with no import in the test.

The ``pytest11`` entry point ``mavguard`` names this module, so pytest loads it in
every run in an environment where mavguard is installed, whatever the project.  That
is why it imports nothing of mavguard or sitl_mock until a test asks for a fixture:
a pytest start pays for no numpy or pymavlink, and a broken import elsewhere fails
only the tests that use these fixtures, not every run.

``mavguard_stack(**start_stack kwargs)`` and ``mavguard_proxy(vehicle_url, **start_guard
kwargs)`` (``mavguard.testing``), ``sitl_vehicle(autopilot, **start_vehicle kwargs)`` and
``sitl_attacker(downstream, **start_attacker kwargs)`` (``sitl_mock.testing``) are
factories; every process they started is stopped when the test ends, pass or fail.
(The two testing modules define the same fixtures, for a conftest that imports them.)
"""

from __future__ import annotations

import importlib

import pytest


def _factory_fixture(name: str, module: str, start: str, doc: str):
    """The fixture ``name``: ``module.start`` (both imported when a test first asks for
    it) wrapped so that every process it starts is stopped when the test ends."""

    def factory():
        from sitl_mock.testing import stopping_factory

        yield from stopping_factory(getattr(importlib.import_module(module), start))

    factory.__doc__ = doc
    return pytest.fixture(name=name)(factory)


mavguard_stack = _factory_fixture("mavguard_stack", "mavguard.testing", "start_stack",
                                  "Factory: ``mavguard_stack(**start_stack kwargs) -> Stack``.")
mavguard_proxy = _factory_fixture("mavguard_proxy", "mavguard.testing", "start_guard",
                                  "Factory: ``mavguard_proxy(vehicle_url, **start_guard kwargs) -> GuardProcess``.")
sitl_vehicle = _factory_fixture("sitl_vehicle", "sitl_mock.testing", "start_vehicle",
                                "Factory: ``sitl_vehicle(autopilot, **start_vehicle kwargs) -> VehicleProcess``.")
sitl_attacker = _factory_fixture("sitl_attacker", "sitl_mock.testing", "start_attacker",
                                 "Factory: ``sitl_attacker(downstream, **start_attacker kwargs) -> AttackerProcess``.")
