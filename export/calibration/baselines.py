"""Model-free and classical baselines the learned detector is judged against (torch-free).

Each baseline turns an episode into a statistic stream s (K,) >= 0 at its own tick times; the
flag is s >= threshold. Persistence is built into the statistic (a causal running minimum over
the persistence window), so "s >= threshold" means "above threshold for the whole window".
Thresholds are set like the bundle's (`export.calibration.calibrate.conformal_quantile` of the
per-episode
maxima of s over normal calibration episodes at the same per-episode false-alarm probability,
times 1 + margin), so every detector in a table is held to the same false-alarm target.

- `force_rate`: |F(t) - F(t - 10 ms)| / 10 ms over force x, y, z [N/s], 10 ms persistence.
- `residual`: |mean_10ms(F_z) - target_force.z| [N], 10 ms persistence; needs the commanded
  target force in the episodes.
- `residual_or_rate`: the two above OR'ed (each normalised by its own calibrated threshold).
- `isolation_forest`: scikit-learn IsolationForest on per-window features (mean, std and
  last - first of force and velocity over the bundle's L periods at its rate), 3 ticks
  persistence; an optional extra (`pip install .[baselines]`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from numpy.typing import NDArray

from export.calibration.calibrate import conformal_quantile
from pipeline.episode import EpisodeLog

FloatArray = NDArray[np.float64]
FORCE = ("force.x", "force.y", "force.z")
VELOCITY = ("lin_vel.x", "lin_vel.y", "lin_vel.z", "ang_vel.x", "ang_vel.y", "ang_vel.z")
TARGET = "target_force.z"


def held_min(values: FloatArray, n: int) -> FloatArray:
    """Causal running minimum over the last n samples (K,); the first n - 1 samples are 0."""
    out = np.zeros_like(values)
    if n <= 1:
        return values.copy()
    if values.shape[0] >= n:
        out[n - 1 :] = sliding_window_view(values, n).min(axis=1)
    return out


def lagged_norm_rate(force: FloatArray, lag: int, dt_s: float) -> FloatArray:
    """|F_k - F_{k-lag}| / (lag dt) (K,) [N/s] for force (K, 3); 0 for the first lag samples."""
    out = np.zeros(force.shape[0])
    if force.shape[0] > lag:
        out[lag:] = np.linalg.norm(force[lag:] - force[:-lag], axis=1) / (lag * dt_s)
    return out


def causal_mean(values: FloatArray, n: int) -> FloatArray:
    """Causal moving average over the last n samples (K,); shorter at the start."""
    c = np.cumsum(np.concatenate([[0.0], values]))
    k = np.arange(1, values.shape[0] + 1)
    lo = np.maximum(k - n, 0)
    return np.asarray((c[k] - c[lo]) / (k - lo), dtype=np.float64)


def sample_period_s(log: EpisodeLog) -> float:
    """Median sample period of an episode [s]."""
    if len(log) < 2:
        return 1e-3
    return float(np.median(np.diff(np.asarray(log.t_ns, dtype=np.int64)))) / 1e9


def tick_times(log: EpisodeLog) -> FloatArray:
    """Sample times (K,) [s] from the episode's first sample."""
    t = np.asarray(log.t_ns, dtype=np.int64)
    return np.asarray((t - t[0]) / 1e9, dtype=np.float64)


@dataclass(frozen=True)
class Stream:
    """A baseline's statistic on one episode: tick_s (K,) [s from the first sample], s (K,)."""

    tick_s: FloatArray
    s: FloatArray


def force_rate_stream(log: EpisodeLog, window_s: float = 0.01, persist_s: float = 0.01) -> Stream:
    """Force-rate statistic [N/s] (module docstring)."""
    dt = sample_period_s(log)
    lag = max(1, round(window_s / dt))
    rate = lagged_norm_rate(log.stack(list(FORCE)), lag, dt)
    return Stream(tick_times(log), held_min(rate, max(1, round(persist_s / dt))))


