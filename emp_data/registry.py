"""The dataset registry: a table of names for stores (or groups of shard stores that read as one).

Kept as a small JSON file, `$EMP_HOME/registry.json` (default: `$XDG_CONFIG_HOME/emp` or `~/.config/emp`).
Names are restricted to a safe alphabet, so a name can never be used to escape a folder. Removing a
name forgets it and never deletes data. A corrupted registry file gives a clear error naming the file,
and only commands that need a registered name are affected: paths always work without it.

This module knows names and paths only. Opening the stores behind a name, checking that shards agree
and registering with those checks is `emp_data.datasets`.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
from pathlib import Path
from typing import Any

from emp_data.errors import ConfigError, StoreError

NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")  # used with fullmatch: no trailing newline


def emp_home() -> Path:
    if os.environ.get("EMP_HOME"):
        return Path(os.environ["EMP_HOME"]).expanduser()
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "emp"


def registry_file() -> Path:
    return emp_home() / "registry.json"


def _home_for_writing() -> Path:
    home = emp_home()
    if home.exists() and not home.is_dir():
        raise ConfigError(f"{home}: EMP_HOME (where the dataset registry lives) is a file, not a folder; "
                          "point EMP_HOME at a folder")
    try:
        home.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise ConfigError(f"{home}: cannot create the folder of the dataset registry: {err.strerror or err}") from err
    return home


def is_valid_name(name: str) -> bool:
    return isinstance(name, str) and NAME_PATTERN.fullmatch(name) is not None and ".." not in name


def check_name(name: str) -> str:
    if not is_valid_name(name):
        raise ConfigError(
            f"invalid dataset name {name!r}: use letters, digits, '.', '_' and '-' (no '/' or '..'), "
            "starting with a letter or digit, at most 128 characters"
        )
    return name


def load_registry() -> dict[str, Any]:
    path = registry_file()
    if path.parent.exists() and not path.parent.is_dir():
        raise ConfigError(f"{path.parent}: EMP_HOME (where the dataset registry lives) is a file, not a folder")
    if not path.exists():
        return {"datasets": {}}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ConfigError(f"{path}: the dataset registry is corrupted ({err}); fix or delete the file") from err
    if not isinstance(data, dict) or not isinstance(data.get("datasets"), dict):
        raise ConfigError(f"{path}: the dataset registry is corrupted (no 'datasets' table); fix or delete it")
    for name, entry in data["datasets"].items():
        paths = entry.get("paths") if isinstance(entry, dict) else None
        if not isinstance(paths, list) or not paths or not all(isinstance(p, str) and p for p in paths):
            raise ConfigError(f"{path}: the dataset registry entry {name!r} is corrupted ('paths' must be a "
                              f"non-empty list of store paths, found {paths!r}); fix the entry or "
                              f"`emp datasets remove {name}`")
    return data


def _save(data: dict[str, Any]) -> None:
    """Write the registry to a temporary file, fsync it, then rename it over the old one (and fsync the
    folder): a crash leaves the old registry or the new one, never an empty file."""
    path = _home_for_writing() / "registry.json"
    tmp = path.with_name(f".registry.json.tmp{os.getpid()}")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(json.dumps(data, indent=2, sort_keys=True))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class _RegistryLock:
    def __enter__(self):
        lock = _home_for_writing() / ".registry.lock"
        self.f = open(lock, "a+")  # noqa: SIM115
        fcntl.flock(self.f.fileno(), fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc) -> None:
        fcntl.flock(self.f.fileno(), fcntl.LOCK_UN)
        self.f.close()


def normalise_path(p: str) -> str:
    return p if "://" in p else str(Path(p).expanduser().absolute())


def distinct_paths(paths: list[str]) -> list[str]:
    """The normalised paths, refusing one store named twice (directly or through a link)."""
    if not paths:
        raise ConfigError("give at least one store path")
    norm = [normalise_path(p) for p in paths]
    seen: dict[str, str] = {}
    for given, path in zip(paths, norm, strict=True):
        key = path if "://" in path else os.path.realpath(path)  # the same folder named twice, or by a link
        if key in seen:
            raise ConfigError(f"{given}: the same store as {seen[key]}; a dataset names each store once "
                              "(twice would read every scene of it twice)")
        seen[key] = str(given)
    return norm


def register_dataset(name: str, paths: list[str], *, replace: bool = False) -> dict[str, Any]:
    """Enter `name` -> `paths` in the table. The paths are not opened here: `emp_data.datasets.
    register_dataset` opens them and checks that they agree first (what `emp datasets add` uses)."""
    check_name(name)
    norm = distinct_paths(paths)
    for p in norm:
        if "://" not in p and not Path(p).is_dir():
            raise StoreError(f"{p}: no such store")
    with _RegistryLock():
        data = load_registry()
        if name in data["datasets"] and not replace:
            existing = data["datasets"][name]["paths"]
            if existing == norm:
                return data["datasets"][name]
            raise ConfigError(f"dataset {name!r} is already registered (for {existing}); remove it first")
        entry = {"paths": norm}
        data["datasets"][name] = entry
        _save(data)
    return entry


def remove_dataset(name: str) -> dict[str, Any]:
    check_name(name)
    with _RegistryLock():
        data = load_registry()
        if name not in data["datasets"]:
            raise ConfigError(_unknown_message(name, data))
        entry = data["datasets"].pop(name)
        _save(data)
    return entry


def list_datasets() -> dict[str, dict[str, Any]]:
    return dict(load_registry()["datasets"])


def _unknown_message(name: str, data: dict[str, Any]) -> str:
    names = sorted(data["datasets"])
    known = ", ".join(names) if names else "none registered yet (emp datasets add NAME PATH)"
    return f"no dataset named {name!r} and no store at that path; registered datasets: {known}"


def looks_like_path(s: str) -> bool:
    return "://" in s or os.sep in s or s.startswith(".") or Path(s).exists()


def registered_paths(name: str) -> list[str] | None:
    """The paths registered for `name`, or None (also when the registry cannot be read: a path never
    needs it)."""
    if not is_valid_name(name):
        return None
    try:
        entry = load_registry()["datasets"].get(name)
    except ConfigError:
        return None
    return None if entry is None else list(entry["paths"])


def resolve_paths(name_or_path: str) -> list[str]:
    """Store paths for a registered name, a local path or an fsspec URL. A local folder wins over a
    registered name it shadows; `emp_data.datasets.open_store` says so."""
    if looks_like_path(name_or_path):
        if "://" not in name_or_path and not Path(name_or_path).exists():
            raise StoreError(f"{name_or_path}: no such store")
        return [normalise_path(name_or_path)]
    if not is_valid_name(name_or_path):
        raise ConfigError(f"{name_or_path!r} is neither an existing store path nor a valid dataset name")
    data = load_registry()
    if name_or_path not in data["datasets"]:
        raise ConfigError(_unknown_message(name_or_path, data))
    return list(data["datasets"][name_or_path]["paths"])
