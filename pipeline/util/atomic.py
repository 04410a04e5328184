"""Atomic file writes: write a temp file beside the target, fsync, then rename onto it.

A reader never sees a half-written file under a final name; a killed writer leaves at most a
`*.tmp-<pid>` file, which later stages ignore and the next run of the same stage removes.

A write that fails for a reason of the file system (full disk, quota, read-only, permissions,
too many open files) raises `WriteError`: one line naming the file and the reason; the temp file
is removed, the files already finished are kept, and re-running the command when the cause is
fixed resumes.
"""

from __future__ import annotations

import errno
import json
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from pipeline.util.input_error import InputError

TMP_MARKER = ".tmp-"

# errno -> what the user can do about it (the OS write errors a stage reports as one line)
_REMEDIES = {
    errno.ENOSPC: "free space on that file system",
    errno.EDQUOT: "free space within your disk quota (or have it raised)",
    errno.EROFS: "remount it read-write or choose another --out",
    errno.EACCES: "check its permissions or choose another --out",
    errno.EPERM: "check its permissions or choose another --out",
    errno.EMFILE: "raise the open-file limit (ulimit -n)",
    errno.ENFILE: "close other programs' files (the system's open-file table is full)",
    errno.EFBIG: "the file system or `ulimit -f` limits the file size: choose another --out",
}
WRITE_ERRNOS = frozenset(_REMEDIES)
_MESSAGES = {os.strerror(e): e for e in WRITE_ERRNOS}  # pyarrow and others may give the text only
RESUME = "re-run the same command to resume (finished parts are kept)"


def write_errno(exc: BaseException) -> int | None:
    """The errno of an OS write error (full disk, quota, read-only, permissions, open files), else None.

    pyarrow raises OSError("... Detail: [errno 28] No space left on device") with errno set in
    recent versions; the number or the text in the message is the fallback."""
    if not isinstance(exc, OSError):
        return None
    if exc.errno in WRITE_ERRNOS:
        return exc.errno
    text = str(exc)
    if (m := re.search(r"\[?errno (\d+)\]?", text, re.IGNORECASE)) and int(m.group(1)) in WRITE_ERRNOS:
        return int(m.group(1))
    return next((e for msg, e in _MESSAGES.items() if msg in text), None)


def describe_write_error(
    path: str | None,
    code: int,
    need: str | None = None,
    stage: str | None = None,
    resume: str = RESUME,
    verb: str = "write",
) -> str:
    """`[stage: ]cannot write PATH: <strerror>[ (need)]; <remedy>, then <resume>` (one line)."""
    head = f"{stage}: " if stage else ""
    more = f" ({need})" if need else ""
    return f"{head}cannot {verb} {path or 'the output'}: {os.strerror(code)}{more}; {_REMEDIES[code]}, then {resume}"


class WriteError(InputError):
    """A file could not be written (full disk, quota, read-only, permissions, open files): the CLI
    prints it as one `error:` line and exits 2. `need`: how much space the remaining work needs,
    where the stage knows it."""

    def __init__(self, path: str, code: int, need: str | None = None) -> None:
        self.path, self.code, self.need = str(path), code, need
        super().__init__(describe_write_error(self.path, code, need))

    def __reduce__(self):  # keep the class and fields across process boundaries (ingest workers)
        return (WriteError, (self.path, self.code, self.need))

    def needing(self, need: str | None) -> WriteError:
        """The same error, saying how much space the remaining work needs."""
        return WriteError(self.path, self.code, need) if need else self

    def describe(self, stage: str | None = None, resume: str = RESUME) -> str:
        return describe_write_error(self.path, self.code, self.need, stage, resume)


def temp_path_for(path: Path) -> Path:
    return path.with_name(f"{path.name}{TMP_MARKER}{os.getpid()}")


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temp path to write; on success it is fsynced and renamed onto `path`.

    An OS write error (write_errno) of the temp file, its folder or the rename raises WriteError
    naming `path`; the temp file is removed whatever happens."""
    path = Path(path)
    tmp = temp_path_for(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        yield tmp
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        code = write_errno(exc)
        mine = exc.filename is None or Path(exc.filename) in (tmp, path) or Path(exc.filename) in path.parents
        if code is None or not mine:  # another error, or one of another file (a read of an input)
            raise
        raise WriteError(str(path), code) from None
    finally:
        with suppress(OSError):  # on a read-only file system even a missing file's unlink fails
            tmp.unlink(missing_ok=True)


def write_bytes_atomic(path: str | Path, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_json_atomic(path: str | Path, obj: object) -> None:
    write_bytes_atomic(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode("utf-8"))


def remove_stale_temps(directory: Path, prefix: str = "") -> int:
    """Delete `<prefix>*.tmp-*` files left by killed writers; returns how many."""
    if not directory.is_dir():
        return 0
    removed = 0
    for p in directory.iterdir():
        if p.name.startswith(prefix) and TMP_MARKER in p.name:
            p.unlink(missing_ok=True)
            removed += 1
    return removed
