"""The locked duckdb connection that SQL over a store runs on: no path outside a private folder, bounded
memory, threads and time.

Four walls, each proven by tests/test_query.py:

- **Files.** duckdb's `enable_external_access=false` still allows its `temp_directory` (it adds it to
  `allowed_directories` so that it can spill). duckdb's default is `.tmp` under the working directory,
  which any user of `emp query` may create, or point at /etc with a symlink. So the temp directory is a
  fresh private folder (mode 0700, from `tempfile.mkdtemp`, its real path) that the toolkit creates for
  the connection and removes when it closes. Everything is set before `lock_configuration`.
- **Statements.** Only statements that compute are run (SELECT and its relatives, EXPLAIN, CREATE /
  INSERT / DROP of in-memory tables): COPY, EXPORT, ATTACH, LOAD, INSTALL, SET, PRAGMA, CALL ... are
  refused by type before they run, so SQL writes nothing even inside the private folder.
- **Python.** duckdb's Python replacement scans (a query naming any data frame in the caller's scope) are
  off: a query sees the store's views and what the toolkit registers, nothing else.
- **Limits.** `memory_limit`, `threads` and the spill size are fixed at connect time (the configuration
  is then locked, so SQL cannot raise them); a timer interrupts a query that runs past its time limit.
  Both failures are one line that names the option that raises the limit (`--memory-limit`,
  `--timeout`), never duckdb's `SET memory_limit`, which the lock refuses.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
import threading
import weakref
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import duckdb

from emp_data.errors import ConfigError, InputError

# What `emp query` takes when --memory-limit is not given: duckdb's own default is 80 % of the machine.
DEFAULT_MEMORY_FRACTION = 0.25
# Spill files may use at most this share of the free disk under the private folder (duckdb: 90 %).
SPILL_DISK_FRACTION = 0.5

ALLOWED_STATEMENTS = frozenset(
    getattr(duckdb.StatementType, name)
    for name in ("SELECT", "EXPLAIN", "CREATE", "INSERT", "DROP", "MULTI")  # MULTI: PIVOT
)

_SIZE = re.compile(r"\s*(\d+(?:\.\d+)?)\s*(%|b|kb|mb|gb|tb|kib|mib|gib|tib)?\s*", re.IGNORECASE)
_UNITS = {"b": 1, "kb": 10**3, "mb": 10**6, "gb": 10**9, "tb": 10**12,
          "kib": 2**10, "mib": 2**20, "gib": 2**30, "tib": 2**40}


def physical_memory() -> int:
    """Bytes of RAM of this machine (or of the cgroup the process runs in, where that is smaller)."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    try:
        with open("/sys/fs/cgroup/memory.max", encoding="ascii") as f:
            limit = f.read().strip()
        if limit.isdigit():
            total = min(total, int(limit))
    except OSError:
        pass
    return total


def parse_memory_limit(text: str | None) -> int:
    """`"4GB"`, `"512MiB"`, `"25%"` (of RAM) or a plain byte count -> bytes; None -> the default share."""
    if text is None:
        return int(physical_memory() * DEFAULT_MEMORY_FRACTION)
    m = _SIZE.fullmatch(str(text))
    if not m:
        raise ConfigError(f"--memory-limit {text!r}: give a size such as 4GB, 512MiB or 25%")
    value, unit = float(m.group(1)), (m.group(2) or "b").lower()
    n = int(physical_memory() * value / 100) if unit == "%" else int(value * _UNITS[unit])
    if n < 64 * 2**20:
        raise ConfigError(f"--memory-limit {text!r} is below the 64 MiB duckdb needs to run a query")
    return n


def human_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024:
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.1f} TiB"


def one_line(err: Exception) -> str:
    """duckdb's message on one line (it spreads context and a caret over several)."""
    lines = [ln.strip() for ln in str(err).splitlines()]
    return " ".join(ln for ln in lines if ln and set(ln) != {"^"})


