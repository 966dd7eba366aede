"""The CLI skeleton: version, help with examples everywhere, one-line errors, tracebacks under --debug."""

from __future__ import annotations

import subprocess
import sys

import typer
from typer.testing import CliRunner

from cli.app import app

runner = CliRunner()


def all_commands(group: typer.Typer, prefix=()):
    import typer.main

    click_group = typer.main.get_command(group)

    def walk(cmd, path):
        if hasattr(cmd, "commands"):
            for name, sub in cmd.commands.items():
                yield from walk(sub, path + (name,))
        else:
            yield path, cmd

    yield from walk(click_group, prefix)


def test_version():
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.startswith("emp ")


def test_every_command_has_help_with_an_example():
    seen = []
    for path, cmd in all_commands(app):
        seen.append(" ".join(path))
        res = runner.invoke(app, [*path, "--help"])
        assert res.exit_code == 0, path
        assert "Example" in (cmd.help or "") or "example" in (cmd.help or "").lower(), f"{path} has no example"
    for group in ("import", "simulate", "window", "filter", "normalize", "stats", "query", "datasets", "validate",
                  "train", "finetune", "eval", "predict", "export", "demo"):
        assert any(s.split(" ")[0] == group for s in seen), f"missing command group {group}"


def test_errors_are_one_line_and_debug_shows_traceback(tmp_path):
    missing = tmp_path / "nope"
    plain = subprocess.run([sys.executable, "-m", "cli.app", "validate", str(missing)], capture_output=True, text=True)
    assert plain.returncode == 1
    err_lines = [line for line in plain.stderr.splitlines() if line.strip()]
    assert len(err_lines) == 1 and "no such store" in err_lines[0], plain.stderr
    debug = subprocess.run([sys.executable, "-m", "cli.app", "--debug", "validate", str(missing)],
                           capture_output=True, text=True)
    assert debug.returncode == 1 and "Traceback" in debug.stderr
