"""The pytest plugin a user gets by installing mavguard (entry point ``pytest11``:
``mavguard = "mavguard.pytest_plugin"``): every fixture without an import, and a light
load, since pytest loads it in every run of every project in that environment."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

FIXTURES = ("mavguard_stack", "mavguard_proxy", "sitl_vehicle", "sitl_attacker")
# what a pytest start would pay for in a project that never starts a stack
HEAVY = ("numpy", "scipy", "cvxpy", "matplotlib", "pymavlink", "mcap", "mavguard.testing", "sitl_mock")


def test_the_fixtures_need_no_import(pytester):
    pytester.makepyfile(test_user=f'''
def test_names_them({", ".join(FIXTURES)}):
    assert all(callable(factory) for factory in ({", ".join(FIXTURES)}))
''')
    # (pytest-benchmark, if installed, asks git about the project as it starts: not here)
    reports = pytester.inline_run("-p", "no:cacheprovider", "-p", "no:benchmark").getreports(
        "pytest_runtest_logreport")
    assert [(r.when, r.outcome) for r in reports] == [("setup", "passed"), ("call", "passed"),
                                                      ("teardown", "passed")], [r.longreprtext for r in reports]


@pytest.mark.slow  # a fresh interpreter: this one has imported everything long ago
def test_loading_the_plugin_imports_nothing_heavy():
    code = ("import json, sys, mavguard.pytest_plugin; "
            f"print(json.dumps(sorted(m for m in {list(HEAVY)!r} if m in sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == [], "the pytest plugin imports these as it loads"
