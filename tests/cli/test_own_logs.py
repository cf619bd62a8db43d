"""Own robot logs without the simulator: CSV with a pose-derived velocity through calibrate and
plot, and the train/serve parity of the runtime path (the same episode scored both ways, a
table fed at the dataset rate and a 1 kHz MCAP fed at its own)."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from export.calibration.calibrate import score_episode
from export.calibration.calibration_run import feed_rate_for, read_for_runtime
from export.runtime.detector import DetectorRuntime, decimate
from forcewatch.cli import build_app
from pipeline.build import build_dataset
from pipeline.ingest import read_episode, write_canonical
from pipeline.recipe import Recipe, load_recipe
from pipeline.window_dataset import WindowDataset
from sim_collect.mcap_writer import write_episode_mcap
from tests.bundle_factory import OracleScorer, make_module_bundle
from tests.synthetic.generator import make_episode
from tests.synthetic.writers import write_csv

SOURCE_HZ = 200.0  # the log's rate; the dataset's is 100 Hz
REPO = Path(__file__).resolve().parents[2]


def _recipe(folder: Path, file: str = "own.yaml", **patch: Any) -> Recipe:
    """A CSV recipe: force and pose columns, velocity differentiated from the pose (0.09 s)."""

    def ch(fields: list[str]) -> dict[str, Any]:
        return {"topic": "", "fields": fields, "stamp": {"column": "t_ns"}}

    data: dict[str, Any] = {
        "name": "own",
        "sources": ["logs/*.csv"],
        "format": "csv",
        "rate_hz": 100,
        "window": {"L": 20, "stride": 1},
        "split": {"seed": 0, "train": 1.0, "val": 0.0, "test": 0.0},
        "channels": {
            "force": ch([f"force.{a}" for a in "xyz"]),
            "position": ch([f"pos.{a}" for a in "xyz"]),
            "orientation": ch([f"quat.{a}" for a in "wxyz"]),
        },
        "velocity": {"source": "pose", "savgol_window_s": 0.09, "savgol_order": 2},
        **patch,
    }
    path = folder / file
    path.write_text(yaml.safe_dump(data))
    return load_recipe(path)


def _logs(folder: Path, seeds: range, duration_s: float = 6.0) -> list[Path]:
    """CSV logs at SOURCE_HZ of the synthetic generator (force, pose; the twist left out)."""
    out = []
    for seed in seeds:
        ep = make_episode(seed, duration_s, rate_hz=SOURCE_HZ)
        for name in [k for k in ep.columns if k.startswith(("lin_vel", "ang_vel"))]:
            del ep.columns[name]
        out.append(write_csv(folder / "logs" / f"ep{seed}.csv", ep))
    return out


@pytest.fixture(scope="module")
def own(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """12 normal CSV logs, their recipe, a dataset built from the first and an oracle bundle
    whose member names that dataset (as `forcewatch export` records it)."""
    root = tmp_path_factory.mktemp("own")
    files = _logs(root, range(12))
    recipe = _recipe(root)
    single = _recipe(root, "first.yaml", sources=[str(files[0])])
    build_dataset(single, root / "dataset")  # records the recipe's absolute path
    bundle = make_module_bundle(root / "bundle", OracleScorer())
    manifest = json.loads((bundle / "bundle.json").read_text())
    manifest["members"][0]["data"] = {"path": str(root / "dataset")}
    (bundle / "bundle.json").write_text(json.dumps(manifest))
    return {"root": root, "recipe": recipe.path, "bundle": bundle, "first": files[0]}


def test_runtime_path_scores_an_episode_exactly_as_the_dataset(own: dict[str, Path]) -> None:
    recipe = load_recipe(own["recipe"])
    runtime = DetectorRuntime(own["bundle"], require_calibration=False)
    # The dataset way: its windows (100 Hz grid, anti-aliased, 90 ms Savitzky-Golay), batched.
    split = WindowDataset.open(own["root"] / "dataset").split("train")
    velocity, force = split.windows()
    expected = runtime.score_windows(velocity, force)["score"]
    # The runtime way: the file fed sample by sample, at the rate calibrate/evaluate choose.
    rate = feed_rate_for(own["first"], recipe, None, runtime.bundle.rate_hz)
    assert rate == 100.0  # a table is fed at the bundle's rate, not its own 200 Hz
    scored = score_episode(runtime, read_for_runtime(own["first"], recipe, rate), "ep0")
    # Every window but the last (a period is scored once the next one has begun).
    assert scored.score.shape[0] == expected.shape[0] - 1
    np.testing.assert_allclose(scored.score, expected[:-1], rtol=1e-5, atol=1e-4)


def _mcap_recipe(root: Path, source: Path, method: str) -> Recipe:
    """datasets/sim.yaml on one file, every window in train, with the anti-alias `method`."""
    data: dict[str, Any] = yaml.safe_load((REPO / "datasets" / "sim.yaml").read_text())
    data.update(
        sources=[str(source)],
        split={"seed": 0, "train": 1.0, "val": 0.0, "test": 0.0},
        anti_alias={"method": method},
    )
    path = root / f"mcap-{method}.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_recipe(path)


@pytest.fixture(scope="module")
def fast_feed(own: dict[str, Path]) -> dict[str, Any]:
    """A 1 kHz MCAP episode and its runtime scores, fed sample by sample at 1 kHz."""
    root = own["root"] / "fast"
    episode = write_episode_mcap(root / "ep.mcap", make_episode(5, 3.0, rate_hz=1000.0))
    runtime = DetectorRuntime(own["bundle"], require_calibration=False)
    recipe = _mcap_recipe(root, episode, "mean")
    scored = score_episode(runtime, read_for_runtime(episode, recipe, 1000.0), "ep").score
    return {"root": root, "episode": episode, "runtime": runtime, "scored": scored}


def _mcap_dataset_scores(feed: dict[str, Any], method: str) -> Any:
    out = feed["root"] / f"ds-{method}"
    build_dataset(_mcap_recipe(feed["root"], feed["episode"], method), out)
    velocity, force = WindowDataset.open(out).split("train").windows()
    return feed["runtime"].score_windows(velocity, force)["score"]


def test_a_1khz_feed_scores_exactly_as_a_dataset_of_period_means(
    fast_feed: dict[str, Any],
) -> None:
    """anti_alias.method: mean decimates as the runtime does, so the deployed and the training
    inputs of a fast feed are the same."""
    expected = _mcap_dataset_scores(fast_feed, "mean")
    scored = fast_feed["scored"]
    # The same windows from the first full one on (the runtime scores a period once the next
    # one has begun, so it may lack the dataset's last).
    n = scored.shape[0]
    assert expected.shape[0] - 1 <= n <= expected.shape[0] and n > 200
    np.testing.assert_allclose(scored, expected[:n], rtol=1e-5, atol=1e-4)


def test_a_kaiser_dataset_is_not_what_a_1khz_runtime_sees(fast_feed: dict[str, Any]) -> None:
    """The default zero-phase FIR smooths with ~90 ms of samples the runtime cannot have yet."""
    expected = _mcap_dataset_scores(fast_feed, "kaiser")
    scored = fast_feed["scored"]
    n = scored.shape[0]
    assert expected.shape[0] - 1 <= n <= expected.shape[0]
    assert float(np.max(np.abs(scored - expected[:n]))) > 1e-2


def test_savgol_window_spans_the_same_time_on_a_faster_feed(own: dict[str, Path]) -> None:
    recipe = load_recipe(own["recipe"])
    assert recipe.savgol_window == 9 and recipe.with_rate(SOURCE_HZ).savgol_window == 19
    grid = read_episode(own["first"], recipe)
    fast = read_episode(own["first"], recipe, rate_hz=SOURCE_HZ)  # fed at the log's own rate
    names = ["lin_vel.x", "lin_vel.y", "lin_vel.z"]
    stamps, averaged = decimate(fast.t_ns, fast.stack(names), recipe.period_ns)
    index = np.searchsorted(grid.t_ns, stamps)
    ref = grid.stack(names)[index]
    inner = slice(10, -10)  # the Savitzky-Golay edges differ by construction
    spread = float(np.std(ref[inner]))
    # Same span in seconds: the 200 Hz feed averaged to 100 Hz stays within 5 % of the signal.
    assert float(np.max(np.abs(averaged[inner] - ref[inner]))) < 0.05 * spread


def _calibrate(bundle: Path, *args: str) -> Any:
    return CliRunner().invoke(build_app(), ["calibrate", str(bundle), "--jobs", "1", *args])


def test_cli_calibrate_normal_only_on_csv_by_absolute_glob(
    own: dict[str, Path], tmp_path: Path
) -> None:
    bundle = tmp_path / "b"
    bundle.mkdir()
    for f in own["bundle"].iterdir():
        (bundle / f.name).write_bytes(f.read_bytes())
    glob = str(own["root"] / "logs" / "ep*.csv")
    reports = tmp_path / "reports"
    res = _calibrate(bundle, "--normal", glob, "--reports", str(reports))  # recipe: the dataset's
    assert res.exit_code == 0, res.output
    cal = json.loads((bundle / "calibration.json").read_text())
    assert cal["method"]["n_normal_episodes"] == 12
    assert cal["method"]["recipe"] == str((own["root"] / "first.yaml").resolve())
    assert cal["figures"]["n_events"] == 0 and cal["figures"]["false_alarms_normal"] == 0
    assert "events: none given (--events), so no detection latency" in res.output
    # 12 x 6 s cannot bound false alarms at 1/h: said, with what to add.
    assert re.search(
        r"warning: 12 normal episodes \(1\.2 min of normal work\) bound false alarms to "
        r"4\d\.\d/h, not the 1/h target: add \d+ more normal episodes of about 6 s "
        r"\(59 min\), or raise --target-far\n",
        res.output,
    ), res.output
    first = own["first"]
    assert (
        f"warning: {first} is a source of toy's dataset {own['root'] / 'dataset'} (train): "
        "calibrate on recordings the model never saw"
    ) in res.output
    assert cal["method"]["training_overlap"] == [str(first)]
    assert (reports / "ep0_force.png").is_file()
    # plot through the calibrated bundle: force band, score, A and threshold.
    png = tmp_path / "ep1.png"
    res = CliRunner().invoke(
        build_app(),
        ["plot", str(own["root"] / "logs" / "ep1.csv"), "--bundle", str(bundle), "--out", str(png)],
    )
    assert res.exit_code == 0, res.output
    assert png.read_bytes().startswith(b"\x89PNG") and png.stat().st_size > 20_000


def test_cli_calibrate_refuses_too_few_normal_episodes(own: dict[str, Path]) -> None:
    res = _calibrate(own["bundle"], "--normal", str(own["first"]), "--recipe", str(own["recipe"]))
    assert res.exit_code == 1
    assert re.fullmatch(
        r"error: 1 normal episode \(0\.1 min of normal work\) bound false alarms to 30\d/h, "
        r"not the 1/h target: add \d+ more normal episodes of about 6 s \(60 min\), or raise "
        r"--target-far; fewer than 10 normal episodes give no usable guarantee "
        r"\(--allow-few-normal calibrates on them anyway\)",
        res.output.strip().splitlines()[-1],
    ), res.output
    assert not (own["bundle"] / "calibration.json").exists()


def test_cli_calibrate_bad_options_fail_in_one_line(own: dict[str, Path], tmp_path: Path) -> None:
    res = _calibrate(own["bundle"], "--normal", str(own["first"]), "--contact-loss-drop")
    assert res.exit_code == 1
    assert res.output.strip() == "error: --contact-loss-drop needs --contact-loss"
    # A canonical episode is at its stored rate: another --rate-hz is an error, not ignored.
    canonical = write_canonical(
        tmp_path / "ep0.parquet", read_episode(own["first"], load_recipe(own["recipe"]))
    )
    res = _calibrate(own["bundle"], "--normal", str(canonical), "--rate-hz", "1000")
    assert res.exit_code == 1
    assert res.output.strip().splitlines()[-1] == (
        f"error: {canonical}: canonical episode is at 100 Hz, asked for 1000 Hz"
    )
