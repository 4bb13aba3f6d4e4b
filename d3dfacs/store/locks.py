"""The store's writer locks: ``STORE/.lock`` (held while a commit is built)
and ``STORE/.run.lock`` (held by a whole command that writes arrays:
``ingest``, ``run``, ``check --repair``).

A lock is a small JSON object naming its holder (host, pid, command, time)
and a random token. Every change of a lock file is a compare-and-swap, so
two processes can never both believe they hold it:

* taking a free lock is an exclusive create (``O_EXCL`` on local disk,
  ``PUT If-None-Match: *`` on S3);
* taking over a stale lock replaces exactly the lock that was judged stale:
  on S3 a ``PUT If-Match: <ETag of that lock>``; on local disk the
  read-judge-replace runs under an ``flock`` on ``<lock>.guard`` (a kernel
  lock, released if the process dies);
* releasing deletes the lock only if it still holds our token.

A lock is stale when its holder is a dead process on this host, or when it
is empty or unreadable (a crash between create and write) and older than
the waiter's timeout.
"""
from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
import uuid
from typing import Iterator, Mapping

from ..errors import StoreError
from .paths import _now

LOCK_TIMEOUT_S = 60.0
LOCK_NAMES = (".lock", ".run.lock")
_UNREADABLE = {"host": "?", "pid": None, "command": "?", "time": "?", "unreadable": True}


def _temporary_name(path: str) -> str:
    """Where :meth:`LockMixin._write_local` writes a lock before its rename."""
    return f"{path}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"


def is_lock_file(name: str) -> bool:
    """Whether a store's top-level ``name`` is a lock, its guard, or a lock's
    temporary file (``.lock.<pid>.<8 hex>.tmp``: a concurrent writer's, live)."""
    import re
    return name in LOCK_NAMES or any(
        name == f"{lock}.guard" or re.fullmatch(re.escape(lock) + r"\.\d+\.[0-9a-f]{8}\.tmp", name)
        for lock in LOCK_NAMES)


def describe_holder(holder: Mapping) -> str:
    if holder.get("unreadable"):
        return "an empty or unreadable lock"
    return (f"pid {holder.get('pid')} on {holder.get('host')} "
            f"({holder.get('command')!r}) since {holder.get('time')}")


def how_to_break(holder: Mapping, where: str) -> str:
    """What to do about a lock at ``where`` held by ``holder``, safely."""
    if holder.get("unreadable"):
        return (f"if no d3dfacs command is writing this store, delete {where} (an empty lock "
                "older than the wait timeout is taken over automatically)")
    here = holder.get("host") == socket.gethostname()
    check = (f"'ps -p {holder.get('pid')}' on {holder.get('host')} shows no d3dfacs process "
             f"(a pid of another program means the pid was reused)")
    auto = " (a dead process on this host is noticed automatically)" if here else \
        " (another host's process cannot be checked from here)"
    return f"if {check}, delete {where}{auto}"


