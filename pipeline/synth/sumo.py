"""SUMO tool plumbing: finding the installation, running its tools, finishing their output files.

`sumo_home()` / `sumo_binary(name)` locate the eclipse-sumo installation and its executables
(InputError when SUMO is missing). `run_tool` runs one tool and `run_parallel` several at once;
a failure is an InputError naming the tool with the first lines of its stderr. `finalize` and
`Scratch` give the callers (`networks.build_network`, `demand.build_demand`) their determinism
and atomicity:

Determinism: the "generated on <date>" header comment SUMO writes (which also records the temp
paths) is replaced by a fixed note, so the same inputs give byte-identical files wherever the
work folder is (callers pass every tool a `--seed` and nothing depends on the clock).

Atomicity: each call works in a private scratch folder `workdir/.build-*` and moves only
finished files to their final names with `os.replace`; the scratch folder is removed on
success and on failure, so a failed call leaves no half-written final file.
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

from pipeline.util.input_error import InputError

_TOOL_TIMEOUT_S = 120
_HEADER_RE = re.compile(rb"<!-- generated on .*?-->\s*", re.DOTALL)


def sumo_home() -> Path:
    """The eclipse-sumo installation (bin/ and tools/); InputError if SUMO is missing."""
    candidates: list[Path] = []
    try:
        import sumo  # the eclipse-sumo wheel

        candidates.append(Path(os.path.dirname(sumo.__file__)))
    except ImportError:
        pass
    if os.environ.get("SUMO_HOME"):
        candidates.append(Path(os.environ["SUMO_HOME"]))
    for home in candidates:
        if (home / "bin").is_dir() and (home / "tools" / "randomTrips.py").is_file():
            return home
    raise InputError("SUMO is not installed: install the 'eclipse-sumo' package (pip install eclipse-sumo==1.28.0)")


def sumo_binary(name: str) -> str:
    """Path of a SUMO executable such as "sumo", "netgenerate", "netconvert", "duarouter"."""
    home = sumo_home()
    for cand in (home / "bin" / name, home / "bin" / f"{name}.exe"):
        if cand.is_file() and os.access(cand, os.X_OK):
            return str(cand)
    raise InputError(f"SUMO executable '{name}' not found in {home / 'bin'}")


def _tool_env() -> dict[str, str]:
    home = sumo_home()
    env = dict(os.environ)
    env["SUMO_HOME"] = str(home)
    env["PATH"] = str(home / "bin") + os.pathsep + env.get("PATH", "")
    return env


def _stderr_summary(stderr: str, max_lines: int = 3) -> str:
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.lower().startswith("error") or "Error" in ln]
    picked = (errors or lines)[:max_lines]
    text = " ".join(picked) if picked else "no message on stderr"
    return text if len(text) <= 500 else text[:497] + "..."


def run_tool(tool: str, args: list[str], cwd: Path) -> None:
    """Run one SUMO tool; InputError naming it, with the first lines of its stderr, on failure."""
    try:
        proc = subprocess.run(
            args, cwd=cwd, env=_tool_env(), capture_output=True, text=True, timeout=_TOOL_TIMEOUT_S, check=False
        )
    except subprocess.TimeoutExpired:
        raise InputError(f"{tool} did not finish within {_TOOL_TIMEOUT_S} s") from None
    except OSError as exc:
        raise InputError(f"{tool} could not be started: {exc}") from None
    if proc.returncode != 0:
        raise InputError(f"{tool} failed (exit code {proc.returncode}): {_stderr_summary(proc.stderr)}")


def run_parallel(jobs: list[tuple[str, list[str]]], cwd: Path) -> None:
    """Run several tools at once (they write different files); the first failure raises."""
    env = _tool_env()
    with contextlib.ExitStack() as stack:
        procs = []
        for tool, args in jobs:
            err = stack.enter_context(tempfile.TemporaryFile(dir=cwd))
            try:
                proc = subprocess.Popen(args, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=err)
            except OSError as exc:
                raise InputError(f"{tool} could not be started: {exc}") from None
            stack.callback(_reap, proc)
            procs.append((tool, proc, err))
        for tool, proc, err in procs:
            try:
                proc.wait(timeout=_TOOL_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                raise InputError(f"{tool} did not finish within {_TOOL_TIMEOUT_S} s") from None
            if proc.returncode != 0:
                err.seek(0)
                msg = err.read().decode("utf-8", "replace")
                raise InputError(f"{tool} failed (exit code {proc.returncode}): {_stderr_summary(msg)}")


def _reap(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def finalize(tmp: Path, final: Path, note: str) -> None:
    """Drop SUMO's dated header comment, put a fixed one, and move the file to its final name."""
    data = tmp.read_bytes()
    body = _HEADER_RE.sub(b"", data)
    decl, sep, rest = body.partition(b"?>")
    if sep and decl.lstrip().startswith(b"<?xml"):
        body = decl + sep + f"\n\n<!-- {note} -->\n".encode() + rest.lstrip()
    else:
        body = f"<!-- {note} -->\n".encode() + body
    tmp.write_bytes(body)
    os.replace(tmp, final)


class Scratch:
    """A private folder under workdir for one call; removed on exit whatever happened."""

    def __init__(self, workdir: Path, stem: str) -> None:
        workdir.mkdir(parents=True, exist_ok=True)
        self.path = Path(tempfile.mkdtemp(prefix=f".build-{stem}-", dir=workdir))

    def __enter__(self) -> Path:
        return self.path

    def __exit__(self, *exc) -> None:
        shutil.rmtree(self.path, ignore_errors=True)
