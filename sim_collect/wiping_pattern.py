"""The wiping motion: a closed pattern learned as a VMP, repeated around a movable anchor.

Everything is in the surface frame: x and y tangential to the surface [m], z along its normal
(the pattern's z is always 0; the controller adds the force loop along z). One loop of the
pattern lasts `period` seconds; the controller uses it as T of the target force
F(t) = 10 - 5 sin(2 pi t / T).

Shapes (bounding box width_m along x by length_m along y, centred on the anchor):
- "circles": n_strokes circles of radius circle_radius_m whose centre travels once around an
  ellipse, x = (W/2 - r) cos(2 pi s) + r cos(2 pi n s), y = (L/2 - r) sin(2 pi s) + r sin(2 pi n s).
- "zigzag": n_strokes back-and-forth strokes across x while y sweeps up and back,
  x = (W/2) asin(k sin(2 pi n s)) / asin(k), y = -(L/2) cos(2 pi s); k = zigzag_sharpness in (0, 1)
  straightens the strokes (k -> 1 is a triangle wave), turns stay smooth.
with s = t / period. The demonstration is sampled at demo_rate_hz and learned by `VMP.fit` with
the start velocity and acceleration imposed at both ends, so consecutive loops join with
continuous position, velocity and acceleration (to rounding).

Per call (1 kHz) the pattern interpolates a 1 ms table of that VMP's position and velocity (cubic
Hermite in plain floats: C1, within 1e-9 m of the VMP, its acceleration piecewise linear with
steps of order 1e-6 m/s^2 at the nodes): a few us per call against about 10 us for evaluating
the VMP itself (tests/bench/bench_vmp.py).

Anchor moves follow a quintic from the anchor's current position, velocity and acceleration to
rest at the new anchor, so position, velocity and acceleration stay continuous even when a move
interrupts another.

Start: for t < 0 the pattern holds its start point at rest. With ramp_in_s = R > 0 the pattern
time is warped, tau(t) = R (u^3 - u^4 / 2) with u = t / R for t < R, and tau = t - R / 2 after,
so the speed rises smoothly from 0 (the loops are then shifted by R / 2 against t).

API:
    pattern = WipingPattern(WipingConfig(shape="circles", period_s=10.0), anchor=(0.0, 0.0))
    pos, vel = pattern.evaluate(t)        # t float [s] -> (3,) [m], (3,) [m/s], surface frame
    acc = pattern.acceleration(t)         # (3,) [m/s^2]
    pos, vel = pattern.sample(t)          # t (M,) -> (M, 3), (M, 3) (precomputed tracks)
    pattern.move_anchor(new_anchor (2,), t_now, duration)   # smooth move starting at t_now
    pattern.anchor_at(t) -> (pos (2,), vel (2,)); pattern.period; pattern.phase(t) in [0, 1)
    pattern.vmp (the learned VMP over one loop, 2-D); pattern.demonstration() -> (t, y (N, 2))
    pattern.config; demonstration_curve(config, t) -> (pos, vel, acc), each (M, 2)

The pattern is stateful only through its anchor moves; build one per episode.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sim_collect.vmp import VMP, MotionError

FloatArray = NDArray[np.float64]

# Quintic rest-to-rest boundary matrix on s in [0, 1] for the coefficients of s^3, s^4, s^5.
_QUINTIC = np.array([[1.0, 1.0, 1.0], [3.0, 4.0, 5.0], [6.0, 12.0, 20.0]])
# Step of the table the hot path interpolates [s]; cubic Hermite error ~ dt^4 |d4y/dt4| / 384.
_TABLE_DT = 1e-3


@dataclass(frozen=True)
class WipingConfig:
    """Shape and timing of the wiping pattern (lengths in m, times in s)."""

    shape: Literal["circles", "zigzag"] = "circles"
    width_m: float = 0.2
    length_m: float = 0.3
    period_s: float = 10.0
    n_strokes: int = 4
    circle_radius_m: float = 0.05
    zigzag_sharpness: float = 0.8
    n_kernels: int | None = None  # default 12 per stroke + 8
    demo_rate_hz: float = 200.0
    ramp_in_s: float = 0.0

    def __post_init__(self) -> None:
        """Reject impossible settings with a message naming the field."""
        if self.shape not in ("circles", "zigzag"):
            raise MotionError(f"WipingConfig.shape must be circles or zigzag, got {self.shape!r}")
        for name in ("width_m", "length_m", "period_s", "demo_rate_hz"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise MotionError(f"WipingConfig.{name} must be > 0, got {value}")
        if self.n_strokes < 1:
            raise MotionError(f"WipingConfig.n_strokes must be >= 1, got {self.n_strokes}")
        r = self.circle_radius_m
        r_max = min(self.width_m, self.length_m) / 2
        if self.shape == "circles" and not (0.0 < r <= r_max):
            raise MotionError(
                f"WipingConfig.circle_radius_m must be in (0, {r_max}]"
                f" for a {self.width_m} x {self.length_m} m pattern, got {r}"
            )
        if not (0.0 < self.zigzag_sharpness < 1.0):
            raise MotionError(
                f"WipingConfig.zigzag_sharpness must be in (0, 1), got {self.zigzag_sharpness}"
            )
        if self.n_kernels is not None and self.n_kernels < 4:
            raise MotionError(f"WipingConfig.n_kernels must be >= 4, got {self.n_kernels}")
        if not (math.isfinite(self.ramp_in_s) and self.ramp_in_s >= 0.0):
            raise MotionError(f"WipingConfig.ramp_in_s must be >= 0, got {self.ramp_in_s}")
        if self.period_s * self.demo_rate_hz < 8 * self.kernels:
            raise MotionError(
                "WipingConfig.demo_rate_hz is too low: the demonstration needs at least "
                f"{8 * self.kernels} samples per loop for {self.kernels} kernels"
            )

    @property
    def kernels(self) -> int:
        """Number of VMP kernels used for one loop."""
        return self.n_kernels if self.n_kernels is not None else 12 * self.n_strokes + 8


@dataclass(frozen=True)
class _AnchorMove:
    """A quintic anchor move over [t0, t0 + duration] to rest at p1 = (x, y) [m].

    Position along x is sum_i cx[i] s^i with s = (t - t0) / duration (cy along y); plain floats
    because the controller evaluates it at 1 kHz.
    """

    t0: float
    duration: float
    cx: tuple[float, ...]
    cy: tuple[float, ...]
    p1: tuple[float, float]


def demonstration_curve(
    config: WipingConfig, t: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The generated demonstration at t (M,) [s]: position (M, 2) [m], velocity (M, 2) [m/s],
    acceleration (M, 2) [m/s^2]."""
    omega = 2.0 * math.pi / config.period_s
    th = omega * t
    n = config.n_strokes
    half_w, half_l = config.width_m / 2, config.length_m / 2
    if config.shape == "circles":
        r = config.circle_radius_m
        a, b = half_w - r, half_l - r
        c1, s1, cn, sn = np.cos(th), np.sin(th), np.cos(n * th), np.sin(n * th)
        pos = np.stack([a * c1 + r * cn, b * s1 + r * sn], axis=1)
        vel = omega * np.stack([-a * s1 - r * n * sn, b * c1 + r * n * cn], axis=1)
        acc = -omega * omega * np.stack([a * c1 + r * n * n * cn, b * s1 + r * n * n * sn], axis=1)
        return pos, vel, acc
    k = config.zigzag_sharpness
    scale = half_w / math.asin(k)
    phi = n * th
    sin_n, cos_n = np.sin(phi), np.cos(phi)
    q = np.sqrt(1.0 - (k * sin_n) ** 2)
    x = scale * np.arcsin(k * sin_n)
    dx = scale * k * n * omega * cos_n / q
    ddx = scale * k * (n * omega) ** 2 * sin_n * (k * k - 1.0) / q**3
    pos = np.stack([x, -half_l * np.cos(th)], axis=1)
    vel = np.stack([dx, half_l * omega * np.sin(th)], axis=1)
    acc = np.stack([ddx, half_l * omega * omega * np.cos(th)], axis=1)
    return pos, vel, acc


