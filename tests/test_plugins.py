"""Plug-in adapters: the complete example of docs/adapters.md, installed with pip as a real package, adds
`emp import ethucy` through the `emp.adapters` entry points and imports through it; the built-in adapters
are found the same way."""

from __future__ import annotations

import importlib
import re
import subprocess
from importlib.metadata import entry_points
from pathlib import Path

import numpy as np
import pytest
import typer
from build_tools import wheel_python
from typer.testing import CliRunner

from emp_adapters.base import ENTRY_POINT_GROUP, Adapter, ImportReport, discover_adapters
from emp_cli.commands import import_ as import_cmd
from emp_data.store import open_store

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "adapters.md"


def _doc_blocks() -> tuple[str, str]:
    """The python module and pyproject.toml of the 'Writing your own adapter' section."""
    text = DOC.read_text(encoding="utf-8")
    section = text[text.index("## Writing your own adapter") :]
    module = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    pyproject = re.search(r"```toml\n(.*?)```", section, re.S).group(1)
    return module, pyproject


def test_doc_example_is_a_complete_adapter_in_under_60_lines():
    module, pyproject = _doc_blocks()
    assert len(module.strip().splitlines()) < 60
    assert "ADAPTER = Adapter(" in module and 'ethucy = "emp_ethucy:ADAPTER"' in pyproject
    assert "typer" not in module and "rich" not in module  # a converter: the CLI builds its command
    compile(module, "emp_ethucy.py", "exec")


def test_builtin_adapters_use_the_same_entry_points():
    names = {ep.name: ep.value for ep in entry_points(group=ENTRY_POINT_GROUP)}
    assert names.get("logs") == "emp_adapters.logs.importer:ADAPTER"
    found, _ = discover_adapters()
    assert isinstance(found["logs"], Adapter) and found["logs"].name == "logs"


def _eth_file(path: Path) -> np.ndarray:
    """ETH/UCY-style annotations: pedestrians walking straight at 2.5 Hz, entering at different frames."""
    rows = []
    for p in range(1, 6):
        for k in range(12):
            rows.append((20 * p + 10 * k, p, 1.0 + 0.4 * p * 0.4 * k, 2.0 - 0.12 * k))
    rows = np.array(rows)
    np.savetxt(path, rows, fmt="%.2f", delimiter="\t")
    return rows


@pytest.mark.slow
def test_pip_installed_plugin_adds_a_command_and_imports(tmp_path, monkeypatch):
    module, pyproject = _doc_blocks()
    pkg = tmp_path / "emp-ethucy"
    pkg.mkdir()
    (pkg / "emp_ethucy.py").write_text(module)
    (pkg / "pyproject.toml").write_text(pyproject)
    site = tmp_path / "site"
    python = wheel_python()
    if python is None:
        pytest.skip("no setuptools >= 70.1 (with bdist_wheel) in this or the base interpreter")
    pip = subprocess.run(
        [
            python,
            "-m",
            "pip",
            "install",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "--target",
            str(site),
            str(pkg),
        ],
        capture_output=True,
        text=True,
    )
    assert pip.returncode == 0, pip.stderr
    assert (site / "emp_ethucy-0.1.0.dist-info" / "entry_points.txt").exists()

    # the installed package on the path: entry points are found by importlib.metadata, as after `pip install`
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    found, problems = discover_adapters()
    assert "ethucy" in found and not [p for p in problems if "ethucy" in p]
    app = typer.Typer()
    import_cmd.register(app)  # what `emp` does at start-up
    runner = CliRunner()
    helps = runner.invoke(app, ["import", "--help"], env={"COLUMNS": "200"})
    assert helps.exit_code == 0 and "ethucy" in helps.output and "logs" in helps.output

    rows = _eth_file(tmp_path / "zara.txt")
    (tmp_path / "broken.txt").write_text("1\t2\t3\n")
    out = tmp_path / "eth.emp"
    run = runner.invoke(
        app, ["import", "ethucy", str(tmp_path / "zara.txt"), str(tmp_path / "broken.txt"), "--out", str(out)]
    )
    assert run.exit_code == 0, run.output
    assert "1 scenes written, 1 skipped" in run.output

    store = open_store(out)
    assert len(store) == 1 and store.attrs["source"] == "ethucy"
    scene = store[0]
    d = scene.dense()
    assert scene.scene_id == "zara" and scene.agents["track_id"].tolist() == ["1", "2", "3", "4", "5"]
    frames = np.unique(rows[:, 0])
    np.testing.assert_array_equal(scene.timestamps_ns, np.round(frames / 25.0 * 1e9).astype(np.int64))
    for r in rows:
        a, t = int(r[1]) - 1, int(np.searchsorted(frames, r[0]))
        assert d["valid"][a, t] and d["x"][a, t] == pytest.approx(r[2]) and d["y"][a, t] == pytest.approx(r[3])
    assert d["valid"].sum() == len(rows)
    # walking speed from the positions: pedestrian p moves 0.16 p m and -0.12 m per 0.4 s step
    np.testing.assert_allclose(d["vx"][0, 2:12], 0.16 * 2.5, atol=1e-4)
    status = (tmp_path / "eth.emp.status.csv").read_text()
    assert "broken" in status and "expected 4 columns" in status


def _plugin_app(adapter: Adapter, monkeypatch) -> typer.Typer:
    """`emp import` with one extra adapter, as if an installed package's entry point named it."""
    found, problems = discover_adapters()
    monkeypatch.setattr(import_cmd, "discover_adapters", lambda: ({**found, adapter.name: adapter}, problems))
    app = typer.Typer()
    import_cmd.register(app)
    return app


def test_a_plugin_may_ship_its_own_typer_command(tmp_path, monkeypatch):
    def register(import_app: typer.Typer) -> None:
        @import_app.command("hello")
        def hello(name: str = typer.Option(..., "--name")) -> None:
            """Say hello (the plug-in's own command)."""
            typer.echo(f"hello {name}")

    app = _plugin_app(Adapter(name="hello", help="greets", register=register), monkeypatch)
    res = CliRunner().invoke(app, ["import", "hello", "--name", "emp"])
    assert res.exit_code == 0 and "hello emp" in res.output


def test_generic_command_takes_arguments_options_and_reports_progress(tmp_path, monkeypatch):
    calls = []

    def import_counts(files: list[Path], *, out: Path, scale: float = 1.0, on_progress=None) -> ImportReport:
        """Count files. Example: emp import counts a b --out x"""
        report = ImportReport()
        for k, f in enumerate(files):
            report.count("files")
            on_progress(k + 1, len(files))
            calls.append((f.name, out.name, scale))
        report.write(out)
        return report

    app = _plugin_app(Adapter(name="counts", help="counts files", run=import_counts), monkeypatch)
    runner = CliRunner()
    helps = runner.invoke(app, ["import", "counts", "--help"], env={"COLUMNS": "200"})
    assert helps.exit_code == 0 and "--scale" in helps.output and "Example: emp import counts" in helps.output
    assert "on-progress" not in helps.output
    missing = runner.invoke(app, ["import", "counts", "a"])
    assert missing.exit_code == 2 and "--out" in missing.output  # a keyword-only parameter without default
    res = runner.invoke(app, ["import", "counts", "a", "b", "--out", str(tmp_path / "x"), "--scale", "2"])
    assert res.exit_code == 0, res.output
    assert calls == [("a", "x", 2.0), ("b", "x", 2.0)]
    assert "0 scenes written, 0 skipped" in res.output and "files 2" in res.output
    assert (tmp_path / "x.status.csv").exists()