class PrivateFolder:
    """A fresh folder only this user can enter, removed (with what duckdb left in it) by `remove()`.

    Its real path is used, so that no symlink in $TMPDIR makes duckdb's allowed prefix differ from
    the folder it writes to."""

    def __init__(self) -> None:
        self.path = os.path.realpath(tempfile.mkdtemp(prefix="emp-sql-"))

    def remove(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


class SandboxedConnection:
    """A `:memory:` duckdb connection locked down as the module docstring says.

    `register` Arrow objects and `create_views` before `lock()`; after it, run SQL with `execute` /
    `relation` inside `limit()`, and `close()` at the end (also on garbage collection)."""

    def __init__(self, *, memory_limit: str | None = None, threads: int | None = None,
                 timeout: float | None = None) -> None:
        if threads is not None and threads < 1:
            raise ConfigError(f"--threads {threads}: give 1 or more")
        if timeout is not None and timeout < 0:
            raise ConfigError(f"--timeout {timeout:g}: give seconds >= 0 (0: no limit)")
        self.memory_limit = parse_memory_limit(memory_limit)
        self.timeout = timeout or None
        self.folder = PrivateFolder()
        spill = max(int(shutil.disk_usage(self.folder.path).free * SPILL_DISK_FRACTION), 2**20)
        config = {
            "temp_directory": self.folder.path,
            "max_temp_directory_size": f"{spill}B",
            "memory_limit": f"{self.memory_limit}B",
            "python_enable_replacements": False,
            "autoinstall_known_extensions": False,
            "autoload_known_extensions": False,
        }
        if threads:
            config["threads"] = int(threads)
        try:
            self._con = duckdb.connect(":memory:", config=config)
        except BaseException:
            self.folder.remove()
            raise
        self._timed_out = False
        # closes the connection and removes the folder on close(), garbage collection or interpreter exit
        self._close = weakref.finalize(self, _close, self._con, self.folder)

    def lock(self) -> None:
        for setting in ("SET enable_external_access=false", "SET lock_configuration=true"):
            self._con.execute(setting)

    @property
    def raw(self) -> duckdb.DuckDBPyConnection:
        return self._con

    def check_statements(self, query: str) -> None:
        """Refuse, before anything runs, a statement that is not a computation (COPY, ATTACH, ...)."""
        try:
            statements = self._con.extract_statements(query)
        except duckdb.Error as err:
            raise InputError(f"SQL error: {one_line(err)}") from err
        for st in statements:
            if st.type not in ALLOWED_STATEMENTS:
                kind = st.type.name
                raise InputError(
                    f"SQL error: {kind} statements are not allowed: SQL here only computes (SELECT, WITH, "
                    "EXPLAIN, CREATE / INSERT of in-memory tables); emp query writes the result "
                    "(--format csv|json|parquet --out FILE)"
                )

    def sql_error(self, err: Exception) -> InputError:
        """The one-line error for a failed query, naming the limit that stopped it. `err` is duckdb's,
        or pyarrow's carrying duckdb's message when it came while streaming a result."""
        if self._timed_out:
            return InputError(
                f"SQL error: the query ran past its time limit of {self.timeout:g} s and was stopped "
                "(allow more with --timeout SECONDS, 0 for none)"
            )
        if isinstance(err, duckdb.OutOfMemoryException) or "Out of Memory Error" in str(err):
            lines = str(err).strip().splitlines()
            return InputError(
                f"SQL error: the query needs more memory than its limit of {human_bytes(self.memory_limit)} "
                f"({lines[0] if lines else 'out of memory'}); raise it with --memory-limit (e.g. "
                "--memory-limit 8GB), use fewer --threads, or filter before joining"
            )
        return InputError(f"SQL error: {one_line(err)}")

    def start_timer(self) -> Callable[[], None]:
        """Interrupt what the connection runs once the time limit has passed; call the result to stop
        the clock (a streamed result stops it when its last batch is read)."""
        self._timed_out = False
        if not self.timeout:
            return lambda: None

        def fire() -> None:
            self._timed_out = True
            try:
                self._con.interrupt()
            except duckdb.Error:  # closed meanwhile: nothing left to stop
                pass

        timer = threading.Timer(self.timeout, fire)
        timer.daemon = True
        timer.start()
        return timer.cancel

    @contextmanager
    def limit(self) -> Iterator[None]:
        stop = self.start_timer()
        try:
            yield
        finally:
            stop()

    def close(self) -> None:
        self._close()


def _close(con: duckdb.DuckDBPyConnection, folder: PrivateFolder) -> None:
    try:
        con.close()
    finally:
        folder.remove()
