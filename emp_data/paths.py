"""Where a command may write: never into, over or around its own input, however the path is spelled.

`check_output_paths(inputs, out)` is the one check every writing command runs before it creates
anything. Paths are compared by what they are on disk, not by how they are written: each existing
folder on the way is identified by (device, inode), so a symlinked alias, `..`, a doubled slash or a
different letter case on a case-insensitive file system all name the same folder. The output must not
be an input, lie inside one, or contain one.

URLs (s3://bucket/prefix) are compared by their scheme, bucket and normalised key: `s3://b/x`,
`s3://b//x/` and `s3://b/y/../x` are one prefix, and `s3a://` is `s3://`. An object store has no
aliases to see through, so that is all there is to compare; a URL and a local path never collide
(`file://` URLs are local paths).
"""

from __future__ import annotations

import os
import posixpath
from collections.abc import Iterable
from pathlib import Path

from emp_data.errors import ConfigError


def _identity(path: Path) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino


def _chain(path: str | os.PathLike) -> list[tuple[int, int]]:
    """(device, inode) of the path and of every existing folder above it, nearest first.

    A path that does not exist yet contributes its nearest existing ancestors (resolved through
    symlinks), which is what it would be created inside.
    """
    p = Path(os.path.abspath(os.fspath(path)))
    out: list[tuple[int, int]] = []
    for q in [p, *p.parents]:
        ident = _identity(q)
        if ident is not None:
            resolved = Path(os.path.realpath(q))
            out.extend(i for i in (_identity(r) for r in [resolved, *resolved.parents]) if i is not None)
            break
    return out


_SCHEME_ALIASES = {"s3a": "s3", "s3n": "s3", "gcs": "gs"}


def _url_key(url: str) -> tuple[str, ...] | None:
    """(scheme, bucket, key parts) of an object-store URL; None for a local path or a file:// URL."""
    scheme, sep, rest = url.partition("://")
    if not sep or scheme.lower() == "file":
        return None
    scheme = _SCHEME_ALIASES.get(scheme.lower(), scheme.lower())
    parts = [p for p in posixpath.normpath("/" + rest).split("/") if p]
    return (scheme, *parts)


def _local(path: str) -> str:
    return path.partition("://")[2] if path.lower().startswith("file://") else path


def _check_urls(inputs: list[str], out_text: str) -> None:
    out_key = _url_key(out_text)
    for src_text in inputs:
        src_key = _url_key(src_text)
        if src_key is None or out_key is None:
            continue  # a URL and a local path are never the same place
        if src_key == out_key:
            raise ConfigError(f"{out_text}: the output is the input store {src_text} (the same object-store prefix)")
        if out_key[: len(src_key)] == src_key:
            raise ConfigError(f"{out_text}: the output lies inside the input store {src_text}")
        if src_key[: len(out_key)] == out_key:
            raise ConfigError(f"{out_text}: the output contains the input store {src_text}")


def check_output_paths(inputs: Iterable[str | os.PathLike], out: str | os.PathLike) -> None:
    """Raise ConfigError when `out` resolves to one of `inputs`, lies inside one or contains one.

    Object-store URLs are compared with each other by bucket and normalised key (see the module doc).
    """
    inputs = [os.fspath(src) for src in inputs]
    out_text = os.fspath(out)
    _check_urls(inputs, out_text)
    out_text = _local(out_text)
    if "://" in out_text:
        return
    # `x/../s` is `s` once the writer has created x: look at the path as written and as normalised
    out_ids = {i for i in (_identity(Path(out_text)), _identity(Path(os.path.abspath(out_text)))) if i}
    out_chain = _chain(out_text)
    for src in inputs:
        src_text = _local(src)
        if "://" in src_text:
            continue
        src_id = _identity(Path(src_text))
        if src_id is None:
            continue  # a missing input is the reader's error to report
        if src_id in out_ids:
            raise ConfigError(f"{out_text}: the output is the input store {src_text} (the same folder on disk)")
        if src_id in out_chain:
            raise ConfigError(f"{out_text}: the output lies inside the input store {src_text}")
        if out_ids & set(_chain(src_text)[1:]):
            raise ConfigError(f"{out_text}: the output contains the input store {src_text}")
