"""tests/conftest.py enforces the suite's rule: only a test marked slow opens a socket or
starts a process.  A test suite of its own is run with that conftest and must fail
exactly where the rule is broken, with a message that names it."""

from __future__ import annotations

from pathlib import Path

import pytest

CONFTEST = Path(__file__).with_name("conftest.py")

SUITE = '''
import asyncio, multiprocessing, os, socket, subprocess
import pytest

def test_a_socket():
    socket.socket(socket.AF_INET, socket.SOCK_DGRAM).close()

def test_create_connection():
    socket.create_connection(("127.0.0.1", 9), timeout=0.1)

def test_a_subprocess():
    subprocess.run(["true"], check=True)

def test_multiprocessing_spawn():
    p = multiprocessing.get_context("spawn").Process(target=print)
    p.start()
    p.join()

def test_a_caught_refusal():
    try:
        socket.socket()
    except Exception:
        pass

@pytest.fixture(scope="module")
def server():
    return subprocess.Popen(["true"])

def test_through_a_module_fixture(server):
    pass

def test_descriptors_that_exist_are_fine():
    a, b = socket.socketpair()
    r, w = os.pipe()
    for fd in (r, w):
        os.close(fd)
    a.close(), b.close()
    assert asyncio.run(asyncio.sleep(0, "ran")) == "ran"  # its loop's self-pipe is a socketpair

@pytest.mark.slow
def test_marked_slow():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.close()
'''


@pytest.mark.slow  # the suite it runs opens a real socket, in its one test marked slow
def test_the_rule_fails_exactly_the_tests_that_break_it(pytester):
    pytester.makeconftest(CONFTEST.read_text())
    pytester.makeini("[pytest]\nmarkers =\n    slow: marked slow\n")
    pytester.makepyfile(test_suite=SUITE)
    reports = pytester.inline_run("-p", "no:cacheprovider").getreports("pytest_runtest_logreport")
    failed = {r.nodeid.rsplit("::", 1)[1]: (r.when, r.longreprtext) for r in reports if r.failed}
    passed = {r.nodeid.rsplit("::", 1)[1] for r in reports if r.passed and r.when == "call"}
    assert passed == {"test_descriptors_that_exist_are_fine", "test_marked_slow"}
    expected = {"test_a_socket": ("call", "opened a socket (AF_INET, SOCK_DGRAM)"),
                "test_create_connection": ("call", "opened a socket (AF_INET, SOCK_STREAM)"),
                "test_a_subprocess": ("call", "started a process (subprocess.Popen)"),
                "test_multiprocessing_spawn": ("call", "started a process (multiprocessing SpawnProcess.start)"),
                "test_a_caught_refusal": ("call", "(the error was caught on the way)"),
                "test_through_a_module_fixture": ("setup", "started a process (subprocess.Popen)")}
    assert set(failed) == set(expected)
    for test, (when, what) in expected.items():
        assert failed[test][0] == when and what in failed[test][1], (test, failed[test])
        assert "must be marked @pytest.mark.slow" in failed[test][1], test
