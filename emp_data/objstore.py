"""Stores on object storage (s3://, gs://, any fsspec URL): reading them by ranged GETs, writing them so
that a reader never sees half a store.

Object stores have no rename and no directories, so the local file system's guarantees are rebuilt from
what they do have: a single PUT appears whole or not at all. A store is uploaded file by file with its
root `zarr.json` last; a reader opens a store through that file, so until the last PUT there is no store
at that URL, only objects a reader never looks at. A unit's part is one object, written in one PUT.

Credentials and endpoints come from the usual places (for S3: the AWS environment variables, e.g.
`AWS_ENDPOINT_URL` for a MinIO or Ceph server, or ~/.aws); nothing here knows a provider.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from emp_data.errors import StoreError


def is_url(path: str | os.PathLike) -> bool:
    return "://" in str(path)


def filesystem(url: str):
    """The fsspec filesystem for `url` and the path inside it; a clear error if its package is missing."""
    import fsspec

    try:
        fs, path = fsspec.core.url_to_fs(url)
    except (ImportError, ValueError) as err:
        raise StoreError(f"{url}: cannot open this URL ({err}); for s3:// install s3fs") from err
    return fs, path


class RemoteDir:
    """A store folder at an fsspec URL, with the read side of a local store folder (`StoreDir`).

    The filesystem object is made again in a forked process (a DataLoader worker): fsspec's async
    filesystems run an event loop thread that a fork does not copy.
    """

    def __init__(self, url: str) -> None:
        self.path = url.rstrip("/")
        self._pid = -1
        self._fs: Any = None
        self._root = ""
        self._sizes: dict[str, int] = {}
        self._listed: dict[str, dict[str, int]] = {}  # folder -> {name: size}, from the opening listing
        self._small: dict[str, bytes] = {}  # the metadata files, read at once on opening
        self._warm()

    def _warm(self) -> None:
        """One recursive listing (every object's size) and one concurrent read of every zarr.json: opening
        a store then costs two round trips instead of two per array."""
        fs = self.fs
        try:
            found = fs.find(self._root, detail=True)
        except OSError as err:
            raise StoreError(f"{self.path}: cannot list the store ({err})") from err
        prefix = self._root.rstrip("/") + "/"
        metas = []
        for key, info in found.items():
            if not key.startswith(prefix):
                continue
            rel = key[len(prefix):]
            self._sizes[rel] = int(info.get("size", 0))
            folder, _, name = rel.rpartition("/")
            self._listed.setdefault(folder, {})[name] = self._sizes[rel]
            if rel.endswith("zarr.json"):
                metas.append(key)
        if metas:
            got = fs.cat(metas, on_error="return")
            for key, raw in got.items():
                if isinstance(raw, bytes):
                    self._small[key[len(prefix):]] = raw

    @property
    def fs(self):
        if self._pid != os.getpid():
            self._fs, self._root = filesystem(self.path)
            self._pid = os.getpid()
        return self._fs

    def _key(self, rel: str) -> str:
        return f"{self._root}/{rel}" if rel else self._root

    def read_bytes(self, rel: str) -> bytes:
        if rel in self._small:
            return self._small[rel]
        try:
            return self.fs.cat_file(self._key(rel))
        except FileNotFoundError:
            raise
        except OSError as err:
            raise StoreError(f"{self.path}/{rel}: cannot read ({err})") from err

    def read_range(self, rel: str, start: int, nbytes: int) -> bytes:
        """Bytes [start, start + nbytes) of one object: one ranged GET."""
        try:
            return self.fs.cat_file(self._key(rel), start=start, end=start + nbytes)
        except FileNotFoundError:
            raise
        except OSError as err:
            raise StoreError(f"{self.path}/{rel}: cannot read bytes {start}..{start + nbytes} ({err})") from err

    def size(self, rel: str) -> int:
        """An object's size, from the folder listing already made when there is one (one request less)."""
        if rel not in self._sizes:
            folder, _, name = rel.rpartition("/")
            self.shard_sizes(folder)
            if rel not in self._sizes:
                raise FileNotFoundError(f"{self.path}/{rel}")
        return self._sizes[rel]

    def shard_sizes(self, rel: str) -> dict[str, int]:
        """Name -> size of the objects directly under `rel` (empty if there are none): one listing."""
        if rel in self._listed:
            return dict(self._listed[rel])
        try:
            entries = self.fs.ls(self._key(rel), detail=True)
        except FileNotFoundError:
            return {}
        except OSError as err:
            raise StoreError(f"{self.path}/{rel}: cannot list ({err})") from err
        out = {}
        for e in entries:
            if e.get("type") == "file":
                name = e["name"].rstrip("/").rpartition("/")[2]
                out[name] = int(e["size"])
                self._sizes[f"{rel}/{name}" if rel else name] = int(e["size"])
        return out

    def listdir(self, rel: str) -> list[str]:
        try:
            return [e.rstrip("/").rpartition("/")[2] for e in self.fs.ls(self._key(rel), detail=False)]
        except FileNotFoundError:
            return []

    def is_link(self, rel: str) -> bool:
        return False  # object stores have no links

    def __getstate__(self):
        return {"path": self.path}

    def __setstate__(self, state) -> None:
        self.__init__(state["path"])


def exists_store(url: str) -> bool:
    fs, root = filesystem(url)
    fs.invalidate_cache(root)
    return fs.exists(f"{root}/zarr.json")


def upload_store(local: Path, url: str) -> None:
    """Upload a committed local store to `url`, root zarr.json last, so it appears to readers only whole.

    An existing store at `url` is removed first, its root zarr.json before the rest, so that from then on
    no reader opens it (an object store has no atomic replace of many objects: docs/scaling.md says what
    a reader sees meanwhile). The objects go up concurrently (fsspec's batched put), zarr.json alone last."""
    fs, root = filesystem(url)
    fs.invalidate_cache(root)
    if fs.exists(f"{root}/zarr.json"):
        fs.rm_file(f"{root}/zarr.json")
        fs.rm(root, recursive=True)
    last = local / "zarr.json"
    files = sorted(p for p in local.rglob("*") if p.is_file() and p != last)
    try:
        if files:
            fs.put([str(p) for p in files], [f"{root}/{p.relative_to(local).as_posix()}" for p in files])
        fs.put_file(str(last), f"{root}/zarr.json")
    except OSError as err:
        raise StoreError(f"{url}: upload failed ({err}); no store was made there (its zarr.json is written "
                         "last)") from err


def put_object(url: str, data: bytes) -> None:
    """One object, written in one PUT: there whole, or not at all."""
    fs, key = filesystem(url)
    try:
        fs.pipe_file(key, data)
    except OSError as err:
        raise StoreError(f"{url}: cannot write ({err})") from err


def remove_tree(url: str) -> None:
    fs, root = filesystem(url)
    fs.invalidate_cache(root)
    if fs.exists(root):
        fs.rm(root, recursive=True)
