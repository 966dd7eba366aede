"""The store folder and the process's bounded pool of open shard files.

A store folder is opened once (`StoreDir`) and every shard file relative to its descriptor, so a reader
never mixes an old and a new store renamed over it. The number of shard files held open is bounded by a
quarter of the process's limit on open files (`OpenFiles`), shared by every store the process reads.
"""

from __future__ import annotations

import errno
import os
import stat
import threading
from collections import OrderedDict

from emp_data.errors import StoreError


def os_error_text(err: OSError) -> str:
    """An OS error in words; running out of descriptors says which limit and how to raise it."""
    if err.errno in (errno.EMFILE, errno.ENFILE):
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        return (f"too many open files (this process may have {soft:,}, at most {hard:,}): raise the limit "
                "with `ulimit -n`, or read fewer stores at once")
    return str(err.strerror or err)


class StoreDir:
    """A store folder opened once: every later file is opened relative to this descriptor.

    Replacing a store renames a new folder over the old one; a reader that had opened the old folder keeps
    reading the old folder's files (or fails cleanly if they were deleted), so it never mixes the two.
    """

    def __init__(self, path: str) -> None:
        self.path = path
        try:
            self.fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        except OSError as err:
            raise StoreError(f"{path}: cannot open the store folder: {os_error_text(err)}") from err

    def open(self, rel: str) -> int:
        try:
            return os.open(rel, os.O_RDONLY, dir_fd=self.fd)
        except FileNotFoundError:
            raise
        except OSError as err:
            raise StoreError(f"{self.path}/{rel}: {os_error_text(err)}") from err

    def read_bytes(self, rel: str) -> bytes:
        fd = self.open(rel)
        try:
            size = os.fstat(fd).st_size
            return os.pread(fd, size, 0)
        finally:
            os.close(fd)

    def listdir(self, rel: str) -> list[str]:
        try:
            fd = os.open(rel, os.O_RDONLY | os.O_DIRECTORY, dir_fd=self.fd)
        except FileNotFoundError:
            return []
        except OSError as err:
            raise StoreError(f"{self.path}/{rel}: {os_error_text(err)}") from err
        try:
            return os.listdir(fd)  # (which opens one more descriptor of its own)
        except OSError as err:
            raise StoreError(f"{self.path}/{rel}: {os_error_text(err)}") from err
        finally:
            os.close(fd)

    def shard_sizes(self, rel: str) -> dict[str, int]:
        """Name -> size in bytes of the files in folder `rel` (empty if it is not there)."""
        try:
            fd = os.open(rel, os.O_RDONLY | os.O_DIRECTORY, dir_fd=self.fd)
        except FileNotFoundError:
            return {}
        except OSError as err:
            raise StoreError(f"{self.path}/{rel}: {os_error_text(err)}") from err
        try:
            with os.scandir(fd) as it:
                return {e.name: e.stat(follow_symlinks=False).st_size for e in it}
        except OSError as err:
            raise StoreError(f"{self.path}/{rel}: {os_error_text(err)}") from err
        finally:
            os.close(fd)

    def is_link(self, rel: str) -> bool:
        try:
            return stat.S_ISLNK(os.stat(rel, dir_fd=self.fd, follow_symlinks=False).st_mode)
        except FileNotFoundError:
            return False

    def __del__(self) -> None:
        try:
            if _shared_pool is not None:
                _shared_pool.forget(self)
            os.close(self.fd)
        except Exception:
            pass


def _file_budget() -> int:
    """How many shard files the process's pool keeps open: a quarter of its soft limit on open files.

    A training store of AV2's size has tens of thousands of shard files and a random epoch touches all
    of them; holding one descriptor per file ran out of descriptors at Linux's usual soft limit of 1,024
    ("Too many open files") after a few thousand scenes. The limit itself is left as it is: a program that
    wants fewer reopenings calls `raise_open_file_limit()` before its first read.
    """
    try:
        import resource
    except ImportError:  # not a POSIX system
        return 128
    soft, _hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY:
        soft = 65536
    return max(16, int(soft) // 4)


def raise_open_file_limit(want: int = 65536) -> int:
    """Raise this process's soft limit on open files towards its hard limit (at most `want`), as
    large-file readers do, so that big stores rarely reopen shard files; returns the soft limit now in
    force. Explicit, never a side effect of opening a store: call it before the first read (the pool
    reads the limit when it is made)."""
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = want if hard == resource.RLIM_INFINITY else min(hard, want)
    if soft != resource.RLIM_INFINITY and soft < target:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError):
            pass
    return int(soft)


class OpenFiles:
    """Shard files open for reading, at most `limit` of them; the oldest is closed first and opened again
    (through its store folder's descriptor) when it is next needed.

    The limit on open files is the process's, so one pool serves every store a process reads
    (`shared_open_files`): a dataset imported in shards opens one store per shard. A reader keeps the
    descriptors it was given in a dict of its own, so that a hit costs one dict lookup; the pool takes a
    descriptor out of that dict when it closes the file. A store folder's end closes its files (`forget`).
    (A forked process, a DataLoader worker, keeps using its copies of the descriptors: pread has no file
    position to share, and closing a copy leaves the parent's file open.)
    """

    def __init__(self, limit: int | None = None) -> None:
        self.limit = _file_budget() if limit is None else max(1, limit)
        self.opened = 0  # files opened over the pool's life (a benchmark's and a test's figure)
        self._entries: OrderedDict[tuple[int, str], tuple[int, dict[int, int], int]] = OrderedDict()
        # held from taking a descriptor to the end of its read: a thread that opened a file meanwhile
        # could close it, and its number could already name another file
        self.lock = threading.RLock()

    def open(self, root: StoreDir, rel: str, owner: dict[int, int], slot: int) -> int:
        """Open the file `rel` of the store at `root` and put its descriptor in owner[slot], from where the
        pool removes it when it closes the file (FileNotFoundError if the file is not there). Call it with
        `lock` held, and keep holding it while the descriptor is used."""
        key = (id(root), rel)
        if key in self._entries:  # a reader made again for the same array (after a fork) replaces the old
            self._close(key)
        while len(self._entries) >= self.limit:
            self._close(next(iter(self._entries)))
        fd = root.open(rel)
        self.opened += 1
        self._entries[key] = (fd, owner, slot)
        owner[slot] = fd
        return fd

    def _close(self, key: tuple[int, str]) -> None:
        fd, owner, slot = self._entries.pop(key)
        owner.pop(slot, None)
        os.close(fd)

    def forget(self, root: StoreDir) -> None:
        """Close the files of a store folder that is going away (before its id can be reused)."""
        with self.lock:
            for key in [key for key in self._entries if key[0] == id(root)]:
                self._close(key)

    def __len__(self) -> int:
        return len(self._entries)

    def close(self) -> None:
        with self.lock:
            while self._entries:
                self._close(next(iter(self._entries)))

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass


_shared_pool: OpenFiles | None = None


def shared_open_files() -> OpenFiles:
    """The process's pool of open shard files (made on first use: it reads the limit on open files)."""
    global _shared_pool
    if _shared_pool is None:
        _shared_pool = OpenFiles()
    return _shared_pool
