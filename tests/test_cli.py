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
        if hasattr(cmd, "list_commands"):  # a group (lazy ones load here)
            ctx = typer.Context(cmd)
            for name in cmd.list_commands(ctx):
                yield from walk(cmd.get_command(ctx, name), path + (name,))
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


def _emp(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    import os

    return subprocess.run([sys.executable, "-m", "emp_cli.app", *args], capture_output=True, text=True,
                          env={**os.environ, "COLUMNS": "200", **(env or {})}, timeout=120)


def test_usage_errors_exit_2_with_one_line_naming_the_help(tmp_path):
    """typer vendors click (typer._click): an `except click.ClickException` missed its usage errors,
    which came out as `error: UsageError ... (run with --debug)` and exit 1."""
    for args, message in (
        (["query"], "Missing argument"),
        (["query", str(tmp_path), "SELECT 1", "--nope"], "No such option: --nope"),
        (["nosuch"], "No such command 'nosuch'"),
        (["query", str(tmp_path), "SELECT 1", "--threads", "0"], "Invalid value for '--threads'"),
        (["datasets", "list", "--json", "extra"], "unexpected extra argument"),
        (["validate"], "Missing argument"),
    ):
        res = _emp(*args)
        lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
        assert res.returncode == 2, (args, res.stderr)
        assert len(lines) == 1 and message.lower() in lines[0].lower() and "--help" in lines[0], res.stderr
        assert "UsageError" not in res.stderr and "--debug" not in res.stderr
    assert run_guarded_code(["query"]) == 2  # the in-process entry point agrees


def run_guarded_code(args: list[str]) -> int:
    from emp_cli.console import run_guarded

    return run_guarded(lambda: app(args, standalone_mode=False))


def test_shell_completion_is_on():
    res = _emp("--help")
    assert "--install-completion" in res.stdout and "--show-completion" in res.stdout
    done = _emp(env={"_EMP_COMPLETE": "complete_bash", "COMP_WORDS": "emp que", "COMP_CWORD": "1"})
    assert done.returncode == 0 and done.stdout.split() == ["query"], done.stderr
    opts = _emp(env={"_EMP_COMPLETE": "complete_bash", "COMP_WORDS": "emp query s x --memory", "COMP_CWORD": "4"})
    assert opts.stdout.split() == ["--memory-limit"], opts.stderr
    sub = _emp(env={"_EMP_COMPLETE": "complete_bash", "COMP_WORDS": "emp import a", "COMP_CWORD": "2"})
    assert set(sub.stdout.split()) >= {"av1", "av2"}, sub.stderr  # the lazy import group completes too


def test_help_loads_no_data_library():
    """`emp --help` (and the app's import) must not pay for polars, pyarrow, duckdb, torch, zarr: the
    `import` group, whose adapters need polars, is built on first use."""
    code = ("import sys; sys.argv = ['emp', '--help']\n"
            "from emp_cli.app import main\n"
            "try:\n    main()\nexcept SystemExit:\n    pass\n"
            "heavy = [m for m in ('polars', 'pyarrow', 'duckdb', 'torch', 'zarr', 'lightning') if m in sys.modules]\n"
            "print('HEAVY', heavy, file=sys.stderr)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert "HEAVY []" in res.stderr, res.stderr
    assert "import" in res.stdout and "Import a source" in res.stdout
    res = _emp("import", "--help")  # and the group still lists every adapter when asked
    assert res.returncode == 0 and all(a in res.stdout for a in ("av1", "av2", "logs")), res.stderr


def test_validate_and_datasets_list_speak_json(tmp_path):
    import json

    import zarr
    from conftest import make_scene, store_attrs

    from emp_data.store import StoreWriter

    good, bad, more = tmp_path / "good", tmp_path / "bad", tmp_path / "more"
    for p in (good, bad, more):
        with StoreWriter(p, store_attrs()) as w:
            w.append([make_scene(i) for i in range(3)])
    zarr.open_group(str(bad), mode="r+").attrs["hz"] = 0.0  # a rate of 0 Hz violates the schema
    res = _emp("validate", str(good), "--json")
    doc = json.loads(res.stdout)
    assert res.returncode == 0 and doc["ok"] is True and doc["stores"][0]["scenes"] == 3
    assert doc["stores"][0]["checks_run"] > 0 and doc["stores"][0]["violations"] == []
    res = _emp("validate", str(bad), "--json")
    doc = json.loads(res.stdout)
    assert res.returncode == 1 and doc["ok"] is False
    (violation,) = [v for v in doc["stores"][0]["violations"] if "hz" in v["check"]]
    assert violation["count"] >= 1 and violation["example"]

    home = tmp_path / "home"
    env = {"EMP_HOME": str(home)}
    assert json.loads(_emp("datasets", "list", "--json", env=env).stdout)["datasets"] == {}
    assert _emp("datasets", "add", "two", str(good), str(more), env=env).returncode == 0
    doc = json.loads(_emp("datasets", "list", "--json", env=env).stdout)
    assert doc["datasets"] == {"two": {"paths": [str(good), str(more)]}}
    assert doc["registry"].startswith(str(home))
