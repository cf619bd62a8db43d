"""Synthetic wiping episodes whose force is a known function of tool velocity, plus anomalies.

Tool velocity (tool frame) is a smooth random wiping-like signal: a circular stroke of random
radius and period plus a few slow random sinusoids on every axis, so all six inputs vary. The
force is `true_force(velocity)` plus Gaussian noise of std `FORCE_NOISE_STD` (N), the torque
`true_torque(force)` plus noise of std `TORQUE_NOISE_STD` (N*m). Injected anomalies change the
force before the noise is added and are recorded as events with exact sample bounds:

- "force_step": force.z += magnitude (default 8 N) for duration (default 1 s)
- "spike": force.z += magnitude (default 30 N) for duration (default 20 ms)
- "drift": force.z += magnitude * (t - start) / duration, a ramp (default 6 N over 2 s)
- "contact_loss": the whole wrench is 0 (noise only) for duration (default 0.5 s)

Everything is deterministic per seed. Pose (world) is integrated from the tool-frame velocity.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from forcewatch.base.errors import ForcewatchError
from pipeline.episode import EpisodeLog, Event
from pipeline.schema import FORCE_NAMES, TORQUE_NAMES, VELOCITY_NAMES

GENERATOR_VERSION = "1"
DEFAULT_START_NS = 1_700_000_000_000_000_000  # 2023-11-14, a realistic unix stamp
NORMAL_FORCE = 10.0  # N, force.z at rest
NORMAL_DAMPING = 200.0  # N per m/s of lin_vel.z (pressing into the surface raises force.z)
FRICTION_MU = 0.3  # tangential force = -mu * normal force * tanh(v / FRICTION_V0)
FRICTION_V0 = 0.02  # m/s
LEVER_ARM_Z = 0.05  # m, contact point below the F/T sensor along tool z
SPIN_DAMPING = 0.5  # N*m per rad/s of ang_vel.z
FORCE_NOISE_STD = 0.2  # N
TORQUE_NOISE_STD = 0.01  # N*m
ANOMALY_KINDS: tuple[str, ...] = ("force_step", "spike", "drift", "contact_loss")
# kind -> (default duration [s], default magnitude [N])
ANOMALY_DEFAULTS: dict[str, tuple[float, float]] = {
    "force_step": (1.0, 8.0),
    "spike": (0.02, 30.0),
    "drift": (2.0, 6.0),
    "contact_loss": (0.5, 0.0),
}
POSE_START: tuple[float, ...] = (0.5, 0.0, 0.1, 0.0, 1.0, 0.0, 0.0)  # pos xyz, quat wxyz


class SyntheticError(ForcewatchError):
    """A synthetic episode cannot be made with the requested settings."""


@dataclass(frozen=True)
class Anomaly:
    """An anomaly to inject: kind (see ANOMALY_KINDS), start and duration [s], magnitude [N]."""

    kind: str
    start_s: float
    duration_s: float | None = None
    magnitude: float | None = None


def true_force(velocity: NDArray[np.float64]) -> NDArray[np.float64]:
    """Noise-free force (N, 3) [N, tool frame] for tool velocity (N, 6) [m/s, rad/s].

    force.z = 10 - 200 * lin_vel.z; force.x/y = -0.3 * force.z * tanh(lin_vel.x/y / 0.02).
    """
    v = np.asarray(velocity, dtype=np.float64)
    fz = NORMAL_FORCE - NORMAL_DAMPING * v[:, 2]
    fx = -FRICTION_MU * fz * np.tanh(v[:, 0] / FRICTION_V0)
    fy = -FRICTION_MU * fz * np.tanh(v[:, 1] / FRICTION_V0)
    return np.stack([fx, fy, fz], axis=1)


def true_torque(force: NDArray[np.float64], velocity: NDArray[np.float64]) -> NDArray[np.float64]:
    """Noise-free torque (N, 3) [N*m] at the sensor: lever arm x force plus spin friction."""
    f = np.asarray(force, dtype=np.float64)
    v = np.asarray(velocity, dtype=np.float64)
    # r = (0, 0, -LEVER_ARM_Z): r x f = (LEVER_ARM_Z * f_y, -LEVER_ARM_Z * f_x, 0)
    contact = (f[:, 2] > 0.5 * NORMAL_FORCE).astype(np.float64)
    return np.stack(
        [LEVER_ARM_Z * f[:, 1], -LEVER_ARM_Z * f[:, 0], -SPIN_DAMPING * v[:, 5] * contact], axis=1
    )


def wiping_velocity(seed: int, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
    """Smooth tool velocity (N, 6) [m/s, rad/s] at times t_s (N,) [s]; deterministic per seed."""
    rng = np.random.default_rng([seed, 0])
    radius = rng.uniform(0.03, 0.08)  # m
    omega = 2 * np.pi / rng.uniform(2.0, 4.0)  # rad/s of the wiping loop
    phase = rng.uniform(0, 2 * np.pi)
    out = np.zeros((t_s.shape[0], 6), dtype=np.float64)
    out[:, 0] = radius * omega * np.cos(omega * t_s + phase)
    out[:, 1] = radius * omega * np.sin(omega * t_s + phase)
    amplitudes = (0.02, 0.02, 0.004, 0.05, 0.05, 0.15)
    for axis, amp in enumerate(amplitudes):
        for _ in range(3):
            freq = rng.uniform(0.05, 1.0)  # Hz
            out[:, axis] += (
                amp
                / 3
                * rng.uniform(0.5, 1.0)
                * np.sin(2 * np.pi * freq * t_s + rng.uniform(0, 2 * np.pi))
            )
    return out


def integrate_pose(
    velocity: NDArray[np.float64], dt_s: float, start: Sequence[float] = POSE_START
) -> NDArray[np.float64]:
    """World pose (N, 7): pos xyz [m], quat wxyz, from tool-frame velocity (N, 6) by Euler."""
    n = velocity.shape[0]
    out = np.empty((n, 7), dtype=np.float64)
    px, py, pz, qw, qx, qy, qz = (float(x) for x in start)
    vel = velocity.tolist()
    for i in range(n):
        out[i] = (px, py, pz, qw, qx, qy, qz)
        vx, vy, vz, wx, wy, wz = vel[i]
        # world velocity = R(q) v_tool
        r00 = 1 - 2 * (qy * qy + qz * qz)
        r01 = 2 * (qx * qy - qw * qz)
        r02 = 2 * (qx * qz + qw * qy)
        r10 = 2 * (qx * qy + qw * qz)
        r11 = 1 - 2 * (qx * qx + qz * qz)
        r12 = 2 * (qy * qz - qw * qx)
        r20 = 2 * (qx * qz - qw * qy)
        r21 = 2 * (qy * qz + qw * qx)
        r22 = 1 - 2 * (qx * qx + qy * qy)
        px += (r00 * vx + r01 * vy + r02 * vz) * dt_s
        py += (r10 * vx + r11 * vy + r12 * vz) * dt_s
        pz += (r20 * vx + r21 * vy + r22 * vz) * dt_s
        # q <- q * exp(w dt / 2), body-frame angular velocity
        angle = math.sqrt(wx * wx + wy * wy + wz * wz) * dt_s
        if angle > 0:
            s = math.sin(angle / 2) / (angle / dt_s)
            dw, dx, dy, dz = math.cos(angle / 2), wx * s, wy * s, wz * s
            qw, qx, qy, qz = (
                qw * dw - qx * dx - qy * dy - qz * dz,
                qw * dx + qx * dw + qy * dz - qz * dy,
                qw * dy - qx * dz + qy * dw + qz * dx,
                qw * dz + qx * dy - qy * dx + qz * dw,
            )
            norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            qw, qx, qy, qz = qw / norm, qx / norm, qy / norm, qz / norm
    return out


def _place(
    anomalies: Sequence[Anomaly | str], duration_s: float, rng: np.random.Generator
) -> list[Anomaly]:
    """Place kinds without a time in order over [1 s, duration - 1 s], 0.2 s apart or more."""
    loose = [a for a in anomalies if isinstance(a, str)]
    placed = [a for a in anomalies if isinstance(a, Anomaly)]
    if loose:
        for kind in loose:
            if kind not in ANOMALY_DEFAULTS:
                raise SyntheticError(
                    f"unknown anomaly kind {kind!r} (have: {', '.join(ANOMALY_KINDS)})"
                )
        durations = [ANOMALY_DEFAULTS[kind][0] for kind in loose]
        slack = (duration_s - 2.0) - sum(d + 0.2 for d in durations)
        if slack < 0:
            need = 2.0 + sum(d + 0.2 for d in durations)
            raise SyntheticError(
                f"episode of {duration_s} s is too short for {len(loose)} anomalies "
                f"(needs {need:.2f} s)"
            )
        gaps = slack * rng.dirichlet(np.ones(len(loose) + 1))
        start = 1.0 + 0.1
        for kind, dur, gap in zip(loose, durations, gaps, strict=False):
            start += float(gap)
            placed.append(Anomaly(kind, round(start, 3)))
            start += dur + 0.2
    return sorted(placed, key=lambda a: a.start_s)


def make_episode(
    seed: int,
    duration_s: float = 10.0,
    rate_hz: float = 1000.0,
    anomalies: Sequence[Anomaly | str] = (),
    *,
    start_ns: int = DEFAULT_START_NS,
    t0_s: float = 0.0,
    pose_start: Sequence[float] = POSE_START,
) -> EpisodeLog:
    """A synthetic episode of round(duration_s * rate_hz) samples, deterministic per seed.

    anomalies: kinds (placed automatically, one per slot) or `Anomaly` with explicit times [s
    from the episode start]. t0_s shifts the velocity signal's clock and pose_start sets the
    initial pose, so consecutive calls with start_ns/t0_s advanced give one continuous motion.
    """
    n = round(duration_s * rate_hz)
    if n < 1:
        raise SyntheticError(f"duration {duration_s} s at {rate_hz} Hz gives no samples")
    rel_ns = np.round(np.arange(n, dtype=np.float64) * (1e9 / rate_hz)).astype(np.int64)
    t_ns = np.int64(start_ns) + rel_ns
    t_s = rel_ns / 1e9
    velocity = wiping_velocity(seed, t_s + t0_s)
    force = true_force(velocity)
    rng = np.random.default_rng([seed, 1, round(t0_s * 1e6)])
    events: list[Event] = []
    for a in _place(anomalies, duration_s, rng):
        if a.kind not in ANOMALY_DEFAULTS:
            raise SyntheticError(
                f"unknown anomaly kind {a.kind!r} (have: {', '.join(ANOMALY_KINDS)})"
            )
        dur, mag = ANOMALY_DEFAULTS[a.kind]
        dur = a.duration_s if a.duration_s is not None else dur
        mag = a.magnitude if a.magnitude is not None else mag
        i0 = int(np.searchsorted(t_s, a.start_s - 0.5 / rate_hz))
        i1 = min(int(np.searchsorted(t_s, a.start_s + dur - 0.5 / rate_hz)), n)
        if i0 >= n or i1 <= i0:
            raise SyntheticError(
                f"anomaly {a.kind} at {a.start_s} s for {dur} s lies outside "
                f"the {duration_s} s episode"
            )
        if a.kind == "force_step" or a.kind == "spike":
            force[i0:i1, 2] += mag
        elif a.kind == "drift":
            force[i0:i1, 2] += mag * (t_s[i0:i1] - t_s[i0]) / dur
        else:  # contact_loss
            force[i0:i1] = 0.0
        end_ns = int(t_ns[i1]) if i1 < n else int(t_ns[-1]) + 1
        events.append(Event(a.kind, int(t_ns[i0]), end_ns))
    torque = true_torque(force, velocity)
    force = force + rng.normal(0.0, FORCE_NOISE_STD, size=force.shape)
    torque = torque + rng.normal(0.0, TORQUE_NOISE_STD, size=torque.shape)
    pose = integrate_pose(velocity, 1.0 / rate_hz, pose_start)

    columns: dict[str, NDArray[np.float64]] = {}
    for j, name in enumerate(FORCE_NAMES):
        columns[name] = force[:, j]
    for j, name in enumerate(TORQUE_NAMES):
        columns[name] = torque[:, j]
    for j, name in enumerate(VELOCITY_NAMES):
        columns[name] = velocity[:, j]
    for j, name in enumerate(("pos.x", "pos.y", "pos.z", "quat.w", "quat.x", "quat.y", "quat.z")):
        columns[name] = pose[:, j]
    columns["target_force.z"] = np.full(n, NORMAL_FORCE)
    # The tool pressed 4 mm below its reference path, as in the simulated cell.
    columns["height_over_path"] = np.full(n, -0.004)
    columns["stiffness_scale"] = np.ones(n)
    columns["mode"] = np.zeros(n)
    metadata = {
        "scenario": "synthetic",
        "seed": int(seed),
        "surface": "synthetic_plane",
        "gains": {},
        "versions": {"forcewatch_synthetic": GENERATOR_VERSION},
        "rate_hz": float(rate_hz),
        "noise": {"force_std": FORCE_NOISE_STD, "torque_std": TORQUE_NOISE_STD},
        "anomalies": [e.to_json() for e in events],
    }
    return EpisodeLog(t_ns=t_ns, columns=columns, events=events, metadata=metadata)


__all__ = [
    "ANOMALY_KINDS",
    "FORCE_NOISE_STD",
    "TORQUE_NOISE_STD",
    "Anomaly",
    "SyntheticError",
    "integrate_pose",
    "make_episode",
    "true_force",
    "true_torque",
    "wiping_velocity",
]
