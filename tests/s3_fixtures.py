"""A real S3-protocol server for tests: moto's ThreadedMotoServer on 127.0.0.1, with one bucket.

The server runs in a thread of the test process on a free port and is stopped when the test ends. The
toolkit is pointed at it the way a user points it at any S3-compatible store: the standard AWS
environment variables (AWS_ENDPOINT_URL and credentials), which s3fs (through botocore) reads. Nothing
of the toolkit is mocked; moto only plays the object store.
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest

BUCKET = "emp-test"


@dataclass
class S3Server:
    endpoint: str
    bucket: str

    def url(self, key: str) -> str:
        return f"s3://{self.bucket}/{key.lstrip('/')}"

    def filesystem(self):
        import s3fs

        return s3fs.S3FileSystem(endpoint_url=self.endpoint, skip_instance_cache=True)


def _reset(endpoint: str) -> None:
    # moto keeps its buckets in the process, not in the server: a second server would see the first's
    import urllib.request

    urllib.request.urlopen(urllib.request.Request(f"{endpoint}/moto-api/reset", method="POST"), timeout=10).close()


def _forget_cached_filesystems() -> None:
    # fsspec caches filesystem objects by their arguments: one made for another test's server (another
    # port) would otherwise be reused
    import s3fs

    s3fs.S3FileSystem.clear_instance_cache()


@pytest.fixture
def s3_server(monkeypatch):
    """An S3 endpoint on 127.0.0.1 with an empty bucket `emp-test`, for one test."""
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    try:
        monkeypatch.setenv("AWS_ENDPOINT_URL", endpoint)
        monkeypatch.setenv("AWS_ACCESS_KEY_ID", "testing")
        monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "testing")
        monkeypatch.setenv("AWS_DEFAULT_REGION", "us-east-1")
        for proxy in ("HTTP_PROXY", "HTTPS_PROXY", "http_proxy", "https_proxy"):
            monkeypatch.delenv(proxy, raising=False)
        _forget_cached_filesystems()
        _reset(endpoint)
        s3 = S3Server(endpoint=endpoint, bucket=BUCKET)
        s3.filesystem().mkdir(BUCKET)
        yield s3
    finally:
        _forget_cached_filesystems()
        _reset(endpoint)
        server.stop()
