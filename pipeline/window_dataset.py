"""The window dataset format: contiguous sample arrays per split, windows as strided views.

A dataset is a folder::

    info.json               format version, L, stride, rate, channels (names, units, frames),
                            splits (episodes, samples, windows, label counts), normalisation
                            statistics (training split only), provenance
    <split>/inputs.npy      (T, C_in) float32   raw velocity samples [m/s, rad/s], tool frame
    <split>/targets.npy     (T, D) float32      raw force samples [N], tool frame
    <split>/commands.npy    (T, C) float32      raw conditioning input (e.g. target_force.z
                                                [N]); only when info.json lists "commands"
    <split>/labels.npy      (T,) int8           0 normal, 1 abnormal
    <split>/episodes.npy    (E + 1,) int64      sample offsets of the episodes in the arrays
    <split>/windows.npy     (W,) int64          start sample of each window

info.json's optional "commands" lists the conditioning channels (names, units, frames) and the
normalisation then holds command_mean/command_std; a dataset without the key has no command.

A window never crosses an episode boundary; its label is the label of its last sample (the
sample a detector scores when it has just received it). Everything is written into a temporary
sibling folder and renamed into place, so a killed run never leaves a complete-looking dataset.
"""

from __future__ import annotations

import itertools
import json
import os
import shutil
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import as_strided
from numpy.typing import NDArray

from forcewatch.base.files import replace_dir, staging_dir
from forcewatch.base.manifest import read_manifest
from pipeline.episode import EpisodeLog
from pipeline.errors import DatasetError
from pipeline.schema import CHANNELS_BY_NAME, FORCE_NAMES, VELOCITY_NAMES

FORMAT_VERSION = 1
INFO_FILE = "info.json"
SPLIT_FILES = ("inputs.npy", "targets.npy", "labels.npy", "episodes.npy", "windows.npy")
COMMANDS_FILE = "commands.npy"
KNOWN_INFO_KEYS = frozenset(
    {
        "format_version",
        "L",
        "stride",
        "rate_hz",
        "inputs",
        "targets",
        "commands",
        "splits",
        "normalization",
        "provenance",
        "codebase_version",
        "warnings",
    }
)
# Standard deviations below this are replaced by 1 so a constant channel does not blow up.
MIN_STD = 1e-6


def _no_channels() -> NDArray[np.float64]:
    return np.zeros(0, dtype=np.float64)


@dataclass(frozen=True)
class Normalization:
    """Per-channel mean and std of inputs (C_in,), targets (D,) and commands (C,) (C may be 0),
    from the training split."""

    input_mean: NDArray[np.float64]
    input_std: NDArray[np.float64]
    target_mean: NDArray[np.float64]
    target_std: NDArray[np.float64]
    command_mean: NDArray[np.float64] = field(default_factory=_no_channels)
    command_std: NDArray[np.float64] = field(default_factory=_no_channels)

    def to_json(self) -> dict[str, list[float]]:
        """Plain lists for JSON (command_mean/command_std only when there is a command)."""
        out = {
            "input_mean": [float(v) for v in self.input_mean],
            "input_std": [float(v) for v in self.input_std],
            "target_mean": [float(v) for v in self.target_mean],
            "target_std": [float(v) for v in self.target_std],
        }
        if self.command_mean.size:
            out["command_mean"] = [float(v) for v in self.command_mean]
            out["command_std"] = [float(v) for v in self.command_std]
        return out

    @staticmethod
    def from_json(data: Mapping[str, Sequence[float]]) -> Normalization:
        """Inverse of `to_json`; no command_mean/command_std keys read as no command."""
        return Normalization(
            input_mean=np.asarray(data["input_mean"], dtype=np.float64),
            input_std=np.asarray(data["input_std"], dtype=np.float64),
            target_mean=np.asarray(data["target_mean"], dtype=np.float64),
            target_std=np.asarray(data["target_std"], dtype=np.float64),
            command_mean=np.asarray(data.get("command_mean", []), dtype=np.float64),
            command_std=np.asarray(data.get("command_std", []), dtype=np.float64),
        )