def friction_cone_stream(
    log: EpisodeLog, persist_s: float = 0.02, min_force: float = 3.0
) -> Stream:
    """|F_xy| / F_z, 0 where F_z <= min_force [N], held over persist_s: the reflex's friction
    cone in batch form (`export.runtime.reflex`, the same ratio and persistence)."""
    dt = sample_period_s(log)
    f = log.stack(list(FORCE))
    fz = f[:, 2]
    loaded = fz > min_force
    ratio = np.zeros(fz.shape)
    ratio[loaded] = np.hypot(f[loaded, 0], f[loaded, 1]) / fz[loaded]
    return Stream(tick_times(log), held_min(ratio, max(1, round(persist_s / dt))))


LATERAL_VELOCITY = ("lin_vel.x", "lin_vel.y")  # the cone's motion part: in the force's frame


def cone_motion_stream(
    log: EpisodeLog, persist_s: float = 0.02, min_force: float = 3.0, min_speed: float = 0.01
) -> Stream:
    """The lateral force off the tool's lateral velocity over F_z (all of |F_xy| / F_z at
    speeds <= min_speed [m/s]; 0 where F_z <= min_force [N]), held over persist_s: the friction
    cone's motion part in batch form (`export.runtime.reflex.off_motion`, the same
    operations)."""
    dt = sample_period_s(log)
    f = log.stack(list(FORCE))
    v = log.stack(list(LATERAL_VELOCITY))
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]
    speed = np.hypot(v[:, 0], v[:, 1])
    moving = speed > min_speed
    off = np.hypot(fx, fy)
    ux = v[moving, 0] / speed[moving]
    uy = v[moving, 1] / speed[moving]
    fxm, fym = fx[moving], fy[moving]
    along = fxm * ux + fym * uy
    across = fym * ux - fxm * uy
    off[moving] = np.hypot(across, np.minimum(along, 0.0))
    loaded = fz > min_force
    out = np.zeros(fz.shape)
    out[loaded] = off[loaded] / fz[loaded]
    return Stream(tick_times(log), held_min(out, max(1, round(persist_s / dt))))


TORQUE_XY = ("torque.x", "torque.y")  # the cone's centre-of-pressure part: at the tool point


def cone_cop_stream(log: EpisodeLog, persist_s: float = 0.02, min_force: float = 3.0) -> Stream:
    """|m_xy| / F_z [m] (torque at the tool point; 0 where F_z <= min_force [N]), held over
    persist_s: where the centre of pressure is, the friction cone's CoP part in batch form
    (`export.runtime.reflex`, the same ratio)."""
    dt = sample_period_s(log)
    fz = np.asarray(log.columns["force.z"], dtype=np.float64)
    m = log.stack(list(TORQUE_XY))
    loaded = fz > min_force
    out = np.zeros(fz.shape)
    out[loaded] = np.hypot(m[loaded, 0], m[loaded, 1]) / fz[loaded]
    return Stream(tick_times(log), held_min(out, max(1, round(persist_s / dt))))


def residual_stream(
    log: EpisodeLog, smooth_s: float = 0.01, persist_s: float = 0.01
) -> Stream | None:
    """|F_z - target| statistic [N], or None when the episode has no target_force.z."""
    if TARGET not in log.columns:
        return None
    dt = sample_period_s(log)
    fz = causal_mean(
        np.asarray(log.columns["force.z"], dtype=np.float64), max(1, round(smooth_s / dt))
    )
    r = np.abs(fz - np.asarray(log.columns[TARGET], dtype=np.float64))
    return Stream(tick_times(log), held_min(r, max(1, round(persist_s / dt))))


