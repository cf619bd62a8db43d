"""Training config: typed dataclasses from YAML, unknown keys and wrong types rejected."""

from __future__ import annotations

from pathlib import Path

import pytest

from forcewatch.commands.train import DEFAULT_CONFIG
from training.config import load_config
from training.errors import ConfigError


def test_default_config_loads_with_its_values() -> None:
    cfg = load_config(DEFAULT_CONFIG)
    assert cfg.model.covariance == "diag" and 32 <= cfg.model.hidden_size <= 64
    assert 3 <= cfg.model.num_components <= 5 and cfg.data.batch_size == 256
    assert cfg.data.num_workers == 0 and cfg.trainer.max_time == "00:00:08:00"
    assert cfg.trainer.strategy == "auto" and cfg.trainer.num_nodes == 1


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("model: {hiden_size: 8}", r"model: unknown key 'hiden_size' \(allowed: covariance,"),
        ("colour: red", r"config.yaml: unknown key 'colour'"),
        ("model: {hidden_size: 8.5}", r"model.hidden_size: expected an integer, got 8.5"),
        ("model: {covariance: tril}", r"model.covariance: 'tril' is not one of 'diag', 'full'"),
        ("trainer: {deterministic: 1}", r"trainer.deterministic: expected true/false, got 1"),
        ("trainer: {max_time: '3 minutes'}", r"trainer.max_time must look like DD:HH:MM:SS"),
        ("optim: {lr: -1}", r"optim.lr must be > 0"),
        ("optim: {lr: .nan}", r"optim.lr must be > 0"),
        ("optim: {weight_decay: -0.1}", r"optim.weight_decay must be >= 0"),
        ("trainer: {min_delta: -1}", r"trainer.min_delta must be >= 0"),
        ("trainer: {log_every_n_steps: 0}", r"trainer.log_every_n_steps must be >= 1"),
        ("trainer: {limit_train_batches: 1.5}", r"trainer.limit_train_batches must be a fraction"),
        ("trainer: {limit_train_batches: 0}", r"trainer.limit_train_batches must be a fraction"),
        ("model: [1, 2]", r"model: expected a mapping, got list"),
        ("model: {hidden_size: 8", r"not valid YAML"),
    ],
)
def test_bad_config_is_an_error_naming_the_key(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "config.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message) as info:
        load_config(path)
    assert str(path) in str(info.value)


def test_union_types_and_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "c.yaml"
    path.write_text("trainer: {devices: 2, strategy: ddp, torch_threads: null}\noptim: {lr: 1}")
    cfg = load_config(path)
    assert cfg.trainer.devices == 2 and cfg.optim.lr == 1.0 and isinstance(cfg.optim.lr, float)
    with pytest.raises(ConfigError, match=r"nope.yaml: cannot read config"):
        load_config(tmp_path / "nope.yaml")


def test_set_overrides_are_typed(tmp_path: Path) -> None:
    cfg = load_config(
        DEFAULT_CONFIG,
        [
            "trainer.max_epochs=3",
            "model.hidden_size=64",
            "optim.lr=1e-3",
            "optim.grad_clip=null",
            "trainer.devices=2",
            "trainer.strategy=ddp",
            "trainer.limit_train_batches=10",
            "trainer.max_time=null",
            "data.normal_only=false",
            "model.covariance=full",
        ],
    )
    assert cfg.trainer.max_epochs == 3 and cfg.model.hidden_size == 64
    assert cfg.optim.lr == 1e-3 and cfg.optim.grad_clip is None
    assert cfg.trainer.devices == 2 and cfg.trainer.strategy == "ddp"
    assert cfg.trainer.limit_train_batches == 10 and isinstance(
        cfg.trainer.limit_train_batches, int
    )
    assert cfg.trainer.max_time is None and cfg.data.normal_only is False
    assert cfg.model.covariance == "full"
    assert cfg.model.num_components == load_config(DEFAULT_CONFIG).model.num_components
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    assert load_config(empty, ["trainer.devices=auto"]).trainer.devices == "auto"


@pytest.mark.parametrize(
    ("item", "message"),
    [
        (
            "trainer.max_epoch=3",
            r"^--set trainer.max_epoch: unknown key \(did you mean trainer.max_epochs",
        ),
        (
            "model.hiden_size=8",
            r"^--set model.hiden_size: unknown key \(did you mean model.hidden_size",
        ),
        ("colour=red", r"^--set colour: unknown key$"),
        (
            "trainer.max_epochs=three",
            r"^--set trainer.max_epochs: 'three' is not a valid value \(expected an integer\)",
        ),
        ("model.hidden_size=8.5", r"^--set model.hidden_size: '8.5' is not a valid value"),
        (
            "data.normal_only=maybe",
            r"^--set data.normal_only: 'maybe' is not a valid value \(expected true/false\)",
        ),
        ("model.covariance=tril", r"^--set model.covariance: 'tril' is not one of 'diag', 'full'"),
        ("optim.grad_clip=big", r"expected null or a number"),
        ("trainer.max_epochs", r"^--set 'trainer.max_epochs': expected SECTION.KEY=VALUE"),
        ("trainer.max_epochs=0", r"trainer.max_epochs must be >= 1"),
    ],
)
def test_bad_set_is_one_error_naming_the_key(item: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        load_config(DEFAULT_CONFIG, [item])
