"""Writer locks: one process writes an output at a time; readers never wait.

A writer holds an exclusive `flock` on a small lock file for as long as it writes, and records
in it who it is (host, pid, when it started, its command line). A second writer's attempt fails
at once and is refused with one line naming the holder and what to do. The kernel drops the lock
when its process ends, however it ends (SIGKILL included), so a lock left by a killed writer is
not held by anyone: the next writer takes it over, says whose it was, and resumes. The file
stays (unlinking a lock file races with a process that has just opened it); an empty file means
the last holder released it cleanly.

flock works across processes of one host and, on Linux NFS v4 mounts, across hosts (it is
mapped to POSIX byte-range locks); on file systems without working locks two writers are not
kept apart (docs/store.md).

Locks are held by the process: taking a lock this process already holds returns the same one
(a quickstart runs several stages in one process; tests run a stage twice in one process).
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from pipeline.util.input_error import InputError

try:
    import fcntl
except ImportError:  # not POSIX: no locking (docs/store.md)
    fcntl = None  # type: ignore[assignment]


@dataclass(frozen=True)
class Holder:
    """Who holds (or last held) a lock."""

    host: str
    pid: int
    started: str  # UTC, ISO 8601
    command: str

    def describe(self) -> str:
        return f"pid {self.pid} on {self.host}, since {self.started} ({self.command})"

    @classmethod
    def me(cls) -> Holder:
        started = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        command = " ".join([Path(sys.argv[0]).name, *sys.argv[1:]])[:200] if sys.argv else "python"
        return cls(socket.gethostname(), os.getpid(), started, command)


class WriterBusy(InputError):
    """Another live process holds the lock."""


_HELD: dict[str, int] = {}  # resolved lock path -> open file descriptor, for this process


def _read_holder(fd: int) -> Holder | None:
    os.lseek(fd, 0, os.SEEK_SET)
    text = os.read(fd, 4096).decode("utf-8", "replace").strip()
    if not text:
        return None
    try:
        return Holder(**json.loads(text))
    except (ValueError, TypeError):
        return None


def acquire(path: Path, what: str, advice: str, wait: bool = False) -> Holder | None:
    """Take the writer lock `path` for `what` (e.g. "split 'train' of STORE"); returns the holder
    whose lock was left behind by a process that is gone (taken over), else None. Refuses with
    WriterBusy (one line: the holder, `advice`) when a live process holds it; with `wait`, waits
    for it instead (for short critical sections such as a manifest's read-modify-write)."""
    path = Path(path)
    key = str(path.resolve())
    if key in _HELD or fcntl is None:
        return None
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _read_holder(fd)
        os.close(fd)
        who = holder.describe() if holder else "another process"
        raise WriterBusy(f"{what} is being written by {who}; {advice}") from None
    left = _read_holder(fd)  # a holder recorded but not released: its process is gone
    os.ftruncate(fd, 0)
    os.lseek(fd, 0, os.SEEK_SET)
    os.write(fd, (json.dumps(asdict(Holder.me())) + "\n").encode())
    os.fsync(fd)
    _HELD[key] = fd
    if left is not None and left.pid != os.getpid() and not wait:
        print(f"{path}: taking over the lock of a writer that is gone ({left.describe()}); resuming its work",
              file=sys.stderr)  # fmt: skip
    return left


def release(path: Path, remove: bool = False) -> None:
    """Let go of a lock this process holds (the file is emptied: a clean release). remove: delete
    the lock file too, while still holding it (a writer that changed nothing leaves nothing)."""
    fd = _HELD.pop(str(Path(path).resolve()), None)
    if fd is None:
        return
    if remove:
        Path(path).unlink(missing_ok=True)
    with contextlib.suppress(OSError):  # a full disk must not keep the lock
        os.ftruncate(fd, 0)
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)


def release_all() -> None:
    """Let go of every lock this process holds (a command has finished, however it finished)."""
    for key in list(_HELD):
        release(Path(key))


def holder_of(path: Path) -> Holder | None:
    """Who holds the lock `path` now (None: nobody, or no lock file); takes no lock (a probe)."""
    path = Path(path)
    if fcntl is None or not path.is_file():
        return None
    if str(path.resolve()) in _HELD:
        return Holder.me()
    fd = os.open(path, os.O_RDONLY)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            return _read_holder(fd) or Holder("?", 0, "?", "another process")
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)
