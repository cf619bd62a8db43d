"""Ctrl-C (a real SIGINT to a real `forcewatch` process) during `collect` and `train`."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from forcewatch.base.files import sha256_file
from pipeline.readers import open_log
from sim_collect.mcap_writer import WRENCH_TOPIC
from training.synthetic import write_synthetic_dataset

REPO = Path(__file__).resolve().parents[2]
FORCEWATCH = [sys.executable, "-m", "forcewatch"]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}


# A shell starts a job with Ctrl-C at its default. A child inherits an ignored SIGINT, and
# Python then never installs its KeyboardInterrupt handler: in the full suite the test process
# sometimes had SIGINT ignored at the C level by the time these tests ran (all four Ctrl-C
# tests failed with exit 0 in two CI runs, passed alone), so reset it before the exec.
DEFAULT_SIGINT = [
    sys.executable,
    "-c",
    "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_DFL); "
    "os.execv(sys.argv[1], sys.argv[1:])",
]


def _start(args: list[str], cwd: Path) -> subprocess.Popen[str]:
    """Start forcewatch in its own process group with Ctrl-C at its default, as a shell starts
    a foreground job."""
    return subprocess.Popen(
        [*DEFAULT_SIGINT, *FORCEWATCH, *args],
        cwd=cwd,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def _ctrl_c(proc: subprocess.Popen[str]) -> None:
    """SIGINT to the whole process group, workers included, as Ctrl-C in a terminal sends it."""
    os.killpg(proc.pid, signal.SIGINT)


def _group_gone(pgid: int, limit_s: float = 5.0) -> bool:
    t0 = time.monotonic()
    while time.monotonic() - t0 < limit_s:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.05)
    return False


def _wait_for(
    proc: subprocess.Popen[str], ready: Callable[[], bool], limit_s: float = 120.0
) -> None:
    t0 = time.monotonic()
    while not ready():
        if proc.poll() is not None:
            pytest.fail(f"exited early ({proc.returncode}): {proc.communicate()[1][-2000:]}")
        if time.monotonic() - t0 > limit_s:
            proc.kill()
            pytest.fail("never got ready")
        time.sleep(0.05)


@pytest.mark.parametrize("jobs", [1, 2])
def test_collect_stops_within_a_second_and_keeps_finished_episodes(
    tmp_path: Path, jobs: int
) -> None:
    out = tmp_path / "episodes"
    staged = ".episodes.tmp-*"  # forcewatch.base.files.staging_dir
    args = ["collect", "--scenario", "flat", "--episodes", "40", "--duration", "1"]
    proc = _start([*args, "--jobs", str(jobs), "--out", str(out)], tmp_path)
    # A file on disk may be one whose result is still on its way to the driver (and so is not
    # kept): wait for more files than workers can have in flight.
    _wait_for(proc, lambda: len(list(tmp_path.glob(f"{staged}/*.mcap"))) >= 2 + jobs)
    sent = time.monotonic()
    _ctrl_c(proc)
    _, err = proc.communicate(timeout=30)
    stopped_s = time.monotonic() - sent
    assert proc.returncode == 130, err[-2000:]
    assert stopped_s <= 1.0, f"took {stopped_s:.2f} s to stop"
    kept_dir = tmp_path / "episodes.interrupted"
    files = sorted(p.name for p in kept_dir.iterdir())
    episodes = [f for f in files if f.endswith(".mcap")]
    assert files == [*episodes, "manifest.json"]  # no half-written episode left
    assert 1 <= len(episodes) < 40
    assert err.strip().splitlines()[-1] == (
        f"interrupted: kept {len(episodes)} of 40 episodes (finished ones, listed in "
        f"manifest.json) in {kept_dir}"
    )
    manifest = json.loads((kept_dir / "manifest.json").read_text())
    assert manifest["interrupted"] is True and manifest["requested"] == 40
    assert sorted(e["file"] for e in manifest["episodes"]) == episodes
    for entry in manifest["episodes"]:
        path = kept_dir / entry["file"]
        assert sha256_file(path) == entry["sha256"]
        assert open_log(path).topics()[WRENCH_TOPIC].count == entry["samples"]
    assert not out.exists() and not list(tmp_path.glob(staged))
    assert _group_gone(proc.pid), "a worker outlived the interrupted collect"


def test_train_keeps_a_checkpoint_that_the_printed_command_resumes(tmp_path: Path) -> None:
    data = write_synthetic_dataset(tmp_path / "data", 2000, 600, episode_samples=1000, seed=1)
    config = tmp_path / "tiny.yaml"
    config.write_text(
        "model: {hidden_size: 8, num_components: 2}\ndata: {batch_size: 64}\n"
        "trainer: {max_epochs: 1000, patience: 1000, max_time: null, progress_bar: none, "
        "torch_threads: 1}\n"
    )
    out = tmp_path / "models"
    ckpts = tmp_path / ".models.partial" / "logs" / "member-000" / "checkpoints"
    proc = _start(["train", "--config", str(config), "--data", str(data), "--out", str(out)], REPO)
    _wait_for(proc, lambda: (ckpts / "last.ckpt").is_file())
    time.sleep(0.3)  # into the next epoch
    _ctrl_c(proc)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    last = err.strip().splitlines()[-1]
    prefix = "interrupted; resume with: "
    assert last.startswith(prefix), err[-2000:]
    command = shlex.split(last.removeprefix(prefix))
    assert command[:2] == ["forcewatch", "train"]
    resume = Path(command[command.index("--resume") + 1])
    assert resume.is_file() and resume.parent == ckpts
    assert not out.exists()  # nothing half-done where the mixture goes
    state = torch.load(resume, map_location="cpu", weights_only=True)
    epochs = int(state["epoch"]) + 2
    resumed = subprocess.run(
        [*FORCEWATCH, *command[1:], "--set", f"trainer.max_epochs={epochs}"],
        cwd=REPO,
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    card = json.loads((out / "member-000" / "model.json").read_text())
    assert card["metrics"]["global_steps"] > int(state["global_step"])
    assert card["metrics"]["epochs"] == epochs
    assert not (tmp_path / ".models.partial").exists()
