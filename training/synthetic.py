"""Synthetic window datasets where the force is a known function of the velocity.

For tests, the training benchmark and smoke runs: velocity is a smooth random signal per episode
(sums of sinusoids, m/s and rad/s), force (N, tool frame) is `true_force(velocity)` plus
Gaussian noise of std `NOISE_STD`, so a trained model's mean and spread can be checked.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.episode import EpisodeLog
from pipeline.schema import FORCE_NAMES, VELOCITY_NAMES
from pipeline.window_dataset import write_window_dataset

NOISE_STD = np.array([0.2, 0.2, 0.3])  # (3,) N, per force channel
VELOCITY_SCALE = np.array([0.1, 0.1, 0.02, 0.3, 0.3, 0.3])  # (6,) m/s and rad/s


def true_force(velocity: NDArray[np.float64]) -> NDArray[np.float64]:
    """Noise-free force (N, 3) [N] for velocity (N, 6) [m/s, rad/s] in the tool frame."""
    vx, vy, vz, wz = velocity[:, 0], velocity[:, 1], velocity[:, 2], velocity[:, 5]
    fz = 10.0 + 4.0 * np.tanh(10.0 * vx) - 50.0 * vz + 2.0 * wz
    return np.stack([-0.4 * fz * np.tanh(vx / 0.05), -0.4 * fz * np.tanh(vy / 0.05), fz], axis=1)


def synthetic_episode(n: int, seed: int, rate_hz: float = 100.0) -> EpisodeLog:
    """One episode of n samples at rate_hz: smooth velocity, force = true_force + noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate_hz
    freqs = rng.uniform(0.05, 0.8, size=(6, 3))
    phases = rng.uniform(0, 2 * np.pi, size=(6, 3))
    amps = rng.uniform(0.3, 1.0, size=(6, 3))
    waves = amps[None] * np.sin(2 * np.pi * freqs[None] * t[:, None, None] + phases[None])
    velocity = waves.sum(axis=2) / 2.0 * VELOCITY_SCALE  # (n, 6)
    force = true_force(velocity) + rng.normal(size=(n, 3)) * NOISE_STD
    t_ns = (np.arange(n, dtype=np.int64) * round(1e9 / rate_hz)).astype(np.int64)
    columns = {name: velocity[:, i] for i, name in enumerate(VELOCITY_NAMES)}
    columns.update({name: force[:, i] for i, name in enumerate(FORCE_NAMES)})
    return EpisodeLog(t_ns, columns, [], {"name": f"synthetic-{seed}", "seed": seed})


def write_synthetic_dataset(
    out: Path,
    train_samples: int,
    val_samples: int,
    episode_samples: int = 3000,
    seed: int = 0,
    rate_hz: float = 100.0,
) -> Path:
    """A window dataset (L=20, stride 1) with train and val splits of about the given sizes."""

    def episodes(total: int, base: int) -> list[EpisodeLog]:
        sizes = [episode_samples] * (total // episode_samples)
        if total % episode_samples >= 20:
            sizes.append(total % episode_samples)
        return [synthetic_episode(n, seed * 1000 + base + i, rate_hz) for i, n in enumerate(sizes)]

    return write_window_dataset(
        out,
        {"train": episodes(train_samples, 0), "val": episodes(val_samples, 500)},
        L=20,
        stride=1,
        rate_hz=rate_hz,
        provenance={"generator": "training.synthetic", "seed": seed},
    )
