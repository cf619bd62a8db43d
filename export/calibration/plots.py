"""Calibration and demo figures (matplotlib, Agg backend, PNG files written atomically).

- `plot_force_band`: force channels with the predicted mean and a 3-sigma band (paper Fig. 6).
- `plot_scores`: score with its reference, abnormal score A with the threshold (paper Fig. 7).
- `plot_closed_loop`: force, score, A, controller mode and stiffness scale of a demo episode.
- `plot_fig7`: the paper's Fig. 7 for a closed-loop episode: F_z with the predicted band, every
  member's score and the mixture score, A with the threshold, stiffness scale and mode.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from export.runtime.bundle import atomic_write_bytes
from pipeline.schema import Mode

Spans = Sequence[tuple[str, float, float]]


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _shade(ax: Any, events: Spans) -> None:
    for i, (kind, start, end) in enumerate(events):
        ax.axvspan(start, end, color="tab:red", alpha=0.15, label=kind if i == 0 else None)


def _save(fig: Any, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    _pyplot().close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def plot_force_band(
    path: Path,
    t_s: NDArray[np.float64],
    force: NDArray[Any],
    mean: NDArray[Any],
    std: NDArray[Any],
    names: Sequence[str],
    events: Spans,
    title: str,
) -> Path:
    """Force (K, D) [N] with predicted mean (K, D) and mean +- 3 std at tick times t_s (K,)."""
    plt = _pyplot()
    d = force.shape[1]
    fig, axes = plt.subplots(d, 1, figsize=(10, 2.2 * d), sharex=True, squeeze=False)
    for j in range(d):
        ax = axes[j, 0]
        _band(ax, t_s, mean[:, j], std[:, j], 1.0)
        ax.plot(t_s, force[:, j], color="black", lw=0.8, label="measured")
        _shade(ax, events)
        ax.set_ylabel(f"{names[j]} [N]")
    axes[0, 0].legend(loc="upper right", fontsize=7)
    axes[0, 0].set_title(title)
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    return _save(fig, path)


def plot_scores(
    path: Path,
    t_s: NDArray[np.float64],
    score: NDArray[np.float64],
    abnormal: NDArray[np.float64],
    reference: float,
    threshold: float,
    events: Spans,
    title: str,
) -> Path:
    """Score (K,) with the reference, abnormal score A (K,) with the threshold."""
    plt = _pyplot()
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
    finite = score[np.isfinite(score)]
    ax1.plot(t_s, score, color="black", lw=0.8, label="score log p [nat] (clipped below)")
    ax1.axhline(reference, color="tab:orange", ls="--", label="score reference")
    if finite.size:
        # Events drop the score by orders of magnitude; keep the normal range readable.
        top = float(np.max(finite))
        spread = max(top - reference, 1.0)
        low = min(reference, max(float(np.min(finite)), reference - 3.0 * spread))
        ax1.set_ylim(low - 0.05 * spread - 1.0, top + 0.05 * spread + 1.0)
    ax1.set_ylabel("score [nat]")
    _shade(ax1, events)
    ax1.legend(loc="lower left", fontsize=7)
    ax1.set_title(title)
    ax2.plot(t_s, abnormal, color="tab:purple", lw=1.0, label="abnormal score A [nat·s]")
    ax2.axhline(threshold, color="tab:red", ls="--", label="threshold")
    ax2.set_ylabel("A [nat·s]")
    ax2.set_xlabel("time [s]")
    _shade(ax2, events)
    ax2.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_closed_loop(
    path: Path,
    t_s: NDArray[np.float64],
    force: NDArray[Any],
    target_z: NDArray[Any],
    score_t_s: NDArray[np.float64],
    score: NDArray[np.float64],
    abnormal: NDArray[Any],
    threshold: float,
    mode: NDArray[Any],
    stiffness: NDArray[Any],
    events: Spans,
    title: str,
) -> Path:
    """Force (N, 3) and target, score (K,), A (N,), mode (N,) and stiffness scale (N,)."""
    plt = _pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(10, 8), sharex=True)
    ax = axes[0]
    for j, name in enumerate(("force.x", "force.y", "force.z")):
        ax.plot(t_s, force[:, j], lw=0.7, label=name)
    ax.plot(t_s, target_z, color="black", ls="--", lw=0.8, label="target_force.z")
    ax.set_ylabel("force [N]")
    ax.legend(loc="upper right", fontsize=7, ncol=4)
    ax.set_title(title)
    ax = axes[1]
    ax.plot(score_t_s, score, color="black", lw=0.8)
    ax.set_ylabel("score [nat]")
    _score_limits(ax, score, 4.0)
    _controller_panels(axes[2], axes[3], t_s, abnormal, threshold, mode, stiffness, "A")
    for a in axes:
        _shade(a, events)
    fig.tight_layout()
    return _save(fig, path)


def _score_limits(ax: Any, score: NDArray[Any], spreads: float) -> None:
    """Keep the normal score range readable: events drop the score by orders of magnitude, so
    the axis stops `spreads` times (top - median) below the median."""
    finite = score[np.isfinite(score)]
    if finite.size:
        top = float(finite.max())
        med = float(np.median(finite))
        low = max(float(finite.min()), med - spreads * max(top - med, 1.0))
        ax.set_ylim(low - 1.0, top + 1.0)


def _controller_panels(
    ax_a: Any,
    ax_mode: Any,
    t_s: NDArray[np.float64],
    abnormal: NDArray[Any],
    threshold: float,
    mode: NDArray[Any],
    stiffness: NDArray[Any],
    a_label: str,
) -> None:
    """A (N,) with the threshold on ax_a; stiffness scale and mode (N,) on ax_mode."""
    ax_a.plot(t_s, abnormal, color="tab:purple", lw=1.0, label=a_label)
    ax_a.axhline(threshold, color="tab:red", ls="--", label="threshold")
    ax_a.set_ylabel("A [nat·s]")
    ax_a.legend(loc="upper right", fontsize=7)
    ax_mode.plot(t_s, stiffness, color="tab:green", lw=1.0, label="stiffness scale")
    ax_mode.set_ylabel("stiffness scale")
    ax_mode.set_xlabel("time [s]")
    ax_mode.legend(loc="lower left", fontsize=7)
    # The controller mode on its own axis, named: a step plot with one tick per mode.
    ax_state = ax_mode.twinx()
    ax_state.step(t_s, mode, where="post", color="tab:gray", lw=1.0)
    ax_state.set_yticks([m.value for m in Mode], [m.name for m in Mode], fontsize=7)
    ax_state.set_ylim(-0.2, len(Mode) - 0.8)
    ax_state.set_ylabel("mode", color="tab:gray")


def _band(ax: Any, t_s: NDArray[Any], mean: NDArray[Any], std: NDArray[Any], lw: float) -> None:
    """Predicted mean and mean +- 3 std at times t_s."""
    ax.fill_between(
        t_s,
        mean - 3 * std,
        mean + 3 * std,
        color="tab:blue",
        alpha=0.25,
        label="predicted mean ± 3σ",
    )
    ax.plot(t_s, mean, color="tab:blue", lw=lw, label="predicted mean")


def plot_fig7(
    path: Path,
    tick_s: NDArray[np.float64],
    force_z: NDArray[Any],
    band: NDArray[Any],
    member_scores: NDArray[Any],
    score: NDArray[Any],
    t_s: NDArray[np.float64],
    abnormal: NDArray[Any],
    threshold: float,
    mode: NDArray[Any],
    stiffness: NDArray[Any],
    events: Spans,
    title: str,
) -> Path:
    """At model ticks tick_s (K,): F_z (K,) [N] with band (K, 2) = predicted mean and std of the
    newest step, member scores (K, M) and the mixture score (K,) [nat]; at controller samples
    t_s (N,): A (N,) [nat*s] with the threshold, mode (N,) and stiffness scale (N,)."""
    plt = _pyplot()
    fig, axes = plt.subplots(4, 1, figsize=(12, 9), sharex=True)
    ax = axes[0]
    _band(ax, tick_s, band[:, 0], band[:, 1], 0.8)
    ax.plot(tick_s, force_z, color="black", lw=0.7, label="F_z measured")
    ax.set_ylabel("F_z [N]")
    ax.legend(loc="upper right", fontsize=7, ncol=3)
    ax.set_title(title)
    ax = axes[1]
    for m in range(member_scores.shape[1]):
        ax.plot(tick_s, member_scores[:, m], lw=0.7, label=f"member {m + 1}")
    ax.plot(tick_s, score, color="black", lw=0.9, label="mixture (logsumexp)")
    _score_limits(ax, score, 6.0)
    ax.set_ylabel("score [nat]")
    ax.legend(loc="lower left", fontsize=7, ncol=3)
    _controller_panels(
        axes[2], axes[3], t_s, abnormal, threshold, mode, stiffness, "abnormal score A"
    )
    for a in axes:
        _shade(a, events)
    fig.tight_layout()
    return _save(fig, path)


def plot_detection(
    path: Path,
    t_s: NDArray[np.float64],
    force: NDArray[Any],
    band: NDArray[Any],
    names: Sequence[str],
    score: NDArray[np.float64],
    abnormal: NDArray[np.float64] | None,
    reference: float | None,
    threshold: float | None,
    events: Spans,
    title: str,
) -> Path:
    """One episode through a bundle, at model ticks t_s (K,): each force channel (K, D) [N]
    with the predicted mean and ± 3σ of the newest step (band (K, 2, D)), the score (K,) [nat]
    and, when calibrated, its reference and A (K,) [nat*s] with the threshold."""
    plt = _pyplot()
    d = force.shape[1]
    rows = d + 1 + (abnormal is not None)
    fig, axes = plt.subplots(rows, 1, figsize=(11, 1.9 * rows + 0.6), sharex=True, squeeze=False)
    for j in range(d):
        ax = axes[j, 0]
        _band(ax, t_s, band[:, 0, j], band[:, 1, j], 0.8)
        ax.plot(t_s, force[:, j], color="black", lw=0.7, label="measured")
        ax.set_ylabel(f"{names[j]} [N]")
    axes[0, 0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[0, 0].set_title(title)
    ax = axes[d, 0]
    ax.plot(t_s, score, color="black", lw=0.8, label="score log p [nat]")
    _score_limits(ax, score, 6.0)
    if reference is not None:
        ax.axhline(reference, color="tab:orange", ls="--", label="score reference")
        low, high = ax.get_ylim()
        ax.set_ylim(min(low, reference - 1.0), high)
    ax.set_ylabel("score [nat]")
    ax.legend(loc="lower left", fontsize=7)
    if abnormal is not None:
        ax = axes[d + 1, 0]
        ax.plot(t_s, abnormal, color="tab:purple", lw=1.0, label="abnormal score A [nat·s]")
        if threshold is not None:
            ax.axhline(threshold, color="tab:red", ls="--", label="threshold")
        ax.set_ylabel("A [nat·s]")
        ax.legend(loc="upper left", fontsize=7)
    for a in axes[:, 0]:
        _shade(a, events)
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    return _save(fig, path)
