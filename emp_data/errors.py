"""User-facing errors: one readable line naming the file, row or scene and what is wrong.

The CLI prints `EmpError`s as a single line (exit code 1 or the error's own code); any other exception
is a bug and is shown as one line too, with the traceback only under `--debug`.
"""

from __future__ import annotations


class EmpError(Exception):
    """An error the user can act on. `str()` is the one-line message."""

    exit_code = 1


class InputError(EmpError):
    """Bad input data: names the file / row / scene and what is wrong."""


class StoreError(EmpError):
    """A store that cannot be read, written or trusted."""


class ConfigError(EmpError):
    """A bad option, mapping file or config file."""


class NotBuiltError(EmpError):
    """A command that exists in the CLI but is not implemented yet."""

    exit_code = 3
