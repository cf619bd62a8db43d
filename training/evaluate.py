"""Validation figures: mean NLL per member and for the mixture, and 3-sigma coverage per channel.

All in raw units, so members with different normalisations compare. NLL is per window (the sum
over its L steps, the loss of eq. (10)) and per step (that divided by L). Coverage is the fraction
of force samples (every step of every window) inside mean +/- 3 std; about 99.7 % is calibrated.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from numpy.typing import NDArray

from training.errors import TrainingError
from training.scorer import MemberScorer, MixtureScorer

if TYPE_CHECKING:
    from pipeline.window_dataset import WindowSplit


def _figures(
    nll_sum: float,
    inside: np.ndarray[Any, Any],
    n_windows: int,
    L: int,
    target_names: Sequence[str],
) -> dict[str, Any]:
    n_samples = n_windows * L
    return {
        "nll_window": nll_sum / n_windows,
        "nll_step": nll_sum / n_samples,
        "coverage_3std": {
            name: float(inside[i]) / n_samples for i, name in enumerate(target_names)
        },
    }


@torch.no_grad()
def evaluate_split(
    members: Sequence[MemberScorer],
    weights: Sequence[float],
    split: WindowSplit,
    target_names: Sequence[str],
    member_names: Sequence[str],
    windows: NDArray[np.int64] | None = None,
    batch_size: int = 4096,
) -> dict[str, Any]:
    """Per-member and mixture figures on a split's windows (raw units).

    windows: (W, L) sample indices of the windows to score (default: all windows of the split).
    Members conditioned on command channels read the split's commands (T, C), which must hold
    the same channels.
    """
    mixture = MixtureScorer(list(members), weights).eval()
    commands = None
    if mixture.command_names:
        if split.commands is None or split.command_names != mixture.command_names:
            raise TrainingError(
                f"split {split.name!r}: members are conditioned on "
                f"{list(mixture.command_names)}, the split has commands "
                f"{list(split.command_names)}"
            )
        commands = np.asarray(split.commands)
    n_m, d = len(members), len(target_names)
    if windows is None:
        windows = np.asarray(split.window_starts)[:, None] + np.arange(split.L)[None, :]
    nll_members = np.zeros(n_m)
    inside_members = np.zeros((n_m, d))
    nll_mix, inside_mix = 0.0, np.zeros(d)
    inputs, targets = np.asarray(split.inputs), np.asarray(split.targets)
    for lo in range(0, len(windows), batch_size):
        idx = windows[lo : lo + batch_size]
        v = torch.from_numpy(np.ascontiguousarray(inputs[idx], dtype=np.float32))
        f = torch.from_numpy(np.ascontiguousarray(targets[idx], dtype=np.float32))
        c = (
            None
            if commands is None
            else torch.from_numpy(np.ascontiguousarray(commands[idx], dtype=np.float32))
        )
        score, member_scores, mean, std = mixture(v, f, c)
        nll_mix -= float(score.double().sum())
        inside_mix += ((f - mean).abs() <= 3 * std).sum(dim=(0, 1)).double().numpy()
        nll_members -= member_scores.double().sum(dim=0).numpy()
        for i, m in enumerate(members):
            mm, ms = m.mean_and_std(v, c)
            inside_members[i] += ((f - mm).abs() <= 3 * ms).sum(dim=(0, 1)).double().numpy()
    n = len(windows)
    return {
        "split": split.name,
        "windows": n,
        "members": [
            {
                "name": name,
                "weight": float(w),
                **_figures(float(nll_members[i]), inside_members[i], n, split.L, target_names),
            }
            for i, (name, w) in enumerate(zip(member_names, mixture_weights(weights), strict=True))
        ],
        "mixture": _figures(nll_mix, inside_mix, n, split.L, target_names),
    }


def mixture_weights(weights: Sequence[float]) -> list[float]:
    """Weights normalised to sum to 1."""
    total = float(sum(weights))
    return [float(w) / total for w in weights]


def format_report(report: dict[str, Any]) -> str:
    """Human-readable lines of an evaluation report."""
    lines = [f"validation ({report['split']}, {report['windows']} windows), raw units:"]
    rows = [(m["name"], m) for m in report["members"]] + [("mixture", report["mixture"])]
    for name, fig in rows:
        cov = ", ".join(f"{ch} {100 * v:.1f}%" for ch, v in fig["coverage_3std"].items())
        lines.append(
            f"  {name:<12} NLL/window {fig['nll_window']:9.3f}  NLL/step "
            f"{fig['nll_step']:8.4f}  inside mean+/-3std: {cov}"
        )
    return "\n".join(lines)
