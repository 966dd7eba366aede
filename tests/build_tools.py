"""Building wheels in tests without the network: find an interpreter whose setuptools can do it."""

from __future__ import annotations

import subprocess
import sys


def wheel_python() -> str | None:
    """This interpreter if its setuptools builds wheels by itself (>= 70.1), else the Python a virtual
    environment was made from (a venv's bundled setuptools can be older); None when neither can."""
    for python in dict.fromkeys([sys.executable, getattr(sys, "_base_executable", sys.executable)]):
        ok = subprocess.run([python, "-c", "import setuptools.command.bdist_wheel"], capture_output=True)
        if ok.returncode == 0:
            return python
    return None