class WipingPattern:
    """A periodic wiping motion around a movable anchor; see the module docstring."""

    __slots__ = (
        "_anchor0",
        "_config",
        "_demo",
        "_move_t0",
        "_moves",
        "_n_table",
        "_period",
        "_px",
        "_py",
        "_table_dt",
        "_vmp",
        "_vx",
        "_vy",
    )

    def __init__(self, config: WipingConfig | None = None, anchor: ArrayLike = (0.0, 0.0)) -> None:
        """Learn the pattern (a VMP fit and its table, a few ms) and place it at anchor (2,) [m]."""
        self._config = config if config is not None else WipingConfig()
        cfg = self._config
        self._period = cfg.period_s
        n = round(cfg.period_s * cfg.demo_rate_hz) + 1
        t = np.linspace(0.0, cfg.period_s, n)
        y, v, a = demonstration_curve(cfg, t)
        self._demo = (t, y)
        self._vmp = VMP.fit(
            t, y, cfg.kernels, end_velocities=(v[0], v[0]), end_accelerations=(a[0], a[0])
        )
        # The hot path interpolates a table of the VMP's position and velocity (cubic Hermite,
        # exact at the nodes, C1 between them) in plain floats: a few us instead of ~10-15 us.
        n_table = max(round(cfg.period_s / _TABLE_DT), 16)
        self._n_table = n_table
        self._table_dt = cfg.period_s / n_table
        pos, vel = self._vmp.evaluate(np.linspace(0.0, cfg.period_s, n_table + 1))
        self._px, self._py = pos[:, 0].tolist(), pos[:, 1].tolist()
        self._vx, self._vy = vel[:, 0].tolist(), vel[:, 1].tolist()
        self._anchor0 = tuple(_anchor_array(anchor).tolist())
        self._moves: list[_AnchorMove] = []
        self._move_t0: list[float] = []

    # ------------------------------------------------------------------ evaluation

    def evaluate(self, t: float) -> tuple[FloatArray, FloatArray]:
        """Target position (3,) [m] and velocity (3,) [m/s] at t [s], surface frame, z = 0."""
        tau, rate = self._pattern_time(t)
        px, py, vx, vy = self._loop_state(tau)
        ax, ay, avx, avy = self._anchor_state(t)[:4]
        pos = np.array([ax + px, ay + py, 0.0])
        vel = np.array([avx + vx * rate, avy + vy * rate, 0.0])
        return pos, vel

    def acceleration(self, t: float) -> FloatArray:
        """Target acceleration (3,) [m/s^2] at t [s], surface frame (for a_d feed-forward)."""
        tau, rate = self._pattern_time(t)
        ramp = self._config.ramp_in_s
        rate_dot = 6.0 * (t / ramp) * (1.0 - t / ramp) / ramp if 0.0 <= t < ramp else 0.0
        _, _, vx, vy = self._loop_state(tau)
        lax, lay = self._loop_acceleration(tau)
        aax, aay = self._anchor_state(t)[4:]
        r2 = rate * rate
        return np.array([aax + lax * r2 + vx * rate_dot, aay + lay * r2 + vy * rate_dot, 0.0])

    def sample(self, t: ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Vectorised `evaluate`: t (M,) [s] -> position (M, 3) [m], velocity (M, 3) [m/s]."""
        t_arr = np.asarray(t, dtype=np.float64)
        if t_arr.ndim != 1:
            raise MotionError(f"WipingPattern.sample: t must have shape (M,), got {t_arr.shape}")
        if not np.all(np.isfinite(t_arr)):
            raise MotionError("WipingPattern.sample: times must be finite (found nan or inf)")
        ramp = self._config.ramp_in_s
        u = np.clip(t_arr / ramp, 0.0, 1.0) if ramp > 0.0 else np.ones_like(t_arr)
        tau = np.where(t_arr >= ramp, t_arr - 0.5 * ramp, ramp * (u**3 - 0.5 * u**4))
        rate = np.where(t_arr >= ramp, 1.0, 3.0 * u * u - 2.0 * u**3)
        tau = np.where(t_arr < 0.0, 0.0, tau)
        rate = np.where(t_arr < 0.0, 0.0, rate)
        # Table segment and cubic Hermite weights, as in _loop_state.
        h = self._table_dt
        seg = np.mod(tau, self._period) / h
        i = np.minimum(seg.astype(np.int64), self._n_table - 1)
        w = (seg - i)[:, None]
        wm = 1.0 - w
        h00, h01 = (1.0 + 2.0 * w) * wm * wm, w * w * (3.0 - 2.0 * w)
        h10, h11 = w * wm * wm * h, -w * w * wm * h
        d0, d10, d11 = 6.0 * w * wm / h, wm * (1.0 - 3.0 * w), w * (3.0 * w - 2.0)
        p_tab = np.stack([self._px, self._py], axis=1)
        v_tab = np.stack([self._vx, self._vy], axis=1)
        p0, p1, v0, v1 = p_tab[i], p_tab[i + 1], v_tab[i], v_tab[i + 1]
        pos = np.zeros((t_arr.size, 3))
        vel = np.zeros((t_arr.size, 3))
        pos[:, :2] = h00 * p0 + h10 * v0 + h01 * p1 + h11 * v1
        vel[:, :2] = (d0 * (p1 - p0) + d10 * v0 + d11 * v1) * rate[:, None]
        a_pos, a_vel = self._anchor_sample(t_arr)
        pos[:, :2] += a_pos
        vel[:, :2] += a_vel
        return pos, vel

    def _anchor_sample(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Anchor position and velocity (M, 2) at times t (M,) [s]."""
        pos = np.tile(np.asarray(self._anchor0), (t.size, 1))
        vel = np.zeros((t.size, 2))
        starts = [*self._move_t0, math.inf]
        for k, move in enumerate(self._moves):
            mask = (t >= starts[k]) & (t < starts[k + 1])
            if not np.any(mask):
                continue
            s = np.minimum((t[mask] - move.t0) / move.duration, 1.0)[:, None]
            c = np.stack([move.cx, move.cy], axis=1)  # (6, 2)
            powers = s ** np.arange(6)  # (m, 6)
            pos[mask] = powers @ c
            vel[mask] = (powers[:, :5] * np.arange(1, 6)) @ c[1:] / move.duration
        return pos, vel

    def phase(self, t: float) -> float:
        """Fraction [0, 1) of the current loop at t [s] (0 at the loop's start point)."""
        tau, _ = self._pattern_time(t)
        return (tau % self._period) / self._period

    def anchor_at(self, t: float) -> tuple[FloatArray, FloatArray]:
        """Anchor position (2,) [m] and velocity (2,) [m/s] at t [s]."""
        px, py, vx, vy, _, _ = self._anchor_state(t)
        return np.array([px, py]), np.array([vx, vy])

    # ------------------------------------------------------------------ anchor

    def move_anchor(self, new_anchor: ArrayLike, t_now: float, duration: float) -> None:
        """Move the anchor to new_anchor (2,) [m] over [t_now, t_now + duration] [s], smoothly.

        Starts from the anchor's state at t_now (it may be mid-move) and ends at rest; t_now must
        not precede the start of the previous move.
        """
        target = _anchor_array(new_anchor)
        if not (math.isfinite(duration) and duration > 0.0):
            raise MotionError(f"move_anchor: duration must be > 0 s, got {duration}")
        if not math.isfinite(t_now):
            raise MotionError(f"move_anchor: t_now must be finite, got {t_now}")
        if self._move_t0 and t_now < self._move_t0[-1]:
            raise MotionError(
                f"move_anchor: t_now={t_now} s precedes the previous move at {self._move_t0[-1]} s"
            )
        state = np.array(self._anchor_state(t_now)).reshape(3, 2)
        p0, v0, a0 = state[0], state[1], state[2]
        d = duration
        c1, c2 = v0 * d, 0.5 * a0 * d * d
        rhs = np.stack([target - p0 - c1 - c2, -c1 - 2.0 * c2, -2.0 * c2])
        c345 = np.linalg.solve(_QUINTIC, rhs)
        coeffs = np.vstack([p0, c1, c2, c345])
        self._moves.append(
            _AnchorMove(
                t_now,
                d,
                tuple(coeffs[:, 0].tolist()),
                tuple(coeffs[:, 1].tolist()),
                (float(target[0]), float(target[1])),
            )
        )
        self._move_t0.append(t_now)

    # ------------------------------------------------------------------ internals

    def _pattern_time(self, t: float) -> tuple[float, float]:
        """Pattern time tau [s] and its rate d tau / dt at t [s] (start hold and ramp-in)."""
        if t < 0.0:
            return 0.0, 0.0
        if not t < math.inf:  # nan or inf: never a silent nan target
            raise MotionError(f"WipingPattern: time must be finite, got {t}")
        ramp = self._config.ramp_in_s
        if t >= ramp:
            return t - 0.5 * ramp, 1.0
        u = t / ramp
        return ramp * (u**3 - 0.5 * u**4), 3.0 * u * u - 2.0 * u**3

    def _segment(self, tau: float) -> tuple[int, float, float]:
        """Table segment index i, position u in [0, 1] and step h [s] for pattern time tau."""
        h = self._table_dt
        s = (tau % self._period) / h
        i = min(int(s), self._n_table - 1)
        return i, s - i, h

    def _loop_state(self, tau: float) -> tuple[float, float, float, float]:
        """Loop position (x, y) [m] and velocity (x, y) [m/s] at pattern time tau [s]."""
        i, u, h = self._segment(tau)
        j = i + 1
        u2 = u * u
        um = 1.0 - u
        um2 = um * um
        h00, h01 = (1.0 + 2.0 * u) * um2, u2 * (3.0 - 2.0 * u)
        h10, h11 = u * um2 * h, -u2 * um * h
        d0 = 6.0 * u * um / h  # d h01 / dt = -d h00 / dt
        d10, d11 = um * (1.0 - 3.0 * u), u * (3.0 * u - 2.0)
        px, py, vx, vy = self._px, self._py, self._vx, self._vy
        return (
            h00 * px[i] + h10 * vx[i] + h01 * px[j] + h11 * vx[j],
            h00 * py[i] + h10 * vy[i] + h01 * py[j] + h11 * vy[j],
            d0 * (px[j] - px[i]) + d10 * vx[i] + d11 * vx[j],
            d0 * (py[j] - py[i]) + d10 * vy[i] + d11 * vy[j],
        )

    def _loop_acceleration(self, tau: float) -> tuple[float, float]:
        """Loop acceleration (x, y) [m/s^2]: second derivative of the table's interpolant."""
        i, u, h = self._segment(tau)
        j = i + 1
        dd0 = (6.0 - 12.0 * u) / (h * h)
        dd10, dd11 = (6.0 * u - 4.0) / h, (6.0 * u - 2.0) / h
        px, py, vx, vy = self._px, self._py, self._vx, self._vy
        return (
            dd0 * (px[j] - px[i]) + dd10 * vx[i] + dd11 * vx[j],
            dd0 * (py[j] - py[i]) + dd10 * vy[i] + dd11 * vy[j],
        )

    def _anchor_state(self, t: float) -> tuple[float, float, float, float, float, float]:
        """Anchor position, velocity and acceleration at t: (px, py, vx, vy, ax, ay) in SI."""
        moves = self._moves
        if not moves or t < self._move_t0[0]:
            return (*self._anchor0, 0.0, 0.0, 0.0, 0.0)
        if t >= self._move_t0[-1]:
            move = moves[-1]
        else:
            move = moves[bisect.bisect_right(self._move_t0, t) - 1]
        d = move.duration
        s = (t - move.t0) / d
        if s >= 1.0:
            return (*move.p1, 0.0, 0.0, 0.0, 0.0)
        out: list[float] = []
        for c in (move.cx, move.cy):
            out.append(c[0] + s * (c[1] + s * (c[2] + s * (c[3] + s * (c[4] + s * c[5])))))
            out.append((c[1] + s * (2 * c[2] + s * (3 * c[3] + s * (4 * c[4] + s * 5 * c[5])))) / d)
            out.append((2 * c[2] + s * (6 * c[3] + s * (12 * c[4] + s * 20 * c[5]))) / (d * d))
        return out[0], out[3], out[1], out[4], out[2], out[5]

    # ------------------------------------------------------------------ properties

    @property
    def period(self) -> float:
        """Duration of one loop [s] (T of the target force)."""
        return self._period

    @property
    def config(self) -> WipingConfig:
        """The configuration the pattern was built from."""
        return self._config

    @property
    def vmp(self) -> VMP:
        """The learned primitive for one loop (2-D, t in [0, period])."""
        return self._vmp

    def demonstration(self) -> tuple[FloatArray, FloatArray]:
        """The generated demonstration: t (N,) [s] over one loop, position (N, 2) [m] (copies)."""
        return self._demo[0].copy(), self._demo[1].copy()


def _anchor_array(anchor: ArrayLike) -> FloatArray:
    """Validate an anchor: (2,) or (3,) with z = 0 [m], finite."""
    a = np.asarray(anchor, dtype=np.float64)
    if a.shape == (3,):
        if a[2] != 0.0:
            raise MotionError(f"anchor must lie on the surface plane (z = 0), got z = {a[2]}")
        a = a[:2]
    if a.shape != (2,) or not np.all(np.isfinite(a)):
        raise MotionError(f"anchor must be a finite (2,) array [m], got {np.asarray(anchor)}")
    return a.copy()
