"""The wheel ships only `emp_*` top-level packages (PyPI's `adapters` would otherwise replace ours), and
every module of the source folders adapters/ and cli/ under its installed name."""

from __future__ import annotations

import shutil
import subprocess
import zipfile
from pathlib import Path

import pytest
from build_tools import wheel_python

REPO = Path(__file__).resolve().parents[1]
SOURCE_FOLDERS = {"emp_data": "emp_data", "emp_model": "emp_model", "emp_adapters": "adapters", "emp_cli": "cli",
                  "emp_sim": "emp_sim"}


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> zipfile.ZipFile:
    python = wheel_python()
    if python is None:
        pytest.skip("no setuptools >= 70.1 (with bdist_wheel) in this or the base interpreter")
    out = tmp_path_factory.mktemp("wheel")
    # a clean copy of the sources: setuptools reuses a build/ folder, which would ship stale modules
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    for folder in SOURCE_FOLDERS.values():
        if (REPO / folder).is_dir():
            shutil.copytree(REPO / folder, src / folder, ignore=shutil.ignore_patterns("__pycache__"))
    # the build backend called directly: no build isolation, nothing downloaded
    res = subprocess.run(
        [python, "-c", f"from setuptools import build_meta; build_meta.build_wheel({str(out)!r})"],
        capture_output=True, text=True, cwd=src,
    )
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    [path] = out.glob("emp_toolkit-*.whl")
    return zipfile.ZipFile(path)


def test_wheel_ships_only_emp_top_level_packages(wheel):
    tops = {name.split("/")[0] for name in wheel.namelist() if not name.split("/")[0].endswith(".dist-info")}
    assert tops, "the wheel is empty"
    assert all(t.startswith("emp_") for t in tops), sorted(tops)
    assert {"emp_data", "emp_model", "emp_adapters", "emp_cli"} <= tops


def test_wheel_holds_every_source_module_under_its_installed_name(wheel):
    names = set(wheel.namelist())
    missing = []
    for installed, folder in SOURCE_FOLDERS.items():
        for f in (REPO / folder).rglob("*.py"):
            rel = f.relative_to(REPO / folder).as_posix()
            if f"{installed}/{rel}" not in names:
                missing.append(f"{folder}/{rel}")
    assert not missing, f"not in the wheel (add the package to pyproject's [tool.setuptools] packages): {missing}"


def test_wheel_entry_points_name_installed_modules(wheel):
    [ep] = [n for n in wheel.namelist() if n.endswith(".dist-info/entry_points.txt")]
    text = wheel.read(ep).decode()
    assert "emp = emp_cli.app:main" in text
    targets = [line.split("=", 1)[1].strip() for line in text.splitlines() if "=" in line]
    assert targets and all(t.startswith("emp_") for t in targets), targets


def test_no_typer_or_rich_below_the_cli():
    """Adapters and the simulator are converters: progress reaches the CLI through a callback."""
    import ast

    found = []
    for folder in ("adapters", "emp_sim", "emp_data"):
        for f in (REPO / folder).rglob("*.py"):
            for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                    [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                found += [f"{f.relative_to(REPO)}: {n}" for n in names if n.split(".")[0] in ("typer", "rich", "click")]
    assert not found, found
