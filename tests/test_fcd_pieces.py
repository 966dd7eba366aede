"""`emp simulate` converts SUMO's output in bounded pieces: the tracks equal the whole-frame conversion.

A real SUMO run (a generated grid, three logs, the default perception noise) is converted with pieces
far smaller than the run, and compared with the reference: the whole FCD in one frame through
`fcd_to_tracks` and `add_noise`, the path `emp simulate` took before it streamed. SUMO is re-run from
the simulation's own run.sumocfg to get the FCD back (simulate deletes it); a seed makes SUMO
reproducible, which the first test checks too.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import polars as pl
import pytest

import emp_sim.fcd_pieces as fcd_pieces
from emp_sim.fcd_pieces import Recording, convert_fcd, read_fcd
from emp_sim.noise import NoiseConfig, NoiseStream, add_noise, count_tracks
from emp_sim.pose import PoseCarry, body_pose
from emp_sim.sumo import _type_table, fcd_to_tracks, simulate

SEED, MINUTES, WARMUP_S, LOG_MINUTES, HZ = 5, 0.6, 20.0, 0.25, 10.0


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A simulation converted in pieces of 3,000 FCD rows (the run has ~45,000), and its FCD again."""
    pytest.importorskip("sumo", reason="Eclipse SUMO (the extra 'sim') is not installed")
    from emp_sim.env import find_sumo

    out = tmp_path_factory.mktemp("pieces") / "grid"
    result = simulate(out, "grid", MINUTES, SEED, warmup_s=WARMUP_S, log_minutes=LOG_MINUTES,
                      noise=NoiseConfig(), fcd_piece_rows=3_000)
    work = out / "sumo"
    assert not (work / "fcd.parquet").exists()  # simulate removes its FCD
    install = find_sumo()
    subprocess.run([str(install.binary("sumo")), "-c", "run.sumocfg", "--log", "rerun.log"], cwd=work, check=True,
                   env={**os.environ, "SUMO_HOME": str(install.home)}, capture_output=True)
    return result, work / "fcd.parquet"


def _reference(fcd: pl.DataFrame, base: str, noise: NoiseConfig | None) -> pl.DataFrame:
    tracks, _ = fcd_to_tracks(fcd, base, WARMUP_S, MINUTES * 60, LOG_MINUTES * 60, HZ)
    return tracks if noise is None else add_noise(tracks, noise, SEED, HZ)[0]


def test_small_pieces_give_the_tracks_of_the_whole_frame_conversion(run):
    result, fcd_path = run
    fcd = read_fcd(fcd_path)
    written = pl.read_parquet(result.tracks)
    reference = _reference(fcd, "grid-s5", NoiseConfig())
    assert written.get_column("log").n_unique() == 3  # the noise stream crosses two log boundaries
    assert written.schema == reference.schema
    assert written.equals(reference)
    meta = json.loads(result.meta.read_text())
    counts = meta["fcd_rows"]
    # SUMO re-run from the config wrote the same FCD, and every row of it is accounted for
    assert counts["fcd_rows"] == fcd.height
    assert counts["fcd_rows"] == counts["before_recording"] + counts["after_recording"] + counts["kept_rows"]
    assert counts["before_recording"] > 0  # the warm-up is left out, and counted
    assert counts["kept_rows"] == meta["noise"]["rows_in"]
    assert meta["rows"] == written.height == meta["noise"]["rows_out"]


@pytest.mark.parametrize("piece_rows", [1, 997, 10**9])
def test_the_piece_size_does_not_change_the_tracks(run, tmp_path, piece_rows):
    """One object per piece, pieces cutting anywhere, one piece: the same tracks, noise off and on."""
    _, fcd_path = run
    fcd = read_fcd(fcd_path)
    rec = Recording("grid-s5", WARMUP_S, MINUTES * 60, LOG_MINUTES * 60, HZ)
    for noise in (None, NoiseConfig()):
        out = tmp_path / f"tracks-{noise is None}.parquet"
        conv = convert_fcd(fcd_path, out, tmp_path / "scratch", _type_table(), rec, noise, SEED, piece_rows)
        assert pl.read_parquet(out).equals(_reference(fcd, "grid-s5", noise))
        expected = {1: fcd.get_column("id").n_unique(), 10**9: 1}
        assert conv.object_pieces == expected.get(piece_rows, conv.object_pieces)
        assert conv.object_pieces > 1 or piece_rows > fcd.height
        # a piece holds whole objects: it exceeds piece_rows by less than one object's rows
        longest_life = fcd.group_by("id").len().get_column("len").max()
        assert conv.largest_piece_rows < piece_rows + longest_life
        assert not (tmp_path / "scratch").exists()  # the spool is removed


