"""Stores on object storage (s3://, gs://, any fsspec URL): reading them by ranged GETs, writing them so
that a reader never sees half a store.

Object stores have no rename and no directories, so the local file system's guarantees are rebuilt from
what they do have: a single PUT appears whole or not at all. A store is uploaded file by file with its
root `zarr.json` last; a reader opens a store through that file, so until the last PUT there is no store
at that URL, only objects a reader never looks at. A unit's part is one object, written in one PUT.

Replacing a store (`--overwrite`) is one PUT too: the new store is uploaded whole under a fresh
generation prefix (`URL/generations/<token>/`), then the pointer `URL/emp-store.json` naming it is
written, and every reader (`RemoteDir`) follows the pointer. A reader sees the old store or the new one,
never a mix and never none; the generation just replaced stays until the next overwrite, so a reader
that opened it before the switch reads it whole. A first write has no pointer: the store sits at the URL
itself, where any zarr tool opens it.

Credentials and endpoints come from the usual places (for S3: the AWS environment variables, e.g.
`AWS_ENDPOINT_URL` for a MinIO or Ceph server, or ~/.aws); nothing here knows a provider.
"""

from __future__ import annotations

import json
import os
import re
import time
import uuid
from pathlib import Path
from typing import Any

from emp_data.errors import StoreError

POINTER = "emp-store.json"  # beside a replaced store's generations: which one is the store now
GENERATIONS = "generations"  # (no table of the schema has this name: a store's own arrays never clash)
POINTER_FORMAT = "emp-store-pointer"
_GENERATION = re.compile(rf"^{GENERATIONS}/[0-9a-f]+-[0-9a-f]+$")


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

    def __init__(self, url: str, generation: str | None = None) -> None:
        self.path = url.rstrip("/")
        self._pid = -1
        self._fs: Any = None
        self._root = ""
        self.generation = generation  # the replaced store's generation read (pinned once resolved), or None
        self._sizes: dict[str, int] = {}
        self._listed: dict[str, dict[str, int]] = {}  # folder -> {name: size}, from the opening listing
        self._small: dict[str, bytes] = {}  # the metadata files, read at once on opening
        self._warm()

    def _warm(self) -> None:
        """One recursive listing (every object's size) and one concurrent read of every zarr.json: opening
        a store then costs two round trips instead of two per array (three after an overwrite: the
        pointer to the current generation is read first, and the listing keeps that generation only)."""
        fs = self.fs
        try:
            found = fs.find(self._root, detail=True)
        except OSError as err:
            raise StoreError(f"{self.path}: cannot list the store ({err})") from err
        if self.generation is None and f"{self._root.rstrip('/')}/{POINTER}" in found:
            self.generation = read_pointer(fs, self._root, self.path)  # (a pinned one is in _root already)
            self._root = f"{self._root.rstrip('/')}/{self.generation}"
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
            if self.generation is not None:
                self._root = f"{self._root.rstrip('/')}/{self.generation}"
            self._pid = os.getpid()
        return self._fs

    def _key(self, rel: str) -> str:
        return f"{self._root}/{rel}" if rel else self._root

    def read_bytes(self, rel: str) -> bytes:
        if rel in self._small:
            return self._small[rel]
        key = self._key(rel)
        try:
            try:
                return self.fs.cat_file(key)
            except FileNotFoundError:
                # s3fs checks a whole-object GET against its cached listing of the parent folder, and the
                # filesystem object is shared by every store of the process: a listing that another thread
                # cached while this generation was still uploading lacks objects that exist now. Look
                # again without it, once; a missing object is still missing then.
                self.fs.invalidate_cache(key)
                return self.fs.cat_file(key)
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
        # the generation travels: a copy in another process reads the store this one opened, even if it
        # has been replaced since
        return {"path": self.path, "generation": self.generation}

    def __setstate__(self, state) -> None:
        self.__init__(state["path"], state.get("generation"))


