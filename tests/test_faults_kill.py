"""SIGKILL at random moments during real `emp` subprocesses, and two writers racing for one output path.

Each command is first run uninterrupted (as a subprocess, which also measures its duration); then, for
several seeds, the same command is started again and killed with SIGKILL after a delay drawn from a seeded
RNG within that duration. After each kill: nothing half-written is visible at the final path (it is absent,
or it is the complete store), every store that exists validates, and re-running the same command finishes
with a store byte-identical to the uninterrupted one (every file compared). Training is resumed with
`--resume` and must reach the uninterrupted run's metrics (tolerance below).

The killed subprocess runs the real CLI entry point (`emp_cli.app.main`) with the store's part size set to 2
scenes, so that kills land between durable parts and resume really skips work; the reference and the
re-run use the same part size (in-process, through the same Typer app).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from av2_fixtures import make_copies
from logs_synth import fleet_log, write_parquet_ms_compass_kmh
from train_fixtures import normalized_store, tiny_options
from typer.testing import CliRunner

import emp_data.storage.writer as store_module
from emp_cli.app import app
from emp_data.validate import validate_store

REPO = Path(__file__).resolve().parents[1]
PART = 2
# the real entry point, with small parts (the only difference from `python -m emp_cli.app`)
LAUNCH = (f"import sys, emp_data.storage.writer as s; s.PART_SCENES = {PART}; sys.argv = ['emp', *sys.argv[1:]]; "
          "from emp_cli.app import main; main()")
SEEDS = (11, 12, 13)
# training: with deterministic CPU kernels a resumed run is bit-identical; the stated tolerance is 1e-6
TRAIN_RTOL = 1e-6


def files_of(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO), "COLUMNS": "200", "NO_COLOR": "1"}


def run_sub(args: list[str]) -> tuple[int, str, float]:
    """Run `emp ARGS` to the end in a subprocess; (exit code, output, seconds)."""
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, "-c", LAUNCH, *args], cwd=REPO, env=_env(), capture_output=True,
                         text=True, timeout=300)
    return res.returncode, res.stdout + res.stderr, time.monotonic() - t0


def kill_after(args: list[str], delay: float) -> int:
    """Start `emp ARGS` and SIGKILL it after `delay` seconds (or let it finish first); its return code."""
    proc = subprocess.Popen([sys.executable, "-c", LAUNCH, *args], cwd=REPO, env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        proc.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    return proc.returncode


def run_in_process(args: list[str], monkeypatch) -> str:
    monkeypatch.setattr(store_module, "PART_SCENES", PART)
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0 and res.exception is None, (args, res.output, res.exception)
    return res.output


def assert_no_half_store(out: Path, reference: dict[str, bytes]) -> None:
    """The final path holds nothing, or the complete store (then it validates and equals the reference)."""
    if out.exists():
        report = validate_store(str(out))
        assert report.ok, [v.check for v in report.violations]
        assert files_of(out) == reference, f"{out} exists after a kill but differs from the full store"


def kill_mid_write(args: list[str], partial: Path) -> int:
    """Start `emp ARGS` and SIGKILL it as soon as its first durable part is in the partial folder: a
    kill that lands mid-write whatever the machine's speed. Its return code (0: it finished first)."""
    proc = subprocess.Popen([sys.executable, "-c", LAUNCH, *args], cwd=REPO, env=_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 300
    while proc.poll() is None and time.monotonic() < deadline:
        if partial.exists() and any(partial.rglob("part-*")):
            os.kill(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.005)
    proc.wait()
    return proc.returncode


def kill_and_rerun(tmp_path: Path, make_args, monkeypatch) -> list[str]:
    """The kill protocol for a store-writing command; `make_args(out)` gives its CLI arguments.

    Kills at seeded random moments land wherever the shared machine's speed puts them (start-up,
    mid-write, after the commit); one more kill waits for the first durable part, so that at least one
    kill provably lands mid-write, the case resume exists for."""
    ref_out = tmp_path / "ref.zarr"
    code, text, duration = run_sub(make_args(ref_out))
    assert code == 0, text
    assert validate_store(str(ref_out)).ok
    reference = files_of(ref_out)
    phases = []
    for seed in (*SEEDS, "first-part"):
        out = tmp_path / f"killed-{seed}.zarr"
        partial = out.parent / f".{out.name}.partial"
        if seed == "first-part":
            code = kill_mid_write(make_args(out), partial)
        else:
            delay = float(np.random.default_rng(seed).uniform(0.6, 1.0)) * duration
            code = kill_after(make_args(out), delay)
        phases.append("finished" if code == 0 else ("killed mid-write" if partial.exists() else "killed early"))
        assert code in (0, -signal.SIGKILL)
        assert_no_half_store(out, reference)
        # a kill after the commit leaves the complete store (checked above): the same command then refuses
        # to replace it, so the re-run asks for that
        run_in_process(make_args(out) + (["--overwrite"] if out.exists() else []), monkeypatch)
        assert validate_store(str(out)).ok
        assert files_of(out) == reference, f"seed {seed}: re-run after kill ({phases[-1]}) differs"
        assert not partial.exists()
    assert "killed mid-write" in phases, f"no kill landed mid-write: {phases}"
    assert phases[-1] == "killed mid-write", f"the kill at the first durable part did not land mid-write: {phases}"
    return phases


def test_kill_during_import_av2_then_rerun_is_byte_identical(tmp_path, monkeypatch, av2_sample_dir):
    make_copies(tmp_path / "src", 24)
    phases = kill_and_rerun(tmp_path, lambda out: ["import", "av2", str(tmp_path / "src"), "--out", str(out)],
                            monkeypatch)
    print("av2 kills:", phases)


@pytest.fixture
def fleet_files(tmp_path) -> tuple[Path, Path]:
    log = tmp_path / "log.parquet"
    mapping = write_parquet_ms_compass_kmh(fleet_log(3, n_logs=5, n_tracks=8, duration_s=10.0), log)
    return log, mapping


def test_kill_during_import_logs_then_rerun_is_byte_identical(tmp_path, monkeypatch, fleet_files):
    log, mapping = fleet_files
    phases = kill_and_rerun(
        tmp_path, lambda out: ["import", "logs", "--tracks", str(log), "--mapping", str(mapping), "--out", str(out)],
        monkeypatch)
    print("logs kills:", phases)


def test_kill_during_window_then_rerun_is_byte_identical(tmp_path, monkeypatch, fleet_files):
    log, mapping = fleet_files
    src = tmp_path / "fleet.zarr"
    run_in_process(["import", "logs", "--tracks", str(log), "--mapping", str(mapping), "--out", str(src)],
                   monkeypatch)
    phases = kill_and_rerun(
        tmp_path, lambda out: ["window", str(src), "--out", str(out), "--history", "2", "--future", "3"],
        monkeypatch)
    print("window kills:", phases)
    assert validate_store(str(src)).ok  # the source is untouched by the killed readers


def _metrics(run: Path) -> list[dict[str, str]]:
    from emp_model.run_log import read_csv

    return [{k: v for k, v in r.items() if k not in {"train_seconds", "scenarios_per_s"}}
            for r in read_csv(run / "metrics.csv")]


def _assert_metrics_close(a: list[dict[str, str]], b: list[dict[str, str]]) -> None:
    assert len(a) == len(b) and [r.keys() for r in a] == [r.keys() for r in b]
    for ra, rb in zip(a, b, strict=True):
        for k in ra:
            try:
                fa, fb = float(ra[k]), float(rb[k])
            except ValueError:
                assert ra[k] == rb[k], k
                continue
            assert fa == pytest.approx(fb, rel=TRAIN_RTOL, abs=1e-9), (k, ra, rb)


@pytest.mark.slow
def test_kill_during_train_then_resume_reaches_the_same_metrics(tmp_path):
    data = normalized_store(tmp_path / "train", 12)
    opts = tiny_options(epochs=2, batch_size=2)

    def args(out: Path) -> list[str]:
        sets = [a for k, v in opts.items() if k != "progress" for a in ("--set", f"{k}={v}")]
        return ["train", "--dataset", str(data), "--out", str(out), "--no-progress", *sets]

    ref = tmp_path / "ref"
    code, text, duration = run_sub(args(ref))
    assert code == 0, text
    want = _metrics(ref)
    assert len(want) == 2
    for seed in SEEDS[:1]:  # one seed: a Lightning start-up costs several seconds on a shared machine
        run = tmp_path / f"killed-{seed}"
        delay = float(np.random.default_rng(seed).uniform(0.6, 1.0)) * duration
        killed = kill_after(args(run), delay)
        last = run / "checkpoints" / "last.ckpt"
        if killed == 0:
            assert _metrics(run) == want
            continue
        # a kill after the first epoch: --resume continues from last.ckpt; before any checkpoint there is
        # nothing to resume, so the same command starts over
        again = ["train", "--out", str(run), "--resume", "--no-progress"] if last.exists() else args(run) + [
            "--overwrite"]
        res = CliRunner().invoke(app, again)
        assert res.exit_code == 0 and res.exception is None, res.output
        _assert_metrics_close(_metrics(run), want)


def test_two_cli_writers_on_one_path_one_wins_the_other_gets_the_lock_message(tmp_path, monkeypatch,
                                                                            av2_sample_dir):
    make_copies(tmp_path / "src", 16)
    out = tmp_path / "race.zarr"
    args = ["import", "av2", str(tmp_path / "src"), "--out", str(out)]
    procs = [subprocess.Popen([sys.executable, "-c", LAUNCH, *args], cwd=REPO, env=_env(),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(timeout=300), *p.communicate()) for p in procs]
    codes = sorted(r[0] for r in results)
    loser = [r for r in results if r[0] != 0]
    winners = [r for r in results if r[0] == 0]
    # usually one holds the lock while the other tries; if the first finished before the second started,
    # the second finds a finished store instead: both are clear one-line refusals, never a mixed store
    assert codes[0] == 0 and len(winners) == 1, results
    err = loser[0][2].strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert "another process is writing this store" in err or "already exists" in err, err
    assert validate_store(str(out)).ok
    ref = tmp_path / "ref.zarr"
    run_in_process(["import", "av2", str(tmp_path / "src"), "--out", str(ref)], monkeypatch)
    assert files_of(out) == files_of(ref)
