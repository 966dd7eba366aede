"""A network that stops in the middle of an upload, for tests on the S3 server of `s3_fixtures`.

`CutoffProxy` forwards TCP between a client and the server on 127.0.0.1 until the client has sent
`allow` bytes, then forwards nothing more from the client (the connection stays open, as a link that
went dead does): the request it was sending never arrives whole, so the server stores none of it, and
the client hangs until it is killed. `run_killed_at_cutoff` runs a Python child against the proxy and
SIGKILLs it once the cut-off is reached: an upload interrupted mid-way by a dead client, with nothing of
the toolkit replaced.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
from pathlib import Path
from urllib.parse import urlparse

TESTS = Path(__file__).resolve().parent


class CutoffProxy:
    def __init__(self, endpoint: str, allow: int) -> None:
        url = urlparse(endpoint)
        self.upstream = (url.hostname, url.port)
        self.allow, self.sent = allow, 0
        self.cut = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._sockets: list[socket.socket] = []
        self.server = socket.create_server(("127.0.0.1", 0))
        self.endpoint = f"http://127.0.0.1:{self.server.getsockname()[1]}"
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self.server.accept()
            except OSError:
                return
            upstream = socket.create_connection(self.upstream, timeout=30)
            upstream.settimeout(None)
            self._sockets += [client, upstream]
            threading.Thread(target=self._pump, args=(client, upstream, True), daemon=True).start()
            threading.Thread(target=self._pump, args=(upstream, client, False), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, from_client: bool) -> None:
        try:
            while not self._stop.is_set():
                data = src.recv(65536)
                if not data:
                    break
                if from_client:
                    with self._lock:
                        room = max(0, self.allow - self.sent)
                        self.sent += min(room, len(data))
                    if room < len(data):
                        dst.sendall(data[:room])
                        self.cut.set()
                        self._stop.wait()  # the link is dead from here on: nothing more goes through
                        return
                dst.sendall(data)
        except OSError:
            pass

    def close(self) -> None:
        self._stop.set()
        self.server.close()
        for s in self._sockets:
            try:
                s.close()
            except OSError:
                pass


def run_killed_at_cutoff(code: str, endpoint: str, allow: int, timeout: float = 60.0) -> CutoffProxy:
    """Run `code` (Python; `tests/` is on its path) in a child whose S3 endpoint is a `CutoffProxy` to
    `endpoint`; SIGKILL the child once it has sent `allow` bytes. Fails if the child ends by itself."""
    proxy = CutoffProxy(endpoint, allow)
    env = {**os.environ, "AWS_ENDPOINT_URL": proxy.endpoint, "PYTHONPATH": os.pathsep.join(
        [str(TESTS), str(TESTS.parent), os.environ.get("PYTHONPATH", "")])}
    child = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        while not proxy.cut.wait(0.1):
            if child.poll() is not None:
                out = child.stdout.read().decode(errors="replace") if child.stdout else ""
                raise AssertionError(f"the child ended (rc {child.returncode}) before the cut-off: {out[-2000:]}")
            if timeout <= 0:
                raise AssertionError("the child never reached the cut-off")
            timeout -= 0.1
        child.kill()
        child.wait(timeout=30)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(timeout=30)
        proxy.close()
    assert child.returncode == -9, child.returncode
    return proxy