def _mean_std(samples: NDArray[np.float32]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-channel mean and std (C,) of samples (T, C); a std below MIN_STD becomes 1."""
    x = samples.astype(np.float64)
    std = x.std(axis=0)
    return x.mean(axis=0), np.where(std < MIN_STD, 1.0, std)


def _floored(*parts: tuple[NDArray[np.float32], Sequence[str], str]) -> list[str]:
    """A warning per channel whose std (over samples (T, C)) is below MIN_STD."""
    out = []
    for samples, names, role in parts:
        if not len(names):
            continue
        std = samples.astype(np.float64).std(axis=0)
        for name, value in zip(names, std, strict=True):
            if value < MIN_STD:
                out.append(
                    f"{role} {name}: std {value:.3g} on the train split is below {MIN_STD:g}; "
                    "normalised with std 1"
                )
    return out


def _window_view(
    samples: NDArray[np.float32], starts: NDArray[np.int64], L: int
) -> NDArray[np.float32]:
    """(W, L, C) read-only view of `samples` (T, C) at `starts` with no copy when regular."""
    if starts.size == 0:
        return np.empty((0, L, samples.shape[1]), dtype=samples.dtype)
    full = as_strided(
        samples,
        shape=(samples.shape[0] - L + 1, L, samples.shape[1]),
        strides=(samples.strides[0], samples.strides[0], samples.strides[1]),
        writeable=False,
    )
    diffs = np.diff(starts)
    if starts.size > 1 and np.all(diffs == diffs[0]) and diffs[0] > 0:
        # Regular starts (one episode, or stride-aligned): a pure slice, still a view.
        return full[int(starts[0]) : int(starts[-1]) + 1 : int(diffs[0])]
    return full[starts]  # fancy indexing: a copy of W*L*C values, done lazily by the caller


@dataclass(frozen=True)
class WindowSplit:
    """One split of a window dataset; arrays are memory-mapped, windows are strided views.

    inputs: (T, C_in) float32 raw velocity samples; targets: (T, D) float32 raw forces;
    labels: (T,) int8; episode_offsets: (E + 1,) int64; window_starts: (W,) int64;
    commands: (T, C) float32 raw conditioning samples, None when the dataset has no command;
    command_names: their channel names (empty when none).
    """

    name: str
    L: int
    inputs: NDArray[np.float32]
    targets: NDArray[np.float32]
    labels: NDArray[np.int8]
    episode_offsets: NDArray[np.int64]
    window_starts: NDArray[np.int64]
    commands: NDArray[np.float32] | None = None
    command_names: tuple[str, ...] = ()

    def __len__(self) -> int:
        return int(self.window_starts.shape[0])

    def windows(self) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """(velocity (W, L, C_in), force (W, L, D)) in raw units.

        A view when the window starts are regular (one episode, or stride-aligned episodes);
        otherwise numpy gathers a copy. Use `batch` to gather only a mini-batch.
        """
        return (
            _window_view(self.inputs, self.window_starts, self.L),
            _window_view(self.targets, self.window_starts, self.L),
        )

    def window(self, i: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Window i as (velocity (L, C_in), force (L, D)) views."""
        s = int(self.window_starts[i])
        return self.inputs[s : s + self.L], self.targets[s : s + self.L]

    def batch(self, indices: NDArray[np.int64]) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """Windows `indices` (B,) as (velocity (B, L, C_in), force (B, L, D)) copies."""
        starts = self.window_starts[indices]
        return (
            _window_view(self.inputs, starts, self.L).copy(),
            _window_view(self.targets, starts, self.L).copy(),
        )

    def command_windows(self) -> NDArray[np.float32] | None:
        """Command windows (W, L, C) in raw units (a view like `windows`), None without one."""
        if self.commands is None:
            return None
        return _window_view(self.commands, self.window_starts, self.L)

    def command_batch(self, indices: NDArray[np.int64]) -> NDArray[np.float32] | None:
        """Command windows `indices` (B,) as a (B, L, C) copy, None without a command."""
        if self.commands is None:
            return None
        return _window_view(self.commands, self.window_starts[indices], self.L).copy()

    def window_labels(self) -> NDArray[np.int8]:
        """(W,) label of each window's last sample."""
        return np.asarray(self.labels[self.window_starts + self.L - 1], dtype=np.int8)

    @property
    def n_episodes(self) -> int:
        """Number of episodes in the split."""
        return int(self.episode_offsets.shape[0] - 1)


def window_starts_for(episode_offsets: NDArray[np.int64], L: int, stride: int) -> NDArray[np.int64]:
    """Start samples (W,) of all windows of length L with the given stride inside each episode."""
    parts = [
        np.arange(a, b - L + 1, stride, dtype=np.int64)
        for a, b in itertools.pairwise(episode_offsets)
        if b - a >= L
    ]
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)


def _channel_json(names: Sequence[str]) -> list[dict[str, str]]:
    out = []
    for n in names:
        ch = CHANNELS_BY_NAME.get(n)
        if ch is None:
            raise DatasetError(f"channel {n!r} is not a known channel of pipeline.schema")
        out.append({"name": n, "unit": ch.unit, "frame": ch.frame.value})
    return out


def _stack_channels(
    episode: EpisodeLog, names: Sequence[str], kind: str, out: Path, split: str
) -> NDArray[np.float32]:
    """(N, len(names)) float32 samples of an episode's `kind` (input, target, command)
    channels; DatasetError naming a missing channel."""
    if not names:
        return np.zeros((len(episode), 0), dtype=np.float32)
    missing = [n for n in names if n not in episode.columns]
    if missing:
        label = episode.metadata.get("name", "?")
        raise DatasetError(
            f"{out}: split {split!r} episode {label!r} has no {kind} channel {missing[0]!r}"
        )
    return episode.stack(list(names)).astype(np.float32)


