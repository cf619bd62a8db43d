"""The optional conditioning input `command` (the commanded target force), end to end.

Recipe key -> commands.npy and its statistics -> a model trained on velocity + command -> an ONNX
graph with a `command` input (parity with PyTorch) -> the runtime fed the command (a fault
without it). Velocity-only datasets, models and bundles keep working, and `data.use_command:
false` trains a velocity-only model from a dataset that has a command.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
import yaml

from export.builder.build import export_bundle
from export.builder.onnx_export import check_gru_nodes
from export.builder.scorer import load_scorer
from export.builder.torchscript_export import load_torchscript
from export.calibration.calibrate import score_episode
from export.calibration.calibration_run import episode_windows
from export.errors import BundleError, CalibrationError
from export.runtime.bundle import ONNX_FILE, SCORE_ONNX_FILE, TORCHSCRIPT_FILE, load_bundle
from export.runtime.detector import DetectorRuntime, decimate
from pipeline.episode import EpisodeLog
from pipeline.errors import DatasetError, RecipeError
from pipeline.recipe import load_recipe
from pipeline.schema import FORCE_NAMES, VELOCITY_NAMES
from pipeline.window_dataset import WindowDataset, write_window_dataset
from tests.bundle_factory import card_for, make_mixture
from training.artifacts import load_member, save_member
from training.config import ModelConfig, config_from_dict
from training.errors import ArtifactError, TrainingError
from training.mixture import entry_for, load_mixture, write_mixture
from training.model import ForceMDN
from training.scorer import MemberScorer, MixtureScorer
from training.synthetic import synthetic_episode
from training.train_run import add_member, train_new_mixture

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
CMD = "target_force.z"
L = 20
RATE = 100.0
MS = 1_000_000
TINY: dict[str, dict[str, Any]] = {
    "model": {"hidden_size": 8, "num_components": 2},
    "data": {"batch_size": 128},
    "optim": {"lr": 0.01},
    "trainer": {"max_epochs": 2, "progress_bar": "none", "torch_threads": 1, "patience": 2},
}


def _commanded_episode(n: int, seed: int) -> EpisodeLog:
    """A synthetic episode whose force.z follows a 5-15 N target sine the velocity cannot see."""
    ep = synthetic_episode(n, seed, RATE)
    t = np.arange(n) / RATE
    target = 10.0 - 5.0 * np.sin(2 * np.pi * t / 4.0 + seed)
    ep.columns[CMD] = target
    ep.columns["force.z"] = ep.columns["force.z"] + (target - 10.0)
    return ep


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Train (2 episodes) and val (1) with the command channel target_force.z."""
    root = tmp_path_factory.mktemp("cmd_ds")
    train = [_commanded_episode(1500, s) for s in range(2)]
    val = [_commanded_episode(800, 10)]
    return write_window_dataset(
        root / "ds", {"train": train, "val": val}, L=L, rate_hz=RATE, command_names=[CMD]
    )


