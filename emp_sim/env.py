"""Finding Eclipse SUMO: its binaries, its `tools/` and `sumolib`, or a one-line error naming the extra.

SUMO is an optional dependency (extra `sim`), so nothing here is imported at module import time of the
toolkit; every caller goes through `find_sumo()` and gets a `ConfigError` when SUMO is missing.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from types import ModuleType

from emp_data.errors import ConfigError

INSTALL_HINT = 'install the extra: pip install "emp-toolkit[sim]"'


@dataclass(frozen=True)
class SumoInstall:
    home: Path

    def binary(self, name: str) -> Path:
        path = self.home / "bin" / name
        if not path.exists() and path.with_suffix(".exe").exists():
            return path.with_suffix(".exe")
        return path

    @property
    def version(self) -> str:
        return _version(str(self.binary("sumo")))


@lru_cache(maxsize=4)
def _version(sumo_binary: str) -> str:
    out = subprocess.run([sumo_binary, "--version"], capture_output=True, text=True, check=False).stdout
    first = out.splitlines()[0] if out else ""
    # "Eclipse SUMO sumo 1.28.0" -> "1.28.0"
    return first.rsplit(" ", 1)[-1] if first else "unknown"


def find_sumo() -> SumoInstall:
    """The SUMO installation: the `eclipse-sumo` wheel's SUMO_HOME, else the SUMO_HOME variable."""
    home: Path | None = None
    try:
        import sumo  # the eclipse-sumo wheel

        home = Path(sumo.SUMO_HOME)
    except ImportError:
        env = os.environ.get("SUMO_HOME")
        home = Path(env) if env else None
    if home is None or not SumoInstall(home).binary("sumo").exists():
        raise ConfigError(f"Eclipse SUMO is not installed (needed by 'emp simulate'); {INSTALL_HINT}")
    return SumoInstall(home)


def import_sumolib(install: SumoInstall) -> ModuleType:
    """`sumolib` from PyPI, else the copy in SUMO_HOME/tools."""
    try:
        import sumolib
    except ImportError:
        tools = install.home / "tools"
        if not (tools / "sumolib").is_dir():
            raise ConfigError(f"sumolib is not installed (needed by 'emp simulate'); {INSTALL_HINT}") from None
        sys.path.append(str(tools))
        import sumolib
    return sumolib
