"""One writing run per dataset folder: a lock file naming its holder.

:func:`~bayesgrasp.data.parallel.run_generation` holds a :class:`FolderLock`
on its output folder from before it reads the manifest until it returns, so
two runs into one folder cannot both pass the configuration check, plan the
same shards, or interleave manifest saves.  The lock is the file
``bayesgrasp.lock`` in the folder, holding JSON ``{pid, host, token, started,
command}`` of the run that holds it.

- Acquiring is atomic: the holder's JSON is written to a temporary file of its
  own and hard-linked to the lock name (``os.link`` fails if the name exists),
  so a lock file is never seen half-written.  Where hard links are not
  supported, an ``O_CREAT | O_EXCL`` create is used instead.
- A lock held by a live process is refused with :class:`FolderLockedError`
  naming the PID and host.  A lock whose holder is on *this* host and no longer
  runs (killed, crashed, a zombie) is stale: it is taken over
  (:attr:`FolderLock.took_over` records whose it was).  A lock from another host
  is never taken over (its PID cannot be checked here): the message says which
  file to delete once that run is known to be gone.
- Breaking a stale lock is serialised with ``fcntl.flock`` on the stale lock
  file and only removes the file if it still holds the stale token, so two
  runs that find the same stale lock cannot both take over (on systems without
  ``fcntl`` this last step is unserialised).

Only the driver process takes the lock.  Worker processes of the same run
(local pool workers writing shards) do not: they write unique temporary names
(:func:`~bayesgrasp.data.storage.unique_tmp_path`) and rename them into place.
"""

from __future__ import annotations

import json
import os
import socket
import sys
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from bayesgrasp.data.storage import unique_tmp_path

__all__ = ["LOCK_FILENAME", "FolderLock", "FolderLockedError", "LockHolder", "pid_alive", "read_lock"]

#: Name of the lock file inside a dataset folder.
LOCK_FILENAME = "bayesgrasp.lock"


@dataclass(frozen=True)
class LockHolder:
    """Who holds (or held) a folder lock."""

    pid: int
    host: str
    token: str
    started: float
    command: str = ""

    def describe(self) -> str:
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(self.started))
        return f"PID {self.pid} on host {self.host}, since {when}" + (f", {self.command}" if self.command else "")


class FolderLockedError(RuntimeError):
    """The folder is locked by another run (or its lock file cannot be read).

    Attributes:
        path: the lock file.
        holder: the holder named in it (None if unreadable).
    """

    def __init__(self, path: Path, holder: LockHolder | None, reason: str) -> None:
        self.path, self.holder = path, holder
        super().__init__(reason)


