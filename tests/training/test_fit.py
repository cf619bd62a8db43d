"""Training on synthetic data where force is a known function of velocity (tiny, CPU, 1 thread)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from torch.utils.data import DataLoader, TensorDataset

from pipeline.errors import DatasetError
from pipeline.window_dataset import WindowDataset, write_window_dataset
from training.config import config_from_dict
from training.errors import TrainingError
from training.mixture import load_mixture
from training.module import ForceMDNModule
from training.synthetic import NOISE_STD, synthetic_episode, true_force, write_synthetic_dataset
from training.train_run import train_new_mixture

torch.set_num_threads(1)
L_STEPS = 20  # window length of the synthetic dataset

TINY: dict[str, dict[str, Any]] = {
    "model": {"hidden_size": 24, "num_components": 2},
    "data": {"batch_size": 64},
    "optim": {"lr": 0.01},
    "trainer": {"max_epochs": 8, "progress_bar": "none", "torch_threads": 1, "patience": 3},
}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synthetic")
    return write_synthetic_dataset(root / "ds", 6000, 1500, episode_samples=1500)


@pytest.fixture(scope="module")
def trained(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("models") / "sim"
    report = train_new_mixture(config_from_dict(TINY), dataset, out)
    assert report is not None
    return out, report


def _constant_gaussian_nll(dataset: Path) -> float:
    """Per-window NLL on val of one Gaussian per channel fitted to the training forces."""
    ds = WindowDataset.open(dataset)
    train_force = np.asarray(ds.split("train").targets, dtype=np.float64)
    mu, sd = train_force.mean(axis=0), train_force.std(axis=0)
    _, force = ds.split("val").windows()
    z = (np.asarray(force, dtype=np.float64) - mu) / sd
    return float((0.5 * np.log(2 * np.pi * sd**2) + 0.5 * z**2).sum(axis=(1, 2)).mean())


def test_trained_model_beats_constant_gaussian_and_tracks_true_function(dataset, trained):
    out, report = trained
    baseline = _constant_gaussian_nll(dataset)
    model_nll = report["mixture"]["nll_window"]
    # Baseline ~ 130 nats/window above the noise floor (about -3.3: the NLL of the true
    # function with the true noise); a working model sits within a few nats of the floor.
    floor = float(L_STEPS * np.sum(0.5 * np.log(2 * np.pi * NOISE_STD**2) + 0.5))
    assert model_nll < baseline - 60.0, (model_nll, baseline)
    assert floor - 1.0 < model_nll < floor + 10.0, (model_nll, floor)
    mixture = load_mixture(out / "mixture.json")
    velocity, force = WindowDataset.open(dataset).split("val").windows()
    with torch.no_grad():
        _, _, mean, std = mixture.scorer()(
            torch.from_numpy(np.array(velocity)), torch.from_numpy(np.array(force))
        )
    truth = true_force(np.asarray(velocity, dtype=np.float64).reshape(-1, 6)).reshape(mean.shape)
    rmse = np.sqrt(((mean.numpy() - truth) ** 2).mean(axis=(0, 1)))
    spread = np.asarray(force).std(axis=(0, 1))
    assert np.all(rmse < 0.25 * spread), (rmse, spread)
    assert np.all(rmse < 0.3), rmse
    # Predicted spread near the true noise, and about 99.7 % inside 3 std.
    np.testing.assert_allclose(std.numpy().mean(axis=(0, 1)), NOISE_STD, rtol=0.5)
    for value in report["mixture"]["coverage_3std"].values():
        assert 0.98 <= value <= 1.0


def test_member_card_and_logs(trained):
    out, report = trained
    import json

    card = json.loads((out / "member-000" / "model.json").read_text())
    assert card["architecture"]["type"] == "bigru-mdn"
    assert [c["name"] for c in card["targets"]] == ["force.x", "force.y", "force.z"]
    assert card["targets"][0]["unit"] == "N" and card["inputs"][0]["frame"] == "tool"
    assert len(card["dataset"]["info_sha256"]) == 64
    assert card["metrics"]["validation"]["nll_window"] == pytest.approx(
        report["members"][0]["nll_window"]
    )
    assert card["metrics"]["history"], "no validation history recorded"
    assert (out / "logs" / "member-000" / "csv" / "metrics.csv").is_file()
    assert list((out / "logs" / "member-000" / "tensorboard").glob("events.out.tfevents.*"))
    assert (out / "logs" / "member-000" / "checkpoints" / "last.ckpt").is_file()
    # Checkpoints hold plain values only: they load with weights_only=True.
    ckpt = torch.load(out / "logs" / "member-000" / "checkpoints" / "last.ckpt", weights_only=True)
    assert ckpt["hyper_parameters"]["model"]["hidden_size"] == 24
    assert not list(out.parent.glob(".sim.partial*")), "staging folder left behind"


def test_same_seed_same_weights(dataset, tmp_path):
    cfg = config_from_dict({**TINY, "trainer": {**TINY["trainer"], "max_epochs": 2}})
    weights = []
    for name in ("a", "b"):
        train_new_mixture(cfg, dataset, tmp_path / name)
        weights.append(load_file(tmp_path / name / "member-000" / "model.safetensors"))
    assert weights[0].keys() == weights[1].keys()
    for key in weights[0]:
        assert torch.equal(weights[0][key], weights[1][key]), key
    other = config_from_dict({**TINY, "trainer": {**TINY["trainer"], "max_epochs": 2, "seed": 1}})
    train_new_mixture(other, dataset, tmp_path / "c")
    third = load_file(tmp_path / "c" / "member-000" / "model.safetensors")
    assert not torch.equal(third["head.weight"], weights[0]["head.weight"])


def test_nan_in_dataset_raises_naming_the_window(tmp_path):
    train = [synthetic_episode(100, seed=4), synthetic_episode(200, seed=5)]
    val = [synthetic_episode(100, 6)]
    out = write_window_dataset(tmp_path / "ds", {"train": train, "val": val})
    # The writer refuses NaN, so damage the dataset on disk afterwards (bit rot, a bad copy).
    inputs = np.load(out / "train" / "inputs.npy", mmap_mode="r+")
    inputs[250, 1] = np.nan  # lin_vel.y of sample 150 of episode 1
    inputs.flush()
    del inputs
    with pytest.raises(
        DatasetError,
        match=r"split 'train': sample 250 \(episode 1\) has a "
        r"non-finite lin_vel.y \(nan\); refusing to train",
    ):
        train_new_mixture(config_from_dict(TINY), out, tmp_path / "m")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # no out, no staging left


def test_nan_batch_raises_in_training_step():
    torch.manual_seed(0)
    velocity, force = torch.randn(64, 20, 6), torch.randn(64, 20, 3)
    force[37, 4, 2] = float("nan")
    module = ForceMDNModule({"hidden_size": 4, "num_components": 1}, 6, 3, lr=1e-3)
    trainer = pl.Trainer(
        max_epochs=1,
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    loader = DataLoader(TensorDataset(velocity, force), batch_size=16)
    before = module.model.head.weight.detach().clone()
    with pytest.raises(
        TrainingError,
        match=r"training batch 2 of epoch 0: non-finite force in "
        r"window 5 of the batch",
    ):
        trainer.fit(module, train_dataloaders=loader)
    assert torch.isfinite(module.model.head.weight).all()
    assert not torch.equal(before, module.model.head.weight)  # batches 0, 1 did train


def test_abnormal_windows_are_left_out_of_training(tmp_path: Path) -> None:
    from pipeline.episode import Event
    from training.data import WindowDataModule

    ep = synthetic_episode(300, seed=7)
    ep.events.append(Event("collision", 1_000_000_000, 1_500_000_000))  # samples 100..149
    out = write_window_dataset(tmp_path / "ds", {"train": [ep], "val": [synthetic_episode(50, 8)]})
    cfg = config_from_dict(TINY).data
    dm = WindowDataModule(WindowDataset.open(out), cfg)
    # 281 windows; those with any sample in 100..149 (starts 81..149) are dropped.
    assert dm.n_train_windows == 281 - (149 - 81 + 1)
    keep_all = WindowDataModule(
        WindowDataset.open(out), dataclasses.replace(cfg, normal_only=False)
    )
    assert keep_all.n_train_windows == 281


def test_batches_are_the_normalised_windows_gathered_from_samples(tmp_path: Path) -> None:
    from training.data import WindowDataModule

    train = [synthetic_episode(120, seed=9), synthetic_episode(80, seed=10)]
    out = write_window_dataset(
        tmp_path / "ds", {"train": train, "val": [synthetic_episode(60, 11)]}
    )
    ds = WindowDataset.open(out)
    dm = WindowDataModule(ds, dataclasses.replace(config_from_dict(TINY).data, batch_size=32))
    dm.setup("fit")
    assert dm.train_data is not None
    # The samples are held once (T, C), not once per window (W, L, C).
    assert tuple(dm.train_data.inputs.shape) == (200, 6)
    velocity, force = ds.split("train").windows()
    n = ds.normalization
    want_v = (np.asarray(velocity, np.float64) - n.input_mean) / n.input_std
    want_f = (np.asarray(force, np.float64) - n.target_mean) / n.target_std
    got = list(dm.train_dataloader())
    assert [tuple(v.shape) for v, _ in got] == [(32, 20, 6)] * 5 + [(2, 20, 6)]
    # Shuffled: the same 162 windows in some order (rows sorted to compare).
    got_v = torch.cat([v for v, _ in got]).double().numpy().reshape(162, -1)
    got_f = torch.cat([f for _, f in got]).double().numpy().reshape(162, -1)

    def rows(a: np.ndarray) -> np.ndarray:
        return a[np.lexsort(a.T[::-1])]

    np.testing.assert_allclose(rows(got_v), rows(want_v.reshape(162, -1)), atol=1e-5)
    np.testing.assert_allclose(rows(got_f), rows(want_f.reshape(162, -1)), atol=1e-5)
    # Validation batches come in order.
    val_v, val_f = ds.split("val").windows()
    (v0, f0), *_ = list(dm.val_dataloader())
    np.testing.assert_allclose(
        v0.numpy(), (np.asarray(val_v) - n.input_mean) / n.input_std, atol=1e-5
    )
    np.testing.assert_allclose(
        f0.numpy(), (np.asarray(val_f) - n.target_mean) / n.target_std, atol=1e-5
    )
    one_v, _ = dm.train_data[161]  # single items too (the last window of episode 2)
    np.testing.assert_allclose(one_v.double().numpy(), want_v[161], atol=1e-5)
