"""The CLI skeleton: version, help with examples everywhere, one-line errors, tracebacks under --debug."""

from __future__ import annotations

import subprocess
import sys

import typer
from typer.testing import CliRunner

from emp_cli.app import app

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
    plain = subprocess.run(
        [sys.executable, "-m", "emp_cli.app", "validate", str(missing)], capture_output=True, text=True
    )
    assert plain.returncode == 1
    err_lines = [line for line in plain.stderr.splitlines() if line.strip()]
    assert len(err_lines) == 1 and "no such store" in err_lines[0], plain.stderr
    debug = subprocess.run([sys.executable, "-m", "emp_cli.app", "--debug", "validate", str(missing)],
                           capture_output=True, text=True)
    assert debug.returncode == 1 and "Traceback" in debug.stderr


def test_a_reader_that_stops_early_is_not_an_error(tmp_path):
    """`emp query ... --format csv | head -2`: the closed pipe ends the command quietly, with the exit
    code of a process ended by SIGPIPE, not with an error line."""
    from conftest import make_scene, store_attrs

    from emp_data.store import StoreWriter

    with StoreWriter(tmp_path / "s", store_attrs()) as w:
        w.append([make_scene(i, n_agents=8, n_steps=60) for i in range(30)])  # ~1 MB of CSV, > a pipe
    cmd = [sys.executable, "-m", "emp_cli.app", "query", str(tmp_path / "s"), "SELECT * FROM states", "--format", "csv"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    first = proc.stdout.readline()
    proc.stdout.close()
    err = proc.stderr.read().decode()
    proc.wait(timeout=120)
    assert first.startswith(b'"x","y"')
    assert proc.returncode == 141, err
    assert "error" not in err.lower(), err