@pytest.fixture(scope="module")
def command_mixture(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cmd_models") / "mix"
    assert train_new_mixture(config_from_dict(TINY), dataset, out) is not None
    return out / "mixture.json"


@pytest.fixture(scope="module")
def command_bundle(command_mixture: Path, dataset: Path, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("cmd_bundle") / "bundle"
    export_bundle(command_mixture, out, data_dir=dataset)
    return out


# ---- recipe ---------------------------------------------------------------------------------


def _recipe(tmp_path: Path, **extra: Any) -> Path:
    data = yaml.safe_load((ROOT / "datasets" / "sim.yaml").read_text())
    data.pop("command", None)
    data.update(extra)
    path = tmp_path / f"r{len(list(tmp_path.iterdir()))}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_recipe_command_key(tmp_path: Path) -> None:
    assert load_recipe(ROOT / "datasets" / "sim.yaml").command == (CMD,)
    assert load_recipe(ROOT / "datasets" / "sim_stuck.yaml").command == (CMD,)
    plain = load_recipe(_recipe(tmp_path))
    with_cmd = load_recipe(_recipe(tmp_path, command=[CMD]))
    assert plain.command == () and "command" not in plain.to_json()
    assert with_cmd.command == (CMD,) and with_cmd.to_json()["command"] == [CMD]
    # The dataset changes, the canonical episodes (the ingest cache) do not.
    assert with_cmd.hash != plain.hash and with_cmd.ingest_hash == plain.ingest_hash
    bad = _recipe(tmp_path, command=["stiffness"])
    with pytest.raises(RecipeError) as err:
        load_recipe(bad)
    assert str(err.value).startswith(f"{bad.resolve()}: command: 'stiffness' is not mapped")
    assert "\n" not in str(err.value)
    with pytest.raises(RecipeError, match="command: must be a list"):
        load_recipe(_recipe(tmp_path, command=CMD))


# ---- dataset --------------------------------------------------------------------------------


def test_dataset_writes_and_reads_commands(dataset: Path, tmp_path: Path) -> None:
    ds = WindowDataset.open(dataset)
    info = json.loads((dataset / "info.json").read_text())
    assert info["commands"] == [{"name": CMD, "unit": "N", "frame": "tool"}]
    assert ds.command_names == (CMD,)
    train = ds.split("train")
    raw = np.load(dataset / "train" / "commands.npy")
    assert raw.dtype == np.float32 and raw.shape == (3000, 1)
    assert train.commands is not None and train.command_names == (CMD,)
    expected = np.concatenate([_commanded_episode(1500, s).columns[CMD] for s in range(2)])
    np.testing.assert_allclose(train.commands[:, 0], expected, rtol=1e-6)
    norm = ds.normalization
    np.testing.assert_allclose(norm.command_mean, [expected.mean()], rtol=1e-5)
    np.testing.assert_allclose(norm.command_std, [expected.std()], rtol=1e-5)
    assert info["normalization"]["command_mean"] == pytest.approx(list(norm.command_mean))
    cw = train.command_windows()
    assert cw is not None and cw.shape == (len(train), L, 1)
    idx = np.array([0, 5, len(train) - 1])
    cb = train.command_batch(idx)
    assert cb is not None
    np.testing.assert_array_equal(cb, cw[idx])

    # A constant command gets std 1 (the MIN_STD rule); a missing channel is an error.
    flat = _commanded_episode(100, 1)
    flat.columns[CMD] = np.full(100, 10.0)
    out = write_window_dataset(tmp_path / "flat", {"train": [flat]}, command_names=[CMD])
    assert WindowDataset.open(out).normalization.command_std.tolist() == [1.0]
    bare = synthetic_episode(100, 2)
    with pytest.raises(DatasetError, match=r"has no command channel 'target_force\.z'"):
        write_window_dataset(tmp_path / "bare", {"train": [bare]}, command_names=[CMD])


def test_velocity_only_dataset_reads_as_no_command(tmp_path: Path) -> None:
    out = write_window_dataset(tmp_path / "ds", {"train": [synthetic_episode(100, 3)]})
    info = json.loads((out / "info.json").read_text())
    assert "commands" not in info and "command_mean" not in info["normalization"]
    assert not (out / "train" / "commands.npy").exists()
    ds = WindowDataset.open(out)
    split = ds.split("train")
    assert ds.command_names == () and ds.normalization.command_mean.size == 0
    assert split.commands is None and split.command_windows() is None


# ---- training and export ------------------------------------------------------------------


def test_trained_member_records_its_command(command_mixture: Path) -> None:
    mixture = load_mixture(command_mixture)
    (card,) = mixture.cards
    assert [c["name"] for c in card["commands"]] == [CMD]
    assert card["architecture"]["input_dim"] == 7
    assert len(card["normalization"]["command_mean"]) == 1
    assert card["training"]["data"]["use_command"] is True
    scorer = mixture.scorer()
    assert scorer.command_names == (CMD,)
    v = torch.zeros(2, L, 6)
    f = torch.zeros(2, L, 3)
    with pytest.raises(TrainingError, match="conditioned on"):
        scorer(v, f)


def test_command_bundle_has_a_command_input_with_parity(
    command_bundle: Path, command_mixture: Path, dataset: Path
) -> None:
    info = load_bundle(command_bundle)
    assert info.command_names == (CMD,)
    assert info.raw["inputs"]["command"]["channels"] == [
        {"name": CMD, "unit": "N", "frame": "tool"}
    ]
    assert info.raw["inputs"]["command"]["shape"] == ["B", L, 1]
    for name in (ONNX_FILE, SCORE_ONNX_FILE):
        model = onnx.load(str(command_bundle / name))
        assert [i.name for i in model.graph.input] == ["velocity", "force", "command"]
        assert check_gru_nodes(model, name) == 1
    meta = {p.key: p.value for p in onnx.load(str(command_bundle / ONNX_FILE)).metadata_props}
    assert CMD in meta["forcewatch.command_channels"]
    assert info.raw["export"]["exporter"] == "dynamo"
    assert set(info.raw["parity"]["files"][ONNX_FILE]["batches"]) == {"1", "2", "8"}

    scorer, spec, _ = load_scorer(command_mixture)
    assert spec.command_names == (CMD,)
    split = WindowDataset.open(dataset).split("val")
    idx = np.arange(8, dtype=np.int64) * 50
    vel, force = split.batch(idx)
    cmd = split.command_batch(idx)
    assert cmd is not None
    full = ort.InferenceSession(str(command_bundle / ONNX_FILE), providers=["CPUExecutionProvider"])
    score_only = ort.InferenceSession(
        str(command_bundle / SCORE_ONNX_FILE), providers=["CPUExecutionProvider"]
    )
    script = load_torchscript(command_bundle / TORCHSCRIPT_FILE)
    for b in (1, 2, 8):
        feed = {"velocity": vel[:b], "force": force[:b], "command": cmd[:b]}
        args = [torch.from_numpy(a[:b]) for a in (vel, force, cmd)]
        with torch.no_grad():
            ref = scorer(*args)
            ts = script(*args)
        score, _, mean, _ = full.run(None, feed)
        (score2,) = score_only.run(["score"], feed)
        assert score.shape == (b,)
        np.testing.assert_allclose(score, ref[0].numpy(), atol=1e-4, rtol=0)
        np.testing.assert_allclose(score2, ref[0].numpy(), atol=1e-4, rtol=0)
        np.testing.assert_allclose(ts[0].numpy(), ref[0].numpy(), atol=1e-4, rtol=0)
        np.testing.assert_allclose(mean, ref[2].numpy(), atol=1e-4, rtol=1e-4)
    # The command is wired into the graph: another command gives other scores.
    moved = {"velocity": vel, "force": force, "command": cmd + 3.0}
    assert not np.allclose(
        full.run(["score"], moved)[0], full.run(["score"], {**moved, "command": cmd})[0]
    )


def test_use_command_false_trains_a_velocity_only_model(
    dataset: Path, command_mixture: Path, tmp_path: Path
) -> None:
    config = config_from_dict({**TINY, "data": {**TINY["data"], "use_command": False}})
    out = tmp_path / "vel"
    assert train_new_mixture(config, dataset, out) is not None
    _, card = load_member(out / "member-000")
    assert card["commands"] == [] and card["architecture"]["input_dim"] == 6
    assert "command_mean" not in card["normalization"]
    # The force follows the command, so the conditioned model explains it far better.
    (cmd_card,) = load_mixture(command_mixture).cards
    nll_cmd = cmd_card["metrics"]["validation"]["nll_window"]
    assert nll_cmd < card["metrics"]["validation"]["nll_window"] - 10.0
    bundle = tmp_path / "bundle"
    manifest = export_bundle(out / "mixture.json", bundle, data_dir=dataset)
    assert "command" not in manifest["inputs"]
    assert load_bundle(bundle).command_names == ()
    model = onnx.load(str(bundle / ONNX_FILE))
    assert [i.name for i in model.graph.input] == ["velocity", "force"]
    # A velocity-only bundle runs without a command (and ignores one it is given).
    rt = DetectorRuntime(bundle, require_calibration=False)
    rng = np.random.default_rng(0)
    scores = []
    for i in range(400):
        det = rt.update(i * MS, rng.normal(0, 0.05, 6), np.array([0.0, 0.0, 10.0]))
        scores.append(det.score)
    assert rt.faults == 0 and rt.ticks > 0 and math.isfinite(scores[-1])
    det = rt.update(400 * MS, np.zeros(6), np.array([0.0, 0.0, 10.0]), command=np.array([9.0]))
    assert rt.faults == 0 and not det.abnormal


def test_add_to_a_mixture_with_another_command_is_refused(
    command_mixture: Path, dataset: Path, tmp_path: Path
) -> None:
    mix_dir = tmp_path / "mix"
    shutil.copytree(command_mixture.parent, mix_dir)
    before = (mix_dir / "mixture.json").read_bytes()
    config = config_from_dict({**TINY, "data": {**TINY["data"], "use_command": False}})
    with pytest.raises(ArtifactError, match=r"conditioned on command \[\], the mixture's"):
        add_member(mix_dir / "mixture.json", config, dataset)
    assert (mix_dir / "mixture.json").read_bytes() == before
    assert not (mix_dir / "member-001").exists()


def test_mixture_members_must_share_command_channels(tmp_path: Path) -> None:
    norm = {
        "input_mean": [0.0] * 6,
        "input_std": [1.0] * 6,
        "target_mean": [0.0] * 3,
        "target_std": [1.0] * 3,
        "command_mean": [10.0],
        "command_std": [3.0],
    }
    with_cmd = ForceMDN(ModelConfig(hidden_size=4, num_components=1), input_dim=7)
    plain = ForceMDN(ModelConfig(hidden_size=4, num_components=1), input_dim=6)
    members = [MemberScorer(with_cmd, norm, (CMD,)), MemberScorer(plain, norm)]
    with pytest.raises(
        ArtifactError, match=r"member 0 has \['target_force.z'\], member 1 has \[\]"
    ):
        MixtureScorer(members, [0.5, 0.5])
    with pytest.raises(ArtifactError, match="model reads 6 input channels"):
        MemberScorer(plain, norm, (CMD,))
    # On disk: load_mixture names both members.
    root = tmp_path / "mix"
    entries = []
    for i, (model, cmds) in enumerate(((with_cmd, (CMD,)), (plain, ()))):
        d = save_member(root / f"m{i}", model, card_for(model, L, RATE, norm, cmds))
        entries.append(entry_for(root, d, {"path": "", "train_windows": 10}, 1.0))
    write_mixture(root / "mixture.json", entries, "given")
    with pytest.raises(ArtifactError, match=r"member 1 \(m1\) has \[\]"):
        load_mixture(root / "mixture.json")


# ---- runtime and calibration --------------------------------------------------------------


@pytest.fixture(scope="module")
def factory_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2-member command mixture from the bundle factory, exported without a dataset."""
    root = tmp_path_factory.mktemp("factory")
    mixture = make_mixture(root / "models", members=2, L=8, commands=(CMD,))
    manifest = export_bundle(mixture, root / "bundle")
    assert "synthetic windows" in manifest["parity"]["validation_source"]
    return root / "bundle"


def _stream(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(n, dtype=np.int64) * MS + 3 * MS
    vel = rng.normal(0.0, 0.05, (n, 6))
    cmd = (10.0 - 5.0 * np.sin(2 * np.pi * np.arange(n) / 4000.0))[:, None]
    force = np.stack([rng.normal(0, 1, n), rng.normal(0, 1, n), cmd[:, 0]], axis=1)
    return t, vel, force, cmd


def test_runtime_feeds_period_averaged_command(factory_bundle: Path) -> None:
    rt = DetectorRuntime(factory_bundle, require_calibration=False)
    assert rt.n_commands == 1
    t, vel, force, cmd = _stream(300, 1)
    scores = {}
    for i in range(t.shape[0]):
        before = rt.ticks
        det = rt.update(int(t[i]), vel[i], force[i], cmd[i])
        if rt.ticks != before:
            scores[rt.last_window_ns] = det.score
    assert rt.faults == 0 and len(scores) > 5
    stamps, v = decimate(t, vel, rt.period_ns)
    _, f = decimate(t, force, rt.period_ns)
    _, c = decimate(t, cmd, rt.period_ns)
    k = 12  # the window ending at period k
    out = rt.score_windows(v[None, k - 7 : k + 1], f[None, k - 7 : k + 1], c[None, k - 7 : k + 1])
    assert out["score"][0] == pytest.approx(scores[int(stamps[k])], abs=1e-4)
    with pytest.raises(BundleError, match="needs command windows"):
        rt.score_windows(v[None, :8], f[None, :8])


@pytest.mark.parametrize(
    ("command", "reason"),
    [
        (None, "no command sample"),
        (np.array([1.0, 2.0]), "command shape"),
        (np.array([np.nan]), "non-finite command"),
    ],
)
def test_runtime_faults_without_a_valid_command(
    factory_bundle: Path, command: np.ndarray | None, reason: str
) -> None:
    rt = DetectorRuntime(factory_bundle, require_calibration=False)
    t, vel, force, cmd = _stream(200, 2)
    for i in range(100):
        rt.update(int(t[i]), vel[i], force[i], cmd[i])
    assert rt.faults == 0
    det = rt.update(int(t[100]), vel[100], force[100], command)
    assert det.abnormal and math.isnan(det.score) and rt.faults == 1
    assert reason in rt.last_fault


def test_calibration_feeds_the_episode_command(factory_bundle: Path) -> None:
    rt = DetectorRuntime(factory_bundle, require_calibration=False)
    t, vel, force, cmd = _stream(600, 3)
    cols = {n: vel[:, j] for j, n in enumerate(VELOCITY_NAMES)}
    cols.update({n: force[:, j] for j, n in enumerate(FORCE_NAMES)})
    bare = EpisodeLog(t, dict(cols), [], {"name": "bare"})
    cols[CMD] = cmd[:, 0]
    episode = EpisodeLog(t, cols, [], {"name": "ep"})
    scored = score_episode(rt, episode, "ep")
    assert scored.score.size > 40 and np.isfinite(scored.score).all()
    tick_s, _, pred = episode_windows(rt, episode, "ep")
    assert pred.shape == (tick_s.shape[0], 2, 3)
    with pytest.raises(CalibrationError) as err:
        score_episode(rt, bare, "bare")
    assert "episode 'bare' has no channel 'target_force.z'" in str(err.value)
    assert "\n" not in str(err.value)
    with pytest.raises(CalibrationError, match="episode 'bare' has no channel"):
        episode_windows(rt, bare, "bare")