def _save_npy(path: Path, array: NDArray[Any]) -> None:
    with path.open("wb") as fh:
        np.save(fh, np.ascontiguousarray(array))
        fh.flush()
        os.fsync(fh.fileno())


def write_window_dataset(
    out_dir: Path | str,
    splits: Mapping[str, Sequence[EpisodeLog]],
    *,
    L: int = 20,
    stride: int = 1,
    rate_hz: float = 100.0,
    input_names: Sequence[str] = VELOCITY_NAMES,
    target_names: Sequence[str] = FORCE_NAMES,
    provenance: Mapping[str, Any] | None = None,
    episode_names: Mapping[str, Sequence[str]] | None = None,
    command_names: Sequence[str] = (),
    warnings: Sequence[str] = (),
) -> Path:
    """Write episodes (uniform at `rate_hz`) as a window dataset at `out_dir`; return its path.

    command_names: channels of the conditioning input (e.g. target_force.z), written to
    `<split>/commands.npy` (T, C) in raw units; none by default. Normalisation statistics come
    from the "train" split only (a DatasetError if it is missing or holds no samples). An
    existing dataset at `out_dir` is replaced atomically. info.json `warnings` holds `warnings`
    (ingest's, say) and one line per channel whose train std was below MIN_STD (normalised by 1).
    """
    out = Path(out_dir)
    if L < 1 or stride < 1:
        raise DatasetError(f"{out}: L and stride must be >= 1 (got L={L}, stride={stride})")
    if "train" not in splits or not splits["train"]:
        raise DatasetError(f"{out}: the 'train' split has no episodes; normalisation needs it")
    inputs_meta = _channel_json(input_names)
    targets_meta = _channel_json(target_names)
    commands_meta = _channel_json(command_names)
    if len(set(command_names)) != len(command_names):
        raise DatasetError(f"{out}: command channels {list(command_names)} repeat a name")
    tmp = staging_dir(out)
    try:
        split_info: dict[str, Any] = {}
        norm: Normalization | None = None
        floored: list[str] = []
        for split_name, episodes in splits.items():
            split_dir = tmp / split_name
            split_dir.mkdir()
            ins = [_stack_channels(ep, input_names, "input", out, split_name) for ep in episodes]
            tgs = [_stack_channels(ep, target_names, "target", out, split_name) for ep in episodes]
            cms = [
                _stack_channels(ep, command_names, "command", out, split_name) for ep in episodes
            ]
            labs = [ep.labels() for ep in episodes]
            for k, (ep, xi, yi, ci) in enumerate(zip(episodes, ins, tgs, cms, strict=True)):
                for arr, names in ((xi, input_names), (yi, target_names), (ci, command_names)):
                    bad = ~np.isfinite(arr)
                    if bad.any():
                        row, col = (int(v) for v in np.argwhere(bad)[0])
                        label = ep.metadata.get("name", k)
                        raise DatasetError(
                            f"{out}: split {split_name!r} episode {label!r} has a "
                            f"non-finite {names[col]!r} at sample {row}"
                        )
            lengths = np.array([len(ep) for ep in episodes], dtype=np.int64)
            offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
            x = np.concatenate(ins) if ins else np.zeros((0, len(input_names)), np.float32)
            y = np.concatenate(tgs) if tgs else np.zeros((0, len(target_names)), np.float32)
            c = np.concatenate(cms) if cms else np.zeros((0, len(command_names)), np.float32)
            lab = np.concatenate(labs) if labs else np.zeros(0, np.int8)
            starts = window_starts_for(offsets, L, stride)
            if split_name == "train":
                if x.shape[0] == 0:
                    raise DatasetError(f"{out}: the 'train' split has no samples")
                (in_mean, in_std), (tg_mean, tg_std) = _mean_std(x), _mean_std(y)
                cm_mean, cm_std = _mean_std(c) if command_names else (_no_channels(),) * 2
                norm = Normalization(in_mean, in_std, tg_mean, tg_std, cm_mean, cm_std)
                floored = _floored(
                    (x, input_names, "input"),
                    (y, target_names, "target"),
                    (c, command_names, "command"),
                )
            split_arrays: tuple[NDArray[Any], ...] = (x, y, lab, offsets, starts)
            for fname, arr in zip(SPLIT_FILES, split_arrays, strict=True):
                _save_npy(split_dir / fname, arr)
            if command_names:
                _save_npy(split_dir / COMMANDS_FILE, c)
            win_labels = lab[starts + L - 1] if starts.size else np.zeros(0, np.int8)
            names = (
                list(episode_names[split_name])
                if episode_names
                else [str(ep.metadata.get("name", i)) for i, ep in enumerate(episodes)]
            )
            split_info[split_name] = {
                "episodes": names,
                "samples": int(x.shape[0]),
                "windows": int(starts.size),
                "label_counts": {
                    "normal": int((win_labels == 0).sum()),
                    "abnormal": int((win_labels == 1).sum()),
                },
            }
        assert norm is not None
        info = {
            "format_version": FORMAT_VERSION,
            "L": int(L),
            "stride": int(stride),
            "rate_hz": float(rate_hz),
            "inputs": inputs_meta,
            "targets": targets_meta,
            **({"commands": commands_meta} if command_names else {}),
            "splits": split_info,
            "normalization": norm.to_json(),
            "provenance": dict(provenance or {}),
            "warnings": [*warnings, *floored],
        }
        with (tmp / INFO_FILE).open("w") as fh:
            json.dump(info, fh, indent=2, sort_keys=True)
            fh.flush()
            os.fsync(fh.fileno())
        replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


