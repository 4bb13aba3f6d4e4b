"""A real S3-compatible server on loopback for the object-storage tests.

:func:`start_s3_server` runs moto's S3 server in a thread of this process,
bound to ``127.0.0.1`` on a free port, with dummy credentials in the
environment, so nothing can reach a real AWS endpoint: every client is
given ``endpoint_url`` pointing here, and the dummy keys would be refused
by AWS anyway. Separate OS processes (a Dask worker, a CLI subprocess)
reach the same server over TCP.

If the server cannot start, :func:`start_s3_server` raises: the tests that
need it fail, never skip.
"""
from __future__ import annotations

import contextlib
import logging
import os
import socket
import time
import uuid
from dataclasses import dataclass

#: Dummy credentials: AWS would reject them, moto accepts anything.
DUMMY_ENV = {"AWS_ACCESS_KEY_ID": "d3dfacs-test-key", "AWS_SECRET_ACCESS_KEY": "d3dfacs-test-secret",
             "AWS_DEFAULT_REGION": "us-east-1", "AWS_EC2_METADATA_DISABLED": "true"}


@dataclass
class S3Server:
    """A running loopback S3 server.

    Attributes
    ----------
    endpoint_url : str
        ``http://127.0.0.1:PORT``.
    """

    endpoint_url: str
    _server: object

    @property
    def storage_options(self) -> dict:
        """s3fs options for this server; no instance cache, no listing cache,
        so a re-opened store really re-reads ``CURRENT``."""
        return {"client_kwargs": {"endpoint_url": self.endpoint_url},
                "skip_instance_cache": True, "use_listings_cache": False}

    @property
    def cli_options(self) -> list[str]:
        """The same, as ``--storage-option`` arguments."""
        return ["--storage-option", f"endpoint_url={self.endpoint_url}",
                "--storage-option", "skip_instance_cache=true",
                "--storage-option", "use_listings_cache=false"]

    def new_bucket(self, prefix: str = "d3dfacs") -> str:
        """Create a fresh bucket; returns its name."""
        import boto3
        name = f"{prefix}-{uuid.uuid4().hex[:12]}"
        boto3.client("s3", endpoint_url=self.endpoint_url).create_bucket(Bucket=name)
        return name

    def stop(self) -> None:
        self._server.stop()


def _free_port() -> int:
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_s3_server(timeout_s: float = 20.0) -> S3Server:
    """Start moto's S3 server on loopback and wait until it answers.

    Raises
    ------
    RuntimeError
        If it does not answer within ``timeout_s``.
    """
    os.environ.update(DUMMY_ENV)
    from moto.server import ThreadedMotoServer
    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # one log line per request otherwise
    port = _free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    endpoint = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + timeout_s
    last_error: Exception | None = None
    while time.monotonic() < deadline:
        try:
            import boto3
            boto3.client("s3", endpoint_url=endpoint).list_buckets()
            return S3Server(endpoint, server)
        except Exception as error:  # not up yet
            last_error = error
            time.sleep(0.1)
    server.stop()
    raise RuntimeError(f"moto S3 server on {endpoint} did not start: {last_error}")


_SHARED: S3Server | None = None


def shared_s3_server() -> S3Server:
    """One server per test session, shared by every test module that asks
    (stopped when the interpreter exits)."""
    global _SHARED
    if _SHARED is None:
        import atexit
        _SHARED = start_s3_server()
        atexit.register(_SHARED.stop)
    return _SHARED
