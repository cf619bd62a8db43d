"""LightningDataModule over a window dataset: normalised float32 samples held in memory.

The samples (T, C) are held once; a batch of windows is gathered from them in one indexing
operation (`WindowTensors.__getitems__`), so memory does not grow L-fold and no Python work is
done per window.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import lightning.pytorch as pl
import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor
from torch.utils.data import DataLoader, Dataset

from pipeline.errors import DatasetError
from training.config import DataConfig

if TYPE_CHECKING:
    from pipeline.window_dataset import Normalization, WindowDataset, WindowSplit


def check_finite_split(
    split: WindowSplit,
    input_names: Sequence[str],
    target_names: Sequence[str],
    command_names: Sequence[str] = (),
) -> None:
    """Raise DatasetError naming the split, sample, episode and channel of the first NaN/inf.

    command_names: also check the split's commands (T, C) when given.
    """
    checks: list[tuple[Any, Sequence[str]]] = [
        (split.inputs, input_names),
        (split.targets, target_names),
    ]
    if command_names:
        if split.commands is None:
            raise DatasetError(f"split {split.name!r} has no commands ({list(command_names)})")
        checks.append((split.commands, command_names))
    for arr, names in checks:
        values = np.asarray(arr)
        bad = ~np.isfinite(values)
        if bad.any():
            row = int(np.argmax(bad.any(axis=1)))
            col = int(np.argmax(bad[row]))
            episode = int(np.searchsorted(split.episode_offsets, row, side="right")) - 1
            raise DatasetError(
                f"split {split.name!r}: sample {row} (episode {episode}) has a "
                f"non-finite {names[col]} ({values[row, col]}); "
                "refusing to train on it"
            )


def window_indices(
    split: WindowSplit, step: int = 1, normal_only: bool = True
) -> NDArray[np.int64]:
    """(W', L) sample indices of every step-th window, without windows touching abnormal labels."""
    starts = np.asarray(split.window_starts)[::step]
    idx = starts[:, None] + np.arange(split.L)[None, :]  # (W, L)
    if normal_only and idx.size:
        idx = idx[np.asarray(split.labels)[idx].max(axis=1) == 0]
    return idx


class WindowTensors(Dataset[tuple[Tensor, Tensor]]):
    """Windows of normalised samples: item i is (inputs (L, C_in), force (L, D)) float32.

    inputs (T, C_in): the split's normalised velocity, then its normalised command channels when
    the model uses them (C_in = 6 + C); targets (T, D): normalised force; starts (W,): the first
    sample of each selected window. A list of indices gives a whole batch (B, L, .) at once.
    """

    def __init__(self, inputs: Tensor, targets: Tensor, starts: Tensor, L: int) -> None:
        self.inputs = inputs
        self.targets = targets
        self.starts = starts
        self.offsets = torch.arange(L)

    def __len__(self) -> int:
        return len(self.starts)

    def __getitem__(self, i: int) -> tuple[Tensor, Tensor]:
        start = int(self.starts[i])
        stop = start + len(self.offsets)
        return self.inputs[start:stop], self.targets[start:stop]

    def __getitems__(self, indices: Sequence[int]) -> tuple[Tensor, Tensor]:
        """(velocity (B, L, C_in), force (B, L, D)) of the windows `indices`, one gather each."""
        idx = self.starts[torch.as_tensor(indices, dtype=torch.int64)][:, None] + self.offsets
        return self.inputs[idx], self.targets[idx]


def batch_as_is(batch: Any) -> Any:
    """collate_fn for `WindowTensors`: its `__getitems__` already returns the stacked batch
    (velocity (B, L, C_in), force (B, L, D)), which DataLoader hands over unchanged."""
    return batch


def normalized_windows(
    split: WindowSplit,
    norm: Normalization,
    step: int = 1,
    normal_only: bool = True,
    use_command: bool = False,
) -> WindowTensors:
    """The selected windows of a split over its normalised float32 samples.

    Windows are every step-th one, without those holding an abnormal sample when normal_only.
    use_command: inputs are concat(velocity, command) (T, 6 + C), each normalised. The split
    must be finite (see `check_finite_split`).
    """
    x = _normalize(np.asarray(split.inputs), norm.input_mean, norm.input_std)
    if use_command:
        if split.commands is None:
            raise DatasetError(f"split {split.name!r} has no commands to condition on")
        c = _normalize(np.asarray(split.commands), norm.command_mean, norm.command_std)
        x = np.concatenate([x, c], axis=1)
    y = _normalize(np.asarray(split.targets), norm.target_mean, norm.target_std)
    idx = window_indices(split, step, normal_only)
    starts = idx[:, 0] if len(idx) else np.empty(0, np.int64)
    return WindowTensors(
        torch.from_numpy(x), torch.from_numpy(y), torch.from_numpy(starts.copy()), split.L
    )


def _normalize(
    samples: NDArray[np.float32], mean: NDArray[np.float64], std: NDArray[np.float64]
) -> NDArray[np.float32]:
    return ((samples - mean) / std).astype(np.float32)


class WindowDataModule(pl.LightningDataModule):
    """Train/val loaders of normalised windows; knows the dataset, not the model."""

    def __init__(self, dataset: WindowDataset, config: DataConfig, seed: int = 0) -> None:
        super().__init__()
        self.dataset = dataset
        self.config = config
        self.seed = seed
        self.train_data: WindowTensors | None = None
        self.val_data: WindowTensors | None = None

    @property
    def command_names(self) -> tuple[str, ...]:
        """The dataset's command channels when `use_command`, else none."""
        return self.dataset.command_names if self.config.use_command else ()

    @property
    def input_dim(self) -> int:
        """Number of model input channels: velocity (6) plus command channels C."""
        return len(self.dataset.input_names) + len(self.command_names)

    @property
    def target_dim(self) -> int:
        """Number of force channels D."""
        return len(self.dataset.target_names)

    def setup(self, stage: str | None = None) -> None:
        """Load and normalise both splits once (idempotent)."""
        if self.train_data is not None:
            return
        names = self.dataset.split_names
        for split in (self.config.train_split, self.config.val_split):
            if split not in names:
                raise DatasetError(
                    f"{self.dataset.root}: split {split!r} not found (have: {', '.join(names)})"
                )
        norm = self.dataset.normalization
        train = self.dataset.split(self.config.train_split)
        val = self.dataset.split(self.config.val_split)
        commands = self.command_names
        for s in (train, val):
            check_finite_split(s, self.dataset.input_names, self.dataset.target_names, commands)
        stats = np.concatenate(
            [
                norm.input_mean,
                norm.input_std,
                norm.target_mean,
                norm.target_std,
                norm.command_mean,
                norm.command_std,
            ]
        )
        if not np.isfinite(stats).all():
            raise DatasetError(f"{self.dataset.root}: normalization in info.json is not finite")
        c = self.config
        use = bool(commands)
        self.train_data = normalized_windows(train, norm, c.window_step, c.normal_only, use)
        self.val_data = normalized_windows(val, norm, c.window_step, c.normal_only, use)
        for part, data in ((train, self.train_data), (val, self.val_data)):
            if len(data) == 0:
                what = "normal windows" if c.normal_only else "windows"
                raise DatasetError(f"{self.dataset.root}: split {part.name!r} has no {what}")

    @property
    def n_train_windows(self) -> int:
        """Windows the model trains on (after window_step and normal_only)."""
        self.setup()
        assert self.train_data is not None
        return len(self.train_data)

    def train_dataloader(self) -> DataLoader[tuple[torch.Tensor, ...]]:
        """Shuffled batches, order fixed by the seed."""
        assert self.train_data is not None
        gen = torch.Generator().manual_seed(self.seed)
        return DataLoader(
            self.train_data,
            batch_size=self.config.batch_size,
            shuffle=True,
            num_workers=self.config.num_workers,
            generator=gen,
            collate_fn=batch_as_is,
        )

    def val_dataloader(self) -> DataLoader[tuple[torch.Tensor, ...]]:
        """Validation batches in order."""
        assert self.val_data is not None
        return DataLoader(
            self.val_data,
            batch_size=max(self.config.batch_size, 1024),
            shuffle=False,
            num_workers=self.config.num_workers,
            collate_fn=batch_as_is,
        )
