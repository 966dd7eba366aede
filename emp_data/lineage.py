"""Lineage: where a store came from, recorded in its root attributes.

`make_lineage` records the parents' content hashes, the command and its full config. The writer adds
`content_hash` at commit: a hash of every array's bytes and of the other attributes (so a changed
option gives a new hash even where the data happen to be equal). Nothing time- or host-dependent is
recorded, so the same command on the same input gives a byte-identical store.
"""

from __future__ import annotations

from typing import Any


def make_lineage(parents: list[Any], command: str, config: dict[str, Any]) -> dict[str, Any]:
    parent_info = []
    for p in parents:
        if p is None:
            continue
        if isinstance(p, str):  # a raw source (folder, file glob): no hash of its own
            parent_info.append({"source": p})
            continue
        lineage = p.attrs.get("lineage", {})
        parent_info.append({"path": str(p.path), "content_hash": lineage.get("content_hash", "")})
    return {"parents": parent_info, "command": command, "config": _jsonable(config)}


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, float | int | str | bool) or value is None:
        return value
    return str(value)
