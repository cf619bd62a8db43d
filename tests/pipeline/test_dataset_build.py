"""Dataset build: splits by episode, provenance, cache reuse, atomicity, CLI, real KUKA CSV."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from forcewatch.cli import build_app
from pipeline.build import build_dataset, split_counts
from pipeline.errors import ReaderError
from pipeline.recipe import load_recipe
from pipeline.window_dataset import WindowDataset
from tests.synthetic.generator import Anomaly, make_episode
from tests.synthetic.writers import write_mcap_ros2

ROOT = Path(__file__).resolve().parents[2]
REALDATA = ROOT.parent / "shared" / "realdata"
N_EPISODES = 5


def make_sources(folder: Path, n: int = N_EPISODES, seconds: float = 2.0) -> Path:
    """n synthetic MCAP episodes under folder/ep and a copy of sim.yaml reading them."""
    (folder / "ep").mkdir(parents=True)
    for seed in range(n):
        anomalies = [Anomaly("spike", 0.8, 0.05)] if seed % 2 else []
        write_mcap_ros2(
            folder / "ep" / f"ep{seed:02d}.mcap", make_episode(seed, seconds, anomalies=anomalies)
        )
    data = yaml.safe_load((ROOT / "datasets" / "sim.yaml").read_text())
    data["sources"] = ["ep/*.mcap"]
    recipe = folder / "sim.yaml"
    recipe.write_text(yaml.safe_dump(data))
    return recipe


@pytest.fixture(scope="module")
def sources(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_sources(tmp_path_factory.mktemp("sources"))


def test_split_counts_keep_every_split_when_possible() -> None:
    fr = {"train": 0.8, "val": 0.1, "test": 0.1}
    assert split_counts(5, fr) == {"train": 3, "val": 1, "test": 1}
    assert split_counts(10, fr) == {"train": 8, "val": 1, "test": 1}
    assert split_counts(1, fr) == {"train": 1, "val": 0, "test": 0}
    assert split_counts(6, {"train": 0.6, "val": 0.2, "test": 0.2}) == {
        "train": 4,
        "val": 1,
        "test": 1,
    }


def test_build_writes_a_window_dataset_with_provenance(sources: Path, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    seen: list[tuple[int, int, str, bool]] = []
    summary = build_dataset(sources, out, jobs=2, progress=lambda *a: seen.append(a))
    assert summary.sources == N_EPISODES and summary.reused == 0
    assert sorted(s[0] for s in seen) == list(range(1, N_EPISODES + 1))
    ds = WindowDataset.open(out)
    assert (ds.L, ds.stride, ds.rate_hz) == (20, 1, 100.0)
    info = ds.info
    names = {s: info["splits"][s]["episodes"] for s in ("train", "val", "test")}
    assert [len(v) for v in names.values()] == [3, 1, 1]
    assert sorted(n for v in names.values() for n in v) == [f"ep{i:02d}" for i in range(N_EPISODES)]
    train = ds.split("train")
    assert len(train) == 3 * (200 - 20 + 1)  # 2 s at 100 Hz per episode, L = 20, stride 1
    np.testing.assert_allclose(
        ds.normalization.input_mean, np.asarray(train.inputs, np.float64).mean(axis=0), rtol=1e-5
    )
    # sim.yaml's command: the logged target force (10 N in these episodes) in commands.npy.
    assert ds.command_names == ("target_force.z",) and train.commands is not None
    assert train.commands.shape == (train.inputs.shape[0], 1)
    np.testing.assert_allclose(np.asarray(train.commands), 10.0, atol=1e-4)
    abnormal = sum(info["splits"][s]["label_counts"]["abnormal"] for s in names)
    assert abnormal == 2 * 5  # two episodes with a 50 ms spike: 5 windows end inside each
    prov = info["provenance"]
    recipe = load_recipe(sources)
    assert prov["recipe_hash"] == recipe.hash and prov["ingest_hash"] == recipe.ingest_hash
    assert prov["versions"]["numpy"] == np.__version__
    for entry in prov["sources"]:
        path = (
            sources.parent / entry["path"]
            if not Path(entry["path"]).is_absolute()
            else Path(entry["path"])
        )
        assert entry["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
        # wrench, twist, pose, controller state (linear) and controller mode (held)
        assert entry["quality"]["totals"]["samples_read"] == 5 * 2000
    assert prov["quality"]["samples_read"] == N_EPISODES * 5 * 2000
    assert prov["quality"]["duplicates_dropped"] == 0 and prov["quality"]["events"] == 2
    assert prov["split"]["assignment"] == names


def test_rerun_reuses_the_cache_and_a_changed_source_is_redone(tmp_path: Path) -> None:
    recipe = make_sources(tmp_path, n=3)
    out = tmp_path / "build" / "ds"
    first = build_dataset(recipe, out, jobs=1)
    before = (out / "train" / "inputs.npy").read_bytes()
    again = build_dataset(recipe, out, jobs=1)
    assert (first.reused, again.reused) == (0, 3)
    assert (out / "train" / "inputs.npy").read_bytes() == before
    cache = tmp_path / "build" / ".cache" / "canonical"
    assert [e.stat().st_mode & 0o777 for e in cache.iterdir()] == [0o755] * 3
    write_mcap_ros2(tmp_path / "ep" / "ep01.mcap", make_episode(99, 2.0))
    changed = build_dataset(recipe, out, jobs=1)
    assert changed.reused == 2
    data = yaml.safe_load(recipe.read_text())
    data["split"]["seed"] = 5  # split settings do not invalidate ingested episodes
    recipe.write_text(yaml.safe_dump(data))
    assert build_dataset(recipe, out, jobs=1).reused == 3


def test_a_failed_build_keeps_the_previous_dataset_and_leaves_no_temp(tmp_path: Path) -> None:
    recipe = make_sources(tmp_path, n=2)
    out = tmp_path / "build" / "ds"
    build_dataset(recipe, out, jobs=1)
    info_before = (out / "info.json").read_text()
    (tmp_path / "ep" / "ep01.mcap").write_bytes(b"")
    with pytest.raises(ReaderError, match=r"empty file \(0 bytes\)"):
        build_dataset(recipe, out, jobs=2)
    assert (out / "info.json").read_text() == info_before
    fresh = tmp_path / "build" / "other"
    with pytest.raises(ReaderError, match=r"empty file \(0 bytes\): .*ep01\.mcap"):
        build_dataset(recipe, fresh, jobs=1)
    assert not fresh.exists()
    leftovers = [p.name for p in (tmp_path / "build").iterdir() if p.name not in (".cache", "ds")]
    assert leftovers == []
    cache = tmp_path / "build" / ".cache" / "canonical"
    assert all((entry / "result.json").is_file() for entry in cache.iterdir())


def test_a_killed_build_leaves_no_complete_looking_dataset(tmp_path: Path) -> None:
    recipe = make_sources(tmp_path, n=6, seconds=1.0)
    out = tmp_path / "build" / "ds"
    cache = tmp_path / "build" / ".cache" / "canonical"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "forcewatch",
            "dataset",
            str(recipe),
            "--out",
            str(out),
            "--jobs",
            "1",
        ],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not (
            cache.is_dir()
            and any(
                (e / "result.json").is_file() and not e.name.startswith(".")
                for e in cache.iterdir()
            )
        ):
            time.sleep(0.01)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "info.json").exists()
    # A temp entry may hold result.json when the kill falls between writing it and the
    # rename; only its name would make it look complete, and it never gets one.
    entries = [e for e in cache.iterdir() if not e.name.startswith(".")]
    done = [e for e in entries if (e / "result.json").is_file()]
    assert 1 <= len(done) < 6
    assert done == entries  # no complete-looking entry without its result
    summary = build_dataset(recipe, out, jobs=1)
    assert summary.reused >= len(done) and (out / "info.json").is_file()
    assert [e.name for e in cache.iterdir() if e.name.startswith(".")] == []  # stale temp gone


def test_cli_builds_and_reports_errors(sources: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    app = build_app()
    out = tmp_path / "cli-ds"
    result = runner.invoke(app, ["dataset", str(sources), "--out", str(out), "--jobs", "1"])
    assert result.exit_code == 0, result.output
    assert "train: 3 episodes, 543 windows" in result.output
    assert "short segments dropped 0, events outside segments 0" in result.output
    assert f"wrote {out / 'info.json'}" in result.output
    assert json.loads((out / "info.json").read_text())["format_version"] == 1
    missing = tmp_path / "none.yaml"
    result = runner.invoke(app, ["dataset", str(missing), "--out", str(out)])
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1] == f"error: {missing}: recipe file not found"


@pytest.mark.realdata
@pytest.mark.skipif(not REALDATA.is_dir(), reason=f"{REALDATA} is absent")
def test_kuka_csv_builds_a_dataset(tmp_path: Path) -> None:
    summary = build_dataset(ROOT / "datasets" / "kuka_iiwa.yaml", tmp_path / "kuka", jobs=1)
    assert summary.episodes == {"train": 4, "val": 1, "test": 1}  # 30 s cut into 5 s chunks
    assert summary.quality["duplicates_dropped"] == 23 + 36  # wrench and pose stamps
    assert summary.quality["gaps_split"] == 0
    ds = WindowDataset.open(tmp_path / "kuka")
    v, f = ds.split("train").windows()
    assert v.shape[1:] == (20, 6) and f.shape[1:] == (20, 3)
    assert np.isfinite(v).all() and np.isfinite(f).all()
    speed = np.linalg.norm(np.asarray(v[:, -1, :3]), axis=1)
    assert 0.05 < speed.max() < 2.0  # the arm moves (m/s), no differentiation blow-up
    assert abs(float(np.asarray(f[:, :, 2]).mean())) < 20.0  # N
    (src,) = ds.info["provenance"]["sources"]
    assert src["path"].endswith("kuka_iiwa_tag_multimodal.csv") and len(src["sha256"]) == 64
