"""The dataset registry: names for stores (or groups of shard stores that read as one).

Kept as a small JSON file, `$EMP_HOME/registry.json` (default: `$XDG_CONFIG_HOME/emp` or `~/.config/emp`).
Names are restricted to a safe alphabet, so a name can never be used to escape a folder. Removing a
name forgets it and never deletes data. A corrupted registry file gives a clear error naming the file,
and only commands that need a registered name are affected: paths always work without it.
"""

from __future__ import annotations

import fcntl
import json
import os
import re
from pathlib import Path
from typing import Any

from emp_data.errors import ConfigError, StoreError

NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


def emp_home() -> Path:
    if os.environ.get("EMP_HOME"):
        return Path(os.environ["EMP_HOME"]).expanduser()
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "emp"


def registry_file() -> Path:
    return emp_home() / "registry.json"


def check_name(name: str) -> str:
    if not NAME_PATTERN.match(name) or ".." in name:
        raise ConfigError(
            f"invalid dataset name {name!r}: use letters, digits, '.', '_' and '-' (no '/' or '..'), "
            "starting with a letter or digit, at most 128 characters"
        )
    return name


def load_registry() -> dict[str, Any]:
    path = registry_file()
    if not path.exists():
        return {"datasets": {}}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as err:
        raise ConfigError(f"{path}: the dataset registry is corrupted ({err}); fix or delete the file") from err
    if not isinstance(data, dict) or not isinstance(data.get("datasets"), dict):
        raise ConfigError(f"{path}: the dataset registry is corrupted (no 'datasets' table); fix or delete it")
    for name, entry in data["datasets"].items():
        if not isinstance(entry, dict) or not isinstance(entry.get("paths"), list):
            raise ConfigError(f"{path}: the dataset registry entry {name!r} is corrupted (no 'paths' list)")
    return data


def _save(data: dict[str, Any]) -> None:
    path = registry_file()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".registry.json.tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True), encoding="utf-8")
    os.replace(tmp, path)


class _RegistryLock:
    def __enter__(self):
        lock = registry_file().with_name(".registry.lock")
        lock.parent.mkdir(parents=True, exist_ok=True)
        self.f = open(lock, "a+")  # noqa: SIM115
        fcntl.flock(self.f.fileno(), fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc) -> None:
        fcntl.flock(self.f.fileno(), fcntl.LOCK_UN)
        self.f.close()


def _normalise_path(p: str) -> str:
    return p if "://" in p else str(Path(p).expanduser().absolute())


def register_dataset(name: str, paths: list[str], *, replace: bool = False) -> dict[str, Any]:
    """Register `name` for one store or several shard stores; checks they open and agree on settings."""
    from emp_data.store import ScenarioStore

    check_name(name)
    if not paths:
        raise ConfigError("give at least one store path")
    norm = [_normalise_path(p) for p in paths]
    seen: dict[str, str] = {}
    for given, path in zip(paths, norm, strict=True):
        key = path if "://" in path else os.path.realpath(path)  # the same folder named twice, or by a link
        if key in seen:
            raise ConfigError(f"{given}: the same store as {seen[key]}; a dataset names each store once "
                              "(twice would read every scene of it twice)")
        seen[key] = str(given)
    stores = [ScenarioStore(p) for p in norm]
    check_compatible(stores)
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


SETTINGS_KEYS = ("schema_version", "frame", "hz", "history_steps", "future_steps")


def check_compatible(stores: list) -> None:
    first = stores[0]
    for other in stores[1:]:
        for key in SETTINGS_KEYS:
            if first.attrs.get(key) != other.attrs.get(key):
                raise StoreError(
                    f"{other.path}: {key} is {other.attrs.get(key)!r} but {first.path} has "
                    f"{first.attrs.get(key)!r}; shards of one dataset must share their settings"
                )
        # the shaping steps (window, filter, normalize and their settings) too: a filtered shard next to
        # an unfiltered one would make one dataset of two kinds of scene
        mine, theirs = first.attrs.get("shaping", {}), other.attrs.get("shaping", {})
        if mine != theirs:
            raise StoreError(
                f"{other.path}: shaped by {_shaping_text(theirs)} but {first.path} by {_shaping_text(mine)}; "
                "shards of one dataset must have been shaped alike"
            )


def _shaping_text(shaping: dict) -> str:
    if not shaping:
        return "nothing (as imported)"
    return ", then ".join(f"emp {command} {json.dumps(config, sort_keys=True)}" for command, config in shaping.items())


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


def resolve_paths(name_or_path: str) -> list[str]:
    """Store paths for a registered name, a local path or an fsspec URL."""
    if looks_like_path(name_or_path):
        if "://" not in name_or_path and not Path(name_or_path).exists():
            raise StoreError(f"{name_or_path}: no such store")
        return [_normalise_path(name_or_path)]
    if not NAME_PATTERN.match(name_or_path):
        raise ConfigError(f"{name_or_path!r} is neither an existing store path nor a valid dataset name")
    data = load_registry()
    if name_or_path not in data["datasets"]:
        raise ConfigError(_unknown_message(name_or_path, data))
    return list(data["datasets"][name_or_path]["paths"])
