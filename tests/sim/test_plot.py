"""`forcewatch plot`: a real episode becomes a PNG; a bad file is a one-line error."""

from __future__ import annotations

from pathlib import Path

from typer.testing import CliRunner

from forcewatch.cli import build_app
from sim_collect.mcap_writer import write_episode_mcap
from sim_collect.plotting import read_series
from sim_collect.runner import run_episode


def test_plot_episode_and_bad_file(tmp_path: Path) -> None:
    episode = run_episode("flat", 3, 1.0)
    mcap = write_episode_mcap(tmp_path / "ep.mcap", episode)
    series = read_series(mcap)
    assert series.force.shape == (len(episode), 3)
    assert series.t_state.shape[0] > 0 and series.metadata["scenario"] == "flat"
    runner = CliRunner()
    result = runner.invoke(build_app(), ["plot", str(mcap), "--out", str(tmp_path / "ep.png")])
    assert result.exit_code == 0, result.output
    png = (tmp_path / "ep.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 10_000
    (tmp_path / "empty.mcap").write_bytes(b"")
    bad = runner.invoke(build_app(), ["plot", str(tmp_path / "empty.mcap"), "--out", "x.png"])
    assert bad.exit_code == 1
    assert bad.output.strip().splitlines() == [
        f"error: empty file (0 bytes): {tmp_path}/empty.mcap"
    ]
