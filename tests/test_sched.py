"""Real-time scheduling: asked for, refused with a reason, or given back."""

import os

import pytest

from mavguard.sched import MAX_PRIORITY, normal, realtime


def test_priority_out_of_range_is_a_user_error():
    for bad in (0, MAX_PRIORITY + 1, -3):
        with pytest.raises(ValueError):
            realtime(bad)


@pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no sched_setscheduler on this system")
def test_real_time_is_given_or_refused_with_a_reason_and_given_back():
    before = os.sched_getscheduler(0)
    why = realtime(5)
    try:
        if why is None:
            assert os.sched_getscheduler(0) == os.SCHED_RR
            assert os.sched_getparam(0).sched_priority == 5
        else:
            assert "CAP_SYS_NICE" in why or "refused" in why
            assert os.sched_getscheduler(0) == before
    finally:
        normal()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
