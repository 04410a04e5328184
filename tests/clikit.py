"""The CLI as tests drive it: one runner, and the one-line refusal of a command."""

from __future__ import annotations

from typer.testing import CliRunner

from cli import app

runner = CliRunner()


def report_error_line(args: list[str]) -> str:
    """The one `error:` line of a refused `ecd report` (exit code 2, no traceback)."""
    res = runner.invoke(app, ["report", *args])
    lines = res.output.strip().splitlines()
    assert res.exit_code == 2, res.output
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in res.output, res.output
    return lines[0]