class WindowDataset:
    """A window dataset opened from disk (see the module docstring for the layout)."""

    def __init__(self, root: Path, info: dict[str, Any]) -> None:
        self.root = root
        self.info = info
        self.L = int(info["L"])
        self.stride = int(info["stride"])
        self.rate_hz = float(info["rate_hz"])
        self.input_names: tuple[str, ...] = tuple(c["name"] for c in info["inputs"])
        self.target_names: tuple[str, ...] = tuple(c["name"] for c in info["targets"])
        self.command_names: tuple[str, ...] = tuple(c["name"] for c in info.get("commands", []))
        self.normalization = Normalization.from_json(info["normalization"])
        if self.normalization.command_mean.shape[0] != len(self.command_names):
            raise DatasetError(
                f"{root / INFO_FILE}: normalization has {self.normalization.command_mean.shape[0]}"
                f" command statistics for {len(self.command_names)} command channels"
            )

    @classmethod
    def open(cls, path: Path | str) -> WindowDataset:
        """Open a dataset folder; DatasetError when info.json is missing, unreadable or newer."""
        root = Path(path)
        info_path = root / INFO_FILE
        info = read_manifest(
            info_path,
            "dataset manifest",
            DatasetError,
            max_version=FORMAT_VERSION,
            required=("L", "stride", "rate_hz", "inputs", "targets", "splits", "normalization"),
            missing=f"{root}: not a window dataset ({INFO_FILE} missing)",
        )
        unknown = sorted(set(info) - KNOWN_INFO_KEYS)
        if unknown:
            warnings.warn(f"{info_path}: ignoring unknown keys {unknown}", stacklevel=2)
        return cls(root, info)

    @property
    def split_names(self) -> tuple[str, ...]:
        """Names of the splits present (e.g. train, val, test)."""
        return tuple(self.info["splits"])

    def split(self, name: str) -> WindowSplit:
        """Memory-map split `name`; DatasetError when it is absent or its files disagree."""
        if name not in self.info["splits"]:
            raise DatasetError(
                f"{self.root}: split {name!r} not found (have: {', '.join(self.split_names)})"
            )
        d = self.root / name
        arrays: list[NDArray[Any]] = []
        for fname in SPLIT_FILES:
            p = d / fname
            if not p.is_file():
                raise DatasetError(f"{p}: missing file of split {name!r}")
            arrays.append(np.load(p, mmap_mode="r", allow_pickle=False))
        x, y, lab, offsets, starts = arrays
        if x.shape[0] != y.shape[0] or x.shape[0] != lab.shape[0] or int(offsets[-1]) != x.shape[0]:
            raise DatasetError(
                f"{d}: arrays of split {name!r} disagree in length "
                f"(inputs {x.shape[0]}, targets {y.shape[0]}, labels "
                f"{lab.shape[0]}, episodes end at {int(offsets[-1])})"
            )
        if x.shape[1] != len(self.input_names) or y.shape[1] != len(self.target_names):
            raise DatasetError(f"{d}: channel count of split {name!r} does not match info.json")
        commands: NDArray[np.float32] | None = None
        if self.command_names:
            p = d / COMMANDS_FILE
            if not p.is_file():
                raise DatasetError(f"{p}: missing file of split {name!r}")
            commands = np.load(p, mmap_mode="r", allow_pickle=False)
            if commands.shape != (x.shape[0], len(self.command_names)):
                raise DatasetError(
                    f"{p}: shape {commands.shape} does not match {x.shape[0]} samples of "
                    f"{len(self.command_names)} command channels"
                )
        return WindowSplit(
            name,
            self.L,
            x,
            y,
            lab,
            np.asarray(offsets),
            np.asarray(starts),
            commands,
            self.command_names,
        )
