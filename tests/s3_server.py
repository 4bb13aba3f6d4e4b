"""A real S3-compatible server on loopback for the object-storage tests.

:func:`start_s3_server` runs moto's S3 server (``moto_server``) as a child
process bound to ``127.0.0.1`` on a free port, with dummy credentials in the
environment, so nothing can reach a real AWS endpoint: every client is
given ``endpoint_url`` pointing here, and the dummy keys would be refused
by AWS anyway. Separate OS processes (a Dask worker, a CLI subprocess)
reach the same server over TCP.

If the server cannot start, :func:`start_s3_server` raises: the tests that
need it fail, never skip.
"""
from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import dataclass

#: Dummy credentials: AWS would reject them, moto accepts anything.
DUMMY_ENV = {"AWS_ACCESS_KEY_ID": "d3dfacs-test-key", "AWS_SECRET_ACCESS_KEY": "d3dfacs-test-secret",
             "AWS_DEFAULT_REGION": "us-east-1", "AWS_EC2_METADATA_DISABLED": "true"}


@dataclass
class S3Server:
    """A running loopback S3 server (a ``moto_server`` child process).

    Attributes
    ----------
    endpoint_url : str
        ``http://127.0.0.1:PORT``.
    process : subprocess.Popen
    """

    endpoint_url: str
    process: subprocess.Popen

    @property
    def storage_options(self) -> dict:
        """s3fs options for this server, with no listing cache (``CURRENT``
        is read with a GET, which s3fs never caches; the store invalidates
        the listings it relies on, and a test checks it with caches on)."""
        return {"client_kwargs": {"endpoint_url": self.endpoint_url},
                "use_listings_cache": False}

    @property
    def cli_options(self) -> list[str]:
        """The same, as ``--storage-option`` arguments."""
        return ["--storage-option", f"endpoint_url={self.endpoint_url}",
                "--storage-option", "use_listings_cache=false"]

    def new_bucket(self, prefix: str = "d3dfacs") -> str:
        """Create a fresh bucket; returns its name."""
        import boto3
        name = f"{prefix}-{uuid.uuid4().hex[:12]}"
        boto3.client("s3", endpoint_url=self.endpoint_url).create_bucket(Bucket=name)
        return name

    def stop(self) -> None:
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait()


def _free_port() -> int:
    with contextlib.closing(socket.socket(socket.AF_INET, socket.SOCK_STREAM)) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_s3_server(timeout_s: float = 30.0) -> S3Server:
    """Start ``moto_server`` on loopback (its own process group, so it runs
    on another core than the tests) and wait until it answers.

    Raises
    ------
    RuntimeError
        If it exits or does not answer within ``timeout_s``.
    """
    import boto3
    os.environ.update(DUMMY_ENV)
    executable = os.path.join(os.path.dirname(sys.executable), "moto_server")
    command = [executable] if os.path.exists(executable) else [
        sys.executable, "-m", "moto.server"]
    port = _free_port()
    log = tempfile.TemporaryFile()  # one line per request; read only on failure
    process = subprocess.Popen(command + ["-H", "127.0.0.1", "-p", str(port)],
                               stdout=log, stderr=subprocess.STDOUT,
                               start_new_session=True, env={**os.environ, **DUMMY_ENV})
    server = S3Server(f"http://127.0.0.1:{port}", process)
    deadline = time.monotonic() + timeout_s
    last_error: Exception | None = None
    while time.monotonic() < deadline:
        if process.poll() is not None:
            log.seek(0)
            raise RuntimeError(f"moto_server exited with {process.returncode}: "
                               f"{log.read().decode(errors='replace')[-2000:]}")
        try:
            boto3.client("s3", endpoint_url=server.endpoint_url).list_buckets()
            return server
        except Exception as error:  # not up yet
            last_error = error
            time.sleep(0.2)
    server.stop()
    raise RuntimeError(f"moto S3 server on {server.endpoint_url} did not start "
                       f"within {timeout_s:g} s: {last_error}")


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