def read_pointer(fs, root: str, url: str) -> str:
    """The generation a replaced store's pointer names (checked: a path inside `URL/generations/`)."""
    where = f"{url.rstrip('/')}/{POINTER}"
    try:
        doc = json.loads(fs.cat_file(f"{root.rstrip('/')}/{POINTER}"))
    except (OSError, ValueError) as err:
        raise StoreError(f"{where}: the store's pointer cannot be read ({err})") from err
    generation = doc.get("generation") if isinstance(doc, dict) and doc.get("format") == POINTER_FORMAT else None
    if not isinstance(generation, str) or not _GENERATION.match(generation):
        raise StoreError(f"{where}: not an EMP store pointer (needs format {POINTER_FORMAT!r} and a generation "
                         f"under {GENERATIONS}/)")
    return generation


def new_generation() -> str:
    """A fresh generation prefix, `generations/<time>-<random>` (time first: they list in write order)."""
    return f"{GENERATIONS}/{time.time_ns():x}-{uuid.uuid4().hex[:8]}"


def exists_store(url: str) -> bool:
    fs, root = filesystem(url)
    fs.invalidate_cache(root)
    return fs.exists(f"{root}/zarr.json") or fs.exists(f"{root}/{POINTER}")


def upload_store(local: Path, url: str) -> None:
    """Upload a committed local store to `url`, so that readers see it only whole.

    Nothing at `url`: the store goes to `url` itself, root zarr.json last. A store already there (an
    overwrite): the store goes whole under a fresh generation, `url/generations/<token>/`, then the
    pointer `url/emp-store.json` is written in one PUT (the switch: readers see the old store until
    then, the new one after), then what neither the new generation nor the one it replaced holds is
    removed. A replaced store at the URL itself loses its root zarr.json at once (a tool that knows no
    pointer then finds no store rather than the old one); its other objects stay for readers that opened
    it before the switch, until the next overwrite. The objects go up concurrently (fsspec's batched
    put)."""
    fs, root = filesystem(url)
    fs.invalidate_cache(root)
    previous: str | None = None  # the generation replaced ("" for a store at the URL itself), or None
    if fs.exists(f"{root}/{POINTER}"):
        previous = read_pointer(fs, root, url)
    elif fs.exists(f"{root}/zarr.json"):
        previous = ""
    if previous is None:
        _put_store(fs, local, root, url, "no store was made there (its zarr.json is written last)")
        return
    generation = new_generation()
    _put_store(fs, local, f"{root}/{generation}", url,
               "the store there is unchanged (the new one was not switched to: re-run to replace it)")
    pointer = {"format": POINTER_FORMAT, "version": 1, "generation": generation}
    put_object(f"{url.rstrip('/')}/{POINTER}", json.dumps(pointer, sort_keys=True).encode())
    _remove_replaced(fs, root, keep=(generation, previous))


def _put_store(fs, local: Path, root: str, url: str, on_failure: str) -> None:
    last = local / "zarr.json"
    files = sorted(p for p in local.rglob("*") if p.is_file() and p != last)
    try:
        if files:
            fs.put([str(p) for p in files], [f"{root}/{p.relative_to(local).as_posix()}" for p in files])
        fs.put_file(str(last), f"{root}/zarr.json")
    except OSError as err:
        raise StoreError(f"{url}: upload failed ({err}); {on_failure}") from err


def _remove_replaced(fs, root: str, keep: tuple[str, str]) -> None:
    """After a switch: remove every object under `root` but the pointer, the new generation and the one
    it replaced (`""`: the store that sat at the URL itself, whose root zarr.json goes now)."""
    current, previous = keep
    base = root.rstrip("/") + "/"
    fs.invalidate_cache(root)
    doomed = []
    for key in fs.find(root):
        rel = key[len(base):] if key.startswith(base) else key
        if rel == POINTER or rel.startswith(current + "/"):
            continue
        in_generation = rel.startswith(GENERATIONS + "/")
        if previous and rel.startswith(previous + "/"):
            continue
        if previous == "" and not in_generation and rel != "zarr.json":
            continue
        doomed.append(key)
    if previous == "" and f"{base}zarr.json" in doomed:  # first: from now on no tool opens the old store
        fs.rm_file(f"{base}zarr.json")
        doomed.remove(f"{base}zarr.json")
    if doomed:
        fs.rm(doomed)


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