def window_features(log: EpisodeLog, rate_hz: float, L: int) -> tuple[FloatArray, FloatArray]:
    """(tick_s (K,), features (K, 27)) over windows of L period-averaged samples at rate_hz.

    Features per channel of force (3) and velocity (6): window mean, std and last - first.
    """
    from export.runtime.detector import decimate

    period_ns = round(1e9 / rate_hz)
    t_ns = np.asarray(log.t_ns, dtype=np.int64)
    stamps, x = decimate(t_ns, log.stack([*FORCE, *VELOCITY]), period_ns)
    if stamps.shape[0] < L:
        return np.zeros(0), np.zeros((0, 3 * x.shape[1]))
    w = sliding_window_view(x, L, axis=0)  # (K, C, L)
    feats = np.concatenate([w.mean(axis=2), w.std(axis=2), w[:, :, -1] - w[:, :, 0]], axis=1)
    return (stamps[L - 1 :] - t_ns[0]) / 1e9, feats


@dataclass(frozen=True)
class Threshold:
    """A calibrated threshold on a statistic and how it was chosen."""

    value: float
    conformal_q: float
    alpha_guaranteed: float
    n_episodes: int

    def to_json(self) -> dict[str, Any]:
        """JSON form."""
        return {
            "threshold": self.value,
            "conformal_q": self.conformal_q,
            "alpha_guaranteed": self.alpha_guaranteed,
            "n_episodes": self.n_episodes,
        }


def calibrate_threshold(
    normal: Sequence[FloatArray], alpha: float, margin: float, floor: float = 1e-9
) -> Threshold:
    """Threshold on per-episode maxima of the statistic over normal episodes (module docstring)."""
    maxima = np.array([float(np.max(s, initial=0.0)) for s in normal])
    q, guaranteed = conformal_quantile(maxima, alpha)
    return Threshold(max(q * (1.0 + margin), floor), q, guaranteed, len(normal))


class IsolationForestBaseline:
    """IsolationForest on window features; statistic = held -score_samples minus its offset."""

    name = "isolation_forest"

    def __init__(self, persist_ticks: int = 3, max_train: int = 20000, seed: int = 0) -> None:
        self.persist_ticks = persist_ticks
        self.max_train = max_train
        self.seed = seed
        self._forest: Any = None
        self._offset = 0.0

    @staticmethod
    def available() -> bool:
        """True when scikit-learn is installed."""
        try:
            import sklearn  # noqa: F401
        except ImportError:
            return False
        return True

    def fit(self, normal_features: Sequence[FloatArray]) -> None:
        """Fit on (K_i, F) features of normal episodes (subsampled to max_train windows)."""
        from sklearn.ensemble import IsolationForest

        x = np.concatenate([f for f in normal_features if f.shape[0]], axis=0)
        rng = np.random.default_rng(self.seed)
        if x.shape[0] > self.max_train:
            x = x[rng.choice(x.shape[0], self.max_train, replace=False)]
        self._forest = IsolationForest(n_estimators=200, random_state=self.seed).fit(x)
        self._offset = float(np.min(-self._forest.score_samples(x)))

    def stream(self, tick_s: FloatArray, features: FloatArray) -> Stream:
        """The held statistic (K,) >= 0 at the feature ticks."""
        if self._forest is None:
            raise RuntimeError("IsolationForestBaseline.fit was not called")
        if features.shape[0] == 0:
            return Stream(tick_s, np.zeros(0))
        raw = np.maximum(-self._forest.score_samples(features) - self._offset, 0.0)
        return Stream(tick_s, held_min(np.asarray(raw, dtype=np.float64), self.persist_ticks))


def or_stream(parts: Sequence[Stream], thresholds: Sequence[float]) -> Stream:
    """max_i s_i / threshold_i over streams on the same ticks (an OR of their flags at 1)."""
    # Thresholds from calibrate_threshold are always > 0 (floored).
    s = np.max(np.stack([p.s / t for p, t in zip(parts, thresholds, strict=True)]), axis=0)
    return Stream(parts[0].tick_s, s)
