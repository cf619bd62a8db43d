"""The window dataset format: layout, views, labels, normalisation from train only, atomicity."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.episode import EpisodeLog, Event
from pipeline.errors import DatasetError
from pipeline.schema import FORCE_NAMES, VELOCITY_NAMES
from pipeline.window_dataset import WindowDataset, write_window_dataset


def _episode(n: int, offset: float, seed: int, event: Event | None = None) -> EpisodeLog:
    rng = np.random.default_rng(seed)
    t_ns = np.arange(n, dtype=np.int64) * 10_000_000
    cols = {name: rng.normal(offset, 1.0, n) for name in VELOCITY_NAMES + FORCE_NAMES}
    return EpisodeLog(t_ns, cols, [event] if event else [], {"name": f"ep{seed}"})


def test_layout_views_and_labels(tmp_path: Path) -> None:
    ev = Event("collision", 300_000_000, 500_000_000)  # samples 30..49 abnormal
    train = [_episode(100, 0.0, 1, ev), _episode(50, 0.0, 2)]
    val = [_episode(40, 5.0, 3)]
    out = write_window_dataset(tmp_path / "ds", {"train": train, "val": val}, L=20, stride=1)
    ds = WindowDataset.open(out)
    tr = ds.split("train")
    assert len(tr) == (100 - 19) + (50 - 19)
    assert tr.n_episodes == 2
    vel, force = tr.windows()
    assert vel.shape == (len(tr), 20, 6) and force.shape == (len(tr), 20, 3)
    # The window starting at sample 81 of the concatenation is the first of episode 2.
    assert tr.window_starts[81] == 100
    np.testing.assert_array_equal(
        vel[81], train[1].stack(list(VELOCITY_NAMES))[:20].astype(np.float32)
    )
    labels = tr.window_labels()
    # Window i ends at sample i + 19: abnormal when that sample is in 30..49.
    assert labels[:11].sum() == 0 and labels[11:31].all() and labels[31:81].sum() == 0
    info = json.loads((out / "info.json").read_text())
    assert info["splits"]["train"]["label_counts"] == {"normal": len(tr) - 20, "abnormal": 20}
    # Normalisation from the training split only (val has mean 5).
    np.testing.assert_allclose(
        ds.normalization.input_mean,
        np.concatenate([e.stack(list(VELOCITY_NAMES)) for e in train]).mean(axis=0),
        atol=1e-5,
    )
    assert np.all(np.abs(ds.normalization.input_mean) < 1.0)
    # Single-episode split: windows are a view of the memory-mapped samples.
    val_split = ds.split("val")
    v_val, _ = val_split.windows()
    assert np.shares_memory(v_val, val_split.inputs)
    assert v_val.shape == (21, 20, 6)


def test_stride_and_batch(tmp_path: Path) -> None:
    out = write_window_dataset(tmp_path / "ds", {"train": [_episode(100, 0.0, 1)]}, L=20, stride=5)
    tr = WindowDataset.open(out).split("train")
    np.testing.assert_array_equal(tr.window_starts, np.arange(0, 81, 5))
    v, f = tr.batch(np.array([0, 3]))
    np.testing.assert_array_equal(v[1], tr.inputs[15:35])
    assert f.shape == (2, 20, 3)


def test_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="'train' split has no episodes"):
        write_window_dataset(tmp_path / "x", {"val": [_episode(30, 0, 1)]})
    with pytest.raises(DatasetError, match=r"not a window dataset \(info.json missing\)"):
        WindowDataset.open(tmp_path / "nope")
    out = write_window_dataset(tmp_path / "ds", {"train": [_episode(30, 0, 1)]})
    with pytest.raises(DatasetError, match="split 'test' not found"):
        WindowDataset.open(out).split("test")
    nan_ep = _episode(30, 0, 4)
    nan_ep.columns["force.y"][7] = np.nan
    with pytest.raises(DatasetError, match=r"'ep4' has a non-finite 'force\.y' at sample 7"):
        write_window_dataset(tmp_path / "nan", {"train": [nan_ep]})
    no_vel = _episode(30, 0, 5)
    del no_vel.columns["ang_vel.y"]
    with pytest.raises(DatasetError, match=r"episode 'ep5' has no input channel 'ang_vel\.y'"):
        write_window_dataset(tmp_path / "novel", {"train": [_episode(30, 0, 1)], "val": [no_vel]})
    assert (out.stat().st_mode & 0o755) == 0o755
    (out / "train" / "labels.npy").unlink()
    with pytest.raises(DatasetError, match="missing file of split 'train'"):
        WindowDataset.open(out).split("train")


def test_failed_write_leaves_previous_dataset(tmp_path: Path) -> None:
    (tmp_path / ".ds.tmp-killed").mkdir()  # what a killed run leaves behind
    out = write_window_dataset(tmp_path / "ds", {"train": [_episode(30, 0, 1)]})
    bad = _episode(30, 0, 2)
    del bad.columns["force.z"]
    with pytest.raises(
        DatasetError, match=r"split 'train' episode 'ep2' has no target channel 'force\.z'"
    ):
        write_window_dataset(out, {"train": [bad]})
    assert WindowDataset.open(out).split("train").inputs.shape == (30, 6)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]
