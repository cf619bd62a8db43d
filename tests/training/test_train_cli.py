"""`forcewatch train` end to end: tiny runs, --add-to keeps member 1 untouched, DDP over 2 CPUs."""

from __future__ import annotations

import hashlib
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from forcewatch.cli import build_app
from training.mixture import load_mixture
from training.synthetic import write_synthetic_dataset

torch.set_num_threads(1)
REPO = Path(__file__).resolve().parents[2]

TINY_YAML = """
model: {hidden_size: 8, num_components: 2}
data: {batch_size: 64}
trainer: {max_epochs: 2, progress_bar: none, torch_threads: 1, log_every_n_steps: 10}
"""


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path]:
    root = tmp_path_factory.mktemp("cli")
    first = write_synthetic_dataset(root / "first", 2000, 600, episode_samples=1000, seed=1)
    second = write_synthetic_dataset(root / "second", 1000, 600, episode_samples=1000, seed=2)
    config = root / "tiny.yaml"
    config.write_text(TINY_YAML)
    return first, second, config


def test_train_then_add_member(data: tuple[Path, Path, Path], tmp_path: Path) -> None:
    first, second, config = data
    runner = CliRunner()
    app = build_app()
    out = tmp_path / "models"
    args = ["train", "--config", str(config), "--data", str(first), "--out", str(out)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "member-000" in result.output and "mixture" in result.output
    assert "inside mean+/-3std: force.x" in result.output
    member0 = [out / "member-000" / n for n in ("model.safetensors", "model.json")]
    before = [_sha(p) for p in member0]
    mtimes = [p.stat().st_mtime_ns for p in member0]

    args = [
        "train",
        "--config",
        str(config),
        "--data",
        str(second),
        "--add-to",
        str(out / "mixture.json"),
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "member-001" in result.output
    assert [_sha(p) for p in member0] == before
    assert [p.stat().st_mtime_ns for p in member0] == mtimes
    mixture = load_mixture(out / "mixture.json")
    assert [e.path for e in mixture.entries] == ["member-000", "member-001"]
    counts = [e.data["train_windows"] for e in mixture.entries]
    assert counts == [2000 - 2 * 19, 1000 - 19]
    assert mixture.weights == pytest.approx([c / sum(counts) for c in counts])
    assert mixture.entries[1].data["path"] == str(second)
    report = json.loads((out / "eval.json").read_text())
    assert [m["name"] for m in report["members"]] == ["member-000", "member-001"]
    assert report["dataset"] == str(second)

    result = runner.invoke(app, [*args, "--weight", "0.1"])
    assert result.exit_code == 0, result.output
    mixture = load_mixture(out / "mixture.json")
    assert mixture.weighting == "given" and mixture.weights[2] == pytest.approx(0.1)
    assert [_sha(p) for p in member0] == before


def test_cli_errors(data: tuple[Path, Path, Path], tmp_path: Path) -> None:
    first, _, config = data
    runner = CliRunner()
    app = build_app()
    result = runner.invoke(app, ["train", "--config", str(config), "--data", str(first)])
    assert result.exit_code == 1
    assert "error: give exactly one of --out (new mixture) or --add-to" in result.output
    result = runner.invoke(app, ["train", "--data", str(tmp_path), "--out", str(tmp_path / "o")])
    assert result.exit_code == 1
    assert f"error: {tmp_path}: not a window dataset (info.json missing)" in result.output
    bad = tmp_path / "bad.yaml"
    bad.write_text("trainer: {max_epoch: 3}")
    result = runner.invoke(
        app, ["train", "--config", str(bad), "--data", str(first), "--out", str(tmp_path / "o")]
    )
    assert result.exit_code == 1 and "unknown key 'max_epoch'" in result.output
    assert not (tmp_path / "o").exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_ddp_two_cpu_processes_gives_same_artifacts(
    data: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    first, _, _ = data
    config = tmp_path / "ddp.yaml"
    config.write_text(
        TINY_YAML.replace(
            "torch_threads: 1", "torch_threads: 1, strategy: ddp, devices: 2, accelerator: cpu"
        )
    )
    out = tmp_path / "ddp"
    env = {**os.environ, "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(_free_port())}
    for key in ("RANK", "LOCAL_RANK", "NODE_RANK", "WORLD_SIZE"):
        env.pop(key, None)
    forcewatch = Path(sys.executable).parent / "forcewatch"
    proc = subprocess.run(
        [
            str(forcewatch),
            "train",
            "--config",
            str(config),
            "--data",
            str(first),
            "--out",
            str(out),
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "distributed_backend=gloo" in proc.stderr + proc.stdout
    assert "Starting with 2 processes" in proc.stderr + proc.stdout
    assert proc.stdout.count("wrote ") == 1  # only rank 0 reports and writes
    mixture = load_mixture(out / "mixture.json")
    assert [e.path for e in mixture.entries] == ["member-000"]
    card = mixture.cards[0]
    assert card["training"]["trainer"]["strategy"] == "ddp"
    assert card["metrics"]["global_steps"] > 0
    # Each of the 2 processes saw half the windows per epoch: steps halve against one process.
    n_batches_single = -(-card["dataset"]["train_windows"] // 64)
    assert card["metrics"]["global_steps"] <= 2 * (n_batches_single // 2 + 1)
    assert sorted(p.name for p in out.iterdir()) == [
        "eval.json",
        "logs",
        "member-000",
        "mixture.json",
    ]


def test_resume_from_checkpoint_and_channel_mismatch(
    data: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    from pipeline.schema import FORCE_NAMES, TORQUE_NAMES
    from pipeline.window_dataset import write_window_dataset
    from training.synthetic import synthetic_episode

    first, _, config = data
    runner = CliRunner()
    app = build_app()
    one = tmp_path / "one.yaml"
    one.write_text(TINY_YAML.replace("max_epochs: 2", "max_epochs: 1"))
    out = tmp_path / "m"
    result = runner.invoke(
        app, ["train", "--config", str(one), "--data", str(first), "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    ckpt = out / "logs" / "member-000" / "checkpoints" / "last.ckpt"
    steps_one = json.loads((out / "member-000" / "model.json").read_text())["metrics"][
        "global_steps"
    ]
    result = runner.invoke(
        app,
        [
            "train",
            "--config",
            str(config),
            "--data",
            str(first),
            "--out",
            str(out),
            "--resume",
            str(ckpt),
        ],
    )
    assert result.exit_code == 0, result.output
    card = json.loads((out / "member-000" / "model.json").read_text())
    assert card["metrics"]["global_steps"] == 2 * steps_one
    assert [r["epoch"] for r in card["metrics"]["history"]] == [1.0]  # only epoch 1 ran

    episodes = [synthetic_episode(200, 3)]
    for ep in episodes:
        for name in TORQUE_NAMES:
            ep.columns[name] = ep.columns["force.x"] * 0.1
    wrench = write_window_dataset(
        tmp_path / "wrench",
        {"train": episodes, "val": episodes},
        target_names=FORCE_NAMES + TORQUE_NAMES,
    )
    before = (out / "mixture.json").read_bytes()
    result = runner.invoke(
        app,
        [
            "train",
            "--config",
            str(config),
            "--data",
            str(wrench),
            "--add-to",
            str(out / "mixture.json"),
        ],
    )
    assert result.exit_code == 1
    assert "differ from the mixture's members" in result.output
    assert (out / "mixture.json").read_bytes() == before
    assert not (out / "member-001").exists()


def test_set_overrides_reach_the_trained_model(
    data: tuple[Path, Path, Path], tmp_path: Path
) -> None:
    first, _, config = data
    runner = CliRunner()
    app = build_app()
    out = tmp_path / "set"
    base = ["train", "--config", str(config), "--data", str(first), "--out", str(out)]
    sets = ["--set", "trainer.max_epochs=1", "--set", "model.hidden_size=12"]
    result = runner.invoke(app, [*base, *sets])
    assert result.exit_code == 0, result.output
    card = json.loads((out / "member-000" / "model.json").read_text())
    assert card["architecture"]["hidden_size"] == 12
    assert card["training"]["trainer"]["max_epochs"] == 1
    assert card["architecture"]["num_components"] == 2  # the rest comes from the YAML

    result = runner.invoke(app, [*base, "--set", "trainer.max_epoch=3"])
    assert result.exit_code == 1
    assert result.output.strip() == (
        "error: --set trainer.max_epoch: unknown key (did you mean trainer.max_epochs?)"
    )
    result = runner.invoke(app, [*base, "--set", "model.hidden_size=big"])
    assert result.exit_code == 1
    assert result.output.strip() == (
        "error: --set model.hidden_size: 'big' is not a valid value (expected an integer)"
    )