def read_lock(path: str | Path) -> LockHolder | None:
    """The holder recorded in lock file ``path``; None if there is no such file.

    Raises:
        ValueError: the file exists but does not hold a lock record.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        return None
    try:
        raw = json.loads(text)
        return LockHolder(pid=int(raw["pid"]), host=str(raw["host"]), token=str(raw["token"]),
                          started=float(raw["started"]), command=str(raw.get("command", "")))
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a lock record ({type(err).__name__}: {err})") from err


def pid_alive(pid: int) -> bool:
    """Does process ``pid`` run on this host?  (Zombies count as dead; unknown counts as alive.)"""
    if isinstance(pid, bool) or not isinstance(pid, int):
        raise TypeError(f"pid must be an int, got {type(pid).__name__}")
    if pid <= 0:
        return False
    if os.name == "nt":  # pragma: no cover - os.kill(pid, 0) would terminate the process on Windows
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # exists, owned by someone else
    except OSError:  # pragma: no cover - unexpected: be safe, never take over a maybe-live lock
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True
    state = stat.rsplit(")", 1)[-1].split()[:1]
    return state not in (["Z"], ["X"])


class FolderLock:
    """Exclusive lock on a dataset folder for the duration of a writing run.

    Use as a context manager (or :meth:`acquire` / :meth:`release`)::

        with FolderLock(out) as lock:
            ...  # write shards and the manifest

    Args:
        folder: the folder (created if missing).
        command: what holds the lock, recorded for the refusal message.
        wait_unreadable_s: how long an unreadable lock file is re-read (it may be
            mid-write on a file system without hard links) before giving up.

    Raises (from :meth:`acquire`):
        FolderLockedError: another live run holds the folder, a lock from another host
            is present, or the lock file is unreadable.
    """

    def __init__(self, folder: str | Path, *, command: str = "", wait_unreadable_s: float = 1.0) -> None:
        self.folder = Path(folder)
        self.path = self.folder / LOCK_FILENAME
        if not command and sys.argv:
            command = " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])
        self.command = command if len(command) <= 200 else command[:197] + "..."
        self.wait_unreadable_s = float(wait_unreadable_s)
        self.holder: LockHolder | None = None
        #: The stale holder whose lock this one replaced (seen dead while acquiring), if any.
        self.took_over: LockHolder | None = None

    @property
    def held(self) -> bool:
        return self.holder is not None

    def acquire(self) -> "FolderLock":
        """Take the lock (taking over a stale one); returns self."""
        if self.held:
            raise RuntimeError(f"{self.path}: this FolderLock is already held")
        self.folder.mkdir(parents=True, exist_ok=True)
        me = LockHolder(pid=os.getpid(), host=socket.gethostname(), token=uuid.uuid4().hex,
                        started=time.time(), command=self.command)
        unreadable_since: float | None = None
        for _ in range(100):
            if self._create(me):
                self.holder = me
                return self
            try:
                other = read_lock(self.path)
            except ValueError as err:
                unreadable_since = unreadable_since or time.monotonic()
                if time.monotonic() - unreadable_since >= self.wait_unreadable_s:
                    raise FolderLockedError(
                        self.path, None, f"{self.folder} has an unreadable lock file {self.path} ({err}); "
                        "if no bayesgrasp run is writing this folder, delete that file") from err
                time.sleep(0.02)
                continue
            if other is None:
                continue  # released between our attempt and the read: try again
            if other.host != me.host:
                raise FolderLockedError(
                    self.path, other, f"{self.folder} is locked by another run ({other.describe()}); its host "
                    f"is not this one ({me.host}), so whether it still runs cannot be checked: wait for it, "
                    f"use another folder, or delete {self.path} once that run is known to be gone")
            if pid_alive(other.pid):
                raise FolderLockedError(
                    self.path, other, f"{self.folder} is being written by another run ({other.describe()}): "
                    f"wait for it to finish or use another output folder (lock file {self.path})")
            self.took_over = other  # stale: remove it (unless a rival already did) and try again
            self._break_stale(other)
        raise FolderLockedError(self.path, None, f"{self.folder}: could not take the lock {self.path} "
                                "(other runs keep taking it)")

    def release(self) -> None:
        """Remove the lock file if it is still this lock's (idempotent)."""
        if self.holder is None:
            return
        try:
            current = read_lock(self.path)
        except ValueError:
            current = None
        if current is not None and current.token == self.holder.token:
            self.path.unlink(missing_ok=True)
        self.holder = None

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.release()

    def _create(self, me: LockHolder) -> bool:
        """Atomically create the lock file holding ``me``; False if it exists."""
        data = json.dumps(asdict(me), sort_keys=True)
        tmp = unique_tmp_path(self.path)
        try:
            with open(tmp, "w") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            try:
                os.link(tmp, self.path)
                return True
            except FileExistsError:
                return False
            except OSError:  # no hard links on this file system
                try:
                    fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
                except FileExistsError:
                    return False
                with os.fdopen(fd, "w") as fh:
                    fh.write(data)
                    fh.flush()
                    os.fsync(fh.fileno())
                return True
        finally:
            tmp.unlink(missing_ok=True)

    def _break_stale(self, stale: LockHolder) -> bool:
        """Remove the lock file if it still names ``stale``; True if this call removed it."""
        try:
            fd = os.open(self.path, os.O_RDWR)
        except FileNotFoundError:
            return False
        try:
            _flock(fd)
            try:
                current = read_lock(self.path)
            except ValueError:
                return False
            if current is None or current.token != stale.token:
                return False  # someone else broke it (and perhaps took the folder) first
            self.path.unlink(missing_ok=True)
            return True
        finally:
            os.close(fd)  # also drops the flock


def _flock(fd: int) -> None:
    try:
        import fcntl
    except ImportError:  # pragma: no cover - Windows
        return
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
    except OSError:  # pragma: no cover - file systems without flock: unserialised
        pass


def lock_summary(holder: LockHolder | None) -> dict[str, Any] | None:
    """A holder as a plain dict (for summaries and JSON), or None."""
    return None if holder is None else asdict(holder)
