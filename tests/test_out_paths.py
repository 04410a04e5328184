"""Every command that takes --out refuses a path that cannot be its output in one `error:` line and
exit 2, before it writes anything: a file where it writes a folder, a folder where it writes a
file, a path under a file. The commands come from the CLI itself, so a new one is covered."""

from __future__ import annotations

import subprocess
import sys
import typing
from enum import Enum
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from cli import FILE_OUTPUTS, app

runner = CliRunner()
ROOT = Path(__file__).resolve().parents[1]


def _commands(group, path=()):
    """(command path, click command) of every leaf command of the CLI."""
    for name, sub in group.commands.items():
        if hasattr(sub, "commands"):
            yield from _commands(sub, (*path, name))
        else:
            yield (*path, name), sub


def _filler(param, scratch: Path) -> str:
    """A value the CLI accepts for a required parameter (the --out check runs before the command uses any)."""
    kind = param.type_descriptor.annotation
    kind = typing.get_args(kind)[0] if typing.get_args(kind) else kind  # list[Path] -> Path
    if isinstance(kind, type) and issubclass(kind, Enum):
        return next(iter(kind)).value
    if kind in (int, float):
        return "1"
    return str(scratch / "missing")


def _args(command, out: Path, scratch: Path) -> list[str]:
    args = []
    for p in command.params:
        if p.name == "out" or not p.required:
            continue
        value = _filler(p, scratch)
        args += [value] if p.param_type_name == "argument" else [p.opts[0], value]
    return [*args, "--out", str(out)]


CLI = typer.main.get_command(app)
WITH_OUT = {" ".join(path): cmd for path, cmd in _commands(CLI) if any(p.name == "out" for p in cmd.params)}


def test_the_list_of_commands_with_out_is_the_clis():
    # the commands of the issue that found the tracebacks, and every file-writing one named in cli.py exists
    assert {"eval", "tokenise", "embed", "train il", "train ppo", "ingest", "synth", "quickstart"} <= set(WITH_OUT)
    assert set(WITH_OUT) >= FILE_OUTPUTS


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() if p.is_file() else b"" for p in sorted(folder.rglob("*"))}


@pytest.mark.parametrize("name", sorted(WITH_OUT))
def test_an_out_that_cannot_be_the_output_is_one_line_and_changes_nothing(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # a command's other defaults (data/store, runs/...) must not be written either
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    a_file = scratch / "a-file"
    a_file.write_text("keep me\n")
    a_folder = scratch / "a-folder"
    a_folder.mkdir()
    wrong = [a_file / "under.json"] + ([a_folder] if name in FILE_OUTPUTS else [a_file])
    for out in wrong:
        before = _snapshot(tmp_path)
        res = runner.invoke(app, [*name.split(), *_args(WITH_OUT[name], out, scratch)])
        lines = res.output.strip().splitlines()
        assert res.exit_code == 2, (name, out, res.output)
        assert len(lines) == 1 and lines[0].startswith(f"error: --out {out}:"), (name, res.output)
        assert _snapshot(tmp_path) == before, name  # nothing written, nothing removed


@pytest.mark.slow  # a subprocess: left out of the quick tier
def test_a_real_process_prints_one_line_on_stderr(tmp_path):
    """The path the issue found: `ecd eval --out FILE` in a process of its own, no traceback."""
    a_file = tmp_path / "a-file"
    a_file.write_text("x")
    res = subprocess.run([sys.executable, str(ROOT / "cli.py"), "eval", "--planners", "expert", "--out", str(a_file)],
                         capture_output=True, text=True, cwd=tmp_path)  # fmt: skip
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip().splitlines() == [f"error: --out {a_file}: is a file; ecd eval writes a folder there; "
                                               "choose another --out"]  # fmt: skip
    assert a_file.read_text() == "x"