def _holder_dead(holder: Mapping) -> bool:
    if holder.get("host") != socket.gethostname() or not isinstance(holder.get("pid"), int):
        return False
    try:
        os.kill(holder["pid"], 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def _is_s3_precondition_failure(error: Exception) -> bool:
    text = str(error)
    return "pre-condition" in text or "PreconditionFailed" in text or "412" in text


@contextlib.contextmanager
def _flock(path: str) -> Iterator[None]:
    import fcntl
    fd = os.open(path, os.O_CREAT | os.O_RDWR, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # closing releases the flock


class LockMixin:
    """Lock methods of :class:`d3dfacs.store.Store`."""

    def lock_notes(self) -> list[str]:
        """One line per lock file present: who holds it, since when, and how
        to break it safely (``d3dfacs check`` prints these)."""
        notes = []
        for name in LOCK_NAMES:
            holder, age = self._read_lock(self.path(name))
            if holder is not None and not (holder.get("pid") == os.getpid()
                                           and holder.get("host") == socket.gethostname()):
                since = "" if age is None else f", {age:.0f} s ago"
                notes.append(f"{name} is held by {describe_holder(holder)}{since}; "
                             + how_to_break(holder, self._url(self.path(name))))
        return notes

    @contextlib.contextmanager
    def lock(self, timeout: float = LOCK_TIMEOUT_S, poll: float = 0.05, *,
             name: str = ".lock", on_wait=None) -> Iterator[dict]:
        """Hold ``STORE/<name>`` (default ``.lock``, the commit lock) for a block.

        A waiter polls until ``timeout`` seconds, then raises
        :class:`StoreError` naming the holder; ``on_wait(description)`` is
        called once when the lock is found taken. Stale locks (see the
        module docstring) are taken over atomically.
        """
        holder = {"host": socket.gethostname(), "pid": os.getpid(),
                  "command": " ".join(sys.argv)[:500], "time": _now().isoformat(),
                  "token": uuid.uuid4().hex}
        path = self.path(name)
        deadline = time.monotonic() + timeout
        told = False
        while not self._acquire(path, holder, stale_after_s=timeout):
            current, _ = self._read_lock(path)
            if on_wait is not None and not told and current is not None:
                on_wait(describe_holder(current))
                told = True
            if time.monotonic() >= deadline:
                who = "unknown holder" if current is None else describe_holder(current)
                advice = how_to_break(current or dict(_UNREADABLE), self._url(path))
                raise StoreError(f"{self._url(path)}: store is locked by {who}; waited "
                                 f"{timeout:g} s; {advice}")
            time.sleep(poll)
        try:
            yield holder
        finally:
            self._release(path, holder["token"])

    def run_lock(self, timeout: float = 3600.0, on_wait=None):
        """Hold ``STORE/.run.lock``, the store-wide writer lock, for a whole
        command that writes arrays or rewrites tables (``ingest``, ``run``,
        ``check --repair``), so such commands on one store take turns.

        Two of them could otherwise plan the same prefixes, erase what the
        other just wrote, or replace tables the other just changed. Same
        protocol as :meth:`lock` (a separate file: the holder still commits
        under :meth:`lock`).
        """
        return self.lock(timeout=timeout, poll=0.5, name=".run.lock", on_wait=on_wait)

    writer_lock = run_lock

    # -- one attempt -----------------------------------------------------------

    def _acquire(self, path: str, holder: dict, stale_after_s: float) -> bool:
        data = json.dumps(holder).encode()
        if self.is_local:
            with _flock(path + ".guard"):
                current, age = self._read_lock(path)
                if current is not None and not self._stale(current, age, stale_after_s):
                    return False
                self._write_local(path, data)
                return True
        if self._exclusive_create(path, data):
            return True
        current, age = self._read_lock(path)
        if current is None or not self._stale(current, age, stale_after_s):
            return False
        return self.put_if_match(path, data, current.get("_etag"))

    @staticmethod
    def _stale(current: Mapping, age_s: float | None, stale_after_s: float) -> bool:
        if current.get("unreadable"):
            return age_s is not None and age_s > stale_after_s
        return _holder_dead(current)

    @staticmethod
    def _write_local(path: str, data: bytes) -> None:
        temporary = _temporary_name(path)
        try:
            with open(temporary, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(temporary, path)
        except OSError:
            # A full disk: never leave an empty lock behind.
            with contextlib.suppress(OSError):
                os.unlink(temporary)
            raise

    def _exclusive_create(self, path: str, data: bytes) -> bool:
        try:
            # s3fs sends PUT with If-None-Match: *, which S3 (since 2024) and
            # moto refuse with 412 when the key exists.
            with self.fs.open(path, "xb") as f:
                f.write(data)
            return True
        except FileExistsError:
            return False
        except (NotImplementedError, ValueError, TypeError):
            # No exclusive create (memory://): advisory, then read back.
            self.fs.invalidate_cache(path)
            if self.fs.exists(path):
                return False
            self.put(path, data)
            return self.fs.cat_file(path) == data
        except OSError as error:
            if _is_s3_precondition_failure(error):
                return False
            raise

    def _release(self, path: str, token: str) -> None:
        if self.is_local:
            with _flock(path + ".guard"):
                current, _ = self._read_lock(path)
                if current is not None and current.get("token") == token:
                    with contextlib.suppress(FileNotFoundError):
                        os.unlink(path)
            return
        current, _ = self._read_lock(path)
        if current is not None and current.get("token") == token:
            with contextlib.suppress(FileNotFoundError):
                self.fs.rm_file(path)

    def _read_lock(self, path: str) -> tuple[dict | None, float | None]:
        """The lock's holder (``None`` if free) and its age in seconds.

        An empty or unparsable lock reads as ``{"unreadable": True, ...}``.
        On object storage the holder carries ``_etag``, for a takeover that
        replaces exactly this lock.
        """
        try:
            if self.is_local:
                with open(path, "rb") as f:
                    data = f.read()
                    age = time.time() - os.fstat(f.fileno()).st_mtime
                etag = None
            else:
                data, etag, modified = self.get_with_etag(path)
                age = time.time() - modified
        except FileNotFoundError:
            return None, None
        try:
            holder = json.loads(data)
            if not isinstance(holder, dict):
                raise ValueError("not an object")
        except (ValueError, UnicodeDecodeError):
            holder = dict(_UNREADABLE)
        if etag is not None:
            holder["_etag"] = etag
        return holder, age
