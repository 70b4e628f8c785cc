"""The test suite's one rule: a test that opens a socket or starts a process is marked slow.

``python -m pytest -m "not slow"`` is the loop a newcomer runs after every change: it
must stay in-process and quick, whatever the machine is doing.  So the rule is not
left to review.  While a test that is not marked ``slow`` runs (its fixtures' set-up
and tear-down included), opening a socket (``socket.socket``, ``socket.create_connection``
...) and starting a process (``subprocess``, ``os.fork`` / ``posix_spawn`` / ``system``,
``multiprocessing``) raise ``SlowOnlyError``; the test also fails if the code under
test caught that error.  Wrapping a descriptor that already exists is not opening one:
``socket.socketpair()`` (asyncio's self-pipe) and ``os.pipe()`` are fine.

The fixtures ``mavguard_stack``, ``mavguard_proxy``, ``sitl_vehicle`` and
``sitl_attacker`` come from the ``mavguard.pytest_plugin`` pytest plugin (an entry
point of the installed package); from a checkout that is not installed, this file
loads it.
"""

from __future__ import annotations

import multiprocessing.process
import os
import socket
import sys

import pytest

pytest_plugins = ["pytester"]  # tests/test_slow_rule.py runs a suite under this conftest

RULE = ('a test that opens a socket or starts a process must be marked @pytest.mark.slow '
        '(tests/conftest.py), so that `pytest -m "not slow"` stays in-process and fast')

# Audit events (PEP 578) of the calls that start a process.  Hooked by event rather than
# by patching the functions, so that ``from subprocess import Popen`` cannot step around
# the rule.
_PROCESS_EVENTS = {"subprocess.Popen", "os.fork", "os.forkpty", "os.posix_spawn", "os.spawn", "os.system"}
# matplotlib lists the system fonts once per machine, when it builds its font cache
# (the first test that draws a figure on a fresh machine): not the code under test.
_EXEMPT_PROGRAMS = {"fc-list"}


class SlowOnlyError(RuntimeError):
    """A test not marked slow opened a socket or started a process.

    Not an ``OSError``: code that handles a failed socket or a missing program must
    not mistake the rule for one (and if it catches this anyway, the test still fails).
    """


class _Guard:
    """What the test being run broke of the rule (None: no test is guarded)."""

    broken: list[str] | None = None

    @classmethod
    def refuse(cls, what: str) -> None:
        if cls.broken is None:
            return
        cls.broken.append(what)
        raise SlowOnlyError(f"{what}: {RULE}")


def _audit(event: str, args: tuple) -> None:
    if _Guard.broken is None or event not in _PROCESS_EVENTS:
        return
    if event == "subprocess.Popen":
        argv = args[1]
        program = argv if isinstance(argv, (str, bytes, os.PathLike)) else (argv[0] if argv else "")
        if os.path.basename(os.fsdecode(program)) in _EXEMPT_PROGRAMS:
            return
    _Guard.refuse(f"started a process ({event})")


sys.addaudithook(_audit)  # cannot be removed; it does nothing while no test is guarded


class _NoNewSocket(socket.socket):
    """``socket.socket`` while a fast test runs: wrapping a descriptor (socketpair,
    fromfd, accept) is allowed, asking the kernel for a new socket is not."""

    __slots__ = ()

    def __init__(self, family=-1, type=-1, proto=-1, fileno=None):
        if fileno is None:
            _Guard.refuse(f"opened a socket ({_name(socket.AddressFamily, family, socket.AF_INET)}, "
                          f"{_name(socket.SocketKind, type, socket.SOCK_STREAM)})")
        super().__init__(family, type, proto, fileno)


def _name(enum, value: int, default) -> str:
    """AF_INET for 2, socket()'s default for -1; the number if it has no name (flags or'ed in)."""
    try:
        return enum(default if value == -1 else value).name
    except ValueError:
        return str(value)


def _no_process_start(self):
    _Guard.refuse(f"started a process (multiprocessing {type(self).__name__}.start)")


def _guarded(item: pytest.Item):
    """The body of the three run-test hook wrappers below."""
    if item.get_closest_marker("slow") is not None:
        return (yield)
    broken: list[str] = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(socket, "socket", _NoNewSocket)
        # multiprocessing's spawn and forkserver start methods exec without an audit event
        mp.setattr(multiprocessing.process.BaseProcess, "start", _no_process_start)
        _Guard.broken = broken
        try:
            result = yield
        finally:
            _Guard.broken = None
    if broken:
        pytest.fail(f"{item.nodeid} {broken[0]} (the error was caught on the way): {RULE}", pytrace=False)
    return result


@pytest.hookimpl(wrapper=True)
def pytest_runtest_setup(item):
    return (yield from _guarded(item))


@pytest.hookimpl(wrapper=True)
def pytest_runtest_call(item):
    return (yield from _guarded(item))


@pytest.hookimpl(wrapper=True)
def pytest_runtest_teardown(item, nextitem):
    return (yield from _guarded(item))


def pytest_configure(config):
    pm = config.pluginmanager
    if not pm.has_plugin("mavguard") and not pm.is_blocked("mavguard"):  # `pip install -e .` registers it
        pm.import_plugin("mavguard.pytest_plugin")
