"""The sans-I/O promise of the protocol layer, checked in a fresh interpreter."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow  # a fresh interpreter: the test process has long imported sockets
def test_protocol_layer_imports_no_io():
    """Importing the layer pulls in neither sockets nor asyncio."""
    code = "import sys, mavguard.protocol; print(sorted({'socket', 'asyncio', 'selectors'} & set(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT,
                         timeout=60)
    assert out.stdout.strip() == "[]"