def test_a_log_written_in_time_blocks_equals_the_whole(run, tmp_path, monkeypatch):
    """One log of the whole recording, in pieces, written in 1.5 s blocks: the rows of one sort."""
    _, fcd_path = run
    monkeypatch.setattr(fcd_pieces, "TIME_BLOCK_S", 1.5)
    rec = Recording("grid-s5", WARMUP_S, MINUTES * 60, MINUTES * 60, HZ)
    out = tmp_path / "tracks.parquet"
    conv = convert_fcd(fcd_path, out, tmp_path / "scratch", _type_table(), rec, NoiseConfig(), SEED, 2_000)
    reference, _ = fcd_to_tracks(read_fcd(fcd_path), "grid-s5", WARMUP_S, MINUTES * 60, MINUTES * 60, HZ)
    reference, _ = add_noise(reference, NoiseConfig(), SEED, HZ)
    written = pl.read_parquet(out)
    assert written.equals(reference)
    assert conv.object_pieces > 5 and len(conv.logs) == 1
    assert conv.logs[0]["rows"] == written.height
    assert conv.logs[0]["objects"] == written.get_column("object_id").n_unique()
    assert (conv.logs[0]["start_ms"], conv.logs[0]["end_ms"]) == (written["t_ms"].min(), written["t_ms"].max())


def test_body_pose_in_pieces_gives_the_bits_of_one_call(run):
    _, fcd_path = run
    fcd = read_fcd(fcd_path).join(_type_table(), on="type").sort("id", "time")
    rigid = pl.col("class") != "pedestrian"
    whole = body_pose(fcd, rigid)
    ids = fcd.get_column("id").unique().sort().to_list()
    carry = PoseCarry()
    parts = [body_pose(fcd.filter(pl.col("id").is_in(ids[lo:lo + 7])), rigid, carry) for lo in range(0, len(ids), 7)]
    assert pl.concat(parts).equals(whole)
    assert carry.objects == len(ids)


def test_noise_stream_per_log_gives_the_rows_of_one_call(run):
    result, _ = run
    clean = _reference(read_fcd(run[1]), "grid-s5", None)
    whole, summary = add_noise(clean, NoiseConfig(), SEED, HZ)
    stream = NoiseStream(NoiseConfig(), SEED, HZ, count_tracks(clean), clean.height)
    parts = [stream.apply(part)[0] for part in clean.partition_by("log", maintain_order=True)]
    assert pl.concat(parts).equals(whole)
    # a stream built for other totals draws other numbers: the positions depend on the totals
    other = NoiseStream(NoiseConfig(), SEED, HZ, count_tracks(clean), clean.height + 1)
    first = clean.partition_by("log", maintain_order=True)[0]
    assert not other.apply(first)[0].equals(parts[0])
    assert summary.rows_in == clean.height


def test_xml_fcd_read_in_small_batches_equals_the_whole(tmp_path, monkeypatch):
    """The XML reader frees each parsed step; batches of a few rows give the whole file's rows."""
    xml = tmp_path / "fcd.xml"
    steps = []
    for t in range(6):
        vehicles = "".join(f'<vehicle id="v{i}" x="{t + i}.5" y="{2 * i}" angle="90" type="car" speed="{t}"/>'
                           for i in range(t % 3 + 1))
        steps.append(f'<timestep time="{t / 10:.2f}">{vehicles}<person id="p1" x="1" y="2" angle="0" '
                     f'speed="1.2" type="pedestrian"/></timestep>')
    xml.write_text(f"<fcd-export>{''.join(steps)}</fcd-export>")
    whole = read_fcd(xml)
    monkeypatch.setattr(fcd_pieces, "BATCH_ROWS", 4)
    batches = list(fcd_pieces.fcd_batches(xml))
    assert len(batches) > 2
    assert pl.concat(batches).equals(whole)
    assert whole.height == sum(t % 3 + 2 for t in range(6))
    assert np.allclose(whole.filter(pl.col("id") == "v0").get_column("x").to_numpy(), np.arange(6) + 0.5)


def test_no_road_user_in_the_recording_is_one_clear_error(run, tmp_path):
    _, fcd_path = run
    late = Recording("grid-s5", 10_000.0, 60.0, 60.0, HZ)  # the recording starts after SUMO's end
    with pytest.raises(Exception, match="no road user was on the network during the recording"):
        convert_fcd(fcd_path, tmp_path / "t.parquet", tmp_path / "scratch", _type_table(), late, None, SEED)
    assert not (tmp_path / "scratch").exists()


def test_fcd_piece_rows_must_be_positive(tmp_path):
    from emp_data.errors import ConfigError

    with pytest.raises(ConfigError, match="--fcd-piece-rows must be at least 1"):
        simulate(tmp_path / "x", "grid", 0.1, 0, fcd_piece_rows=0)


def test_a_truncated_parquet_fcd_names_the_file(tmp_path):
    bad = tmp_path / "fcd.parquet"
    bad.write_bytes(b"PAR1 not really")
    with pytest.raises(Exception, match="fcd.parquet: not a readable Parquet FCD"):
        list(fcd_pieces.fcd_batches(Path(bad)))
