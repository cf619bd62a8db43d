"""Precomputed references of an episode: the wiping path on the surface and the target force.

The wiping pattern (`sim_collect.wiping_pattern`) lives in the surface frame; the nominal surface
height h(x, y) lifts it into the world, z = h and dz/dt = dh/dx dx/dt. Arrays are indexed by the
pattern's step counter k (1 ms per step), which the runner holds still while the controller is in
ADAPTIVE mode, so the robot pauses its wiping while it is soft.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sim_collect.scene import TIMESTEP
from sim_collect.surfaces import CENTER_X, CENTER_Y, Surface
from sim_collect.wiping_pattern import WipingConfig, WipingPattern

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class TargetForce:
    """F(t) = mean - amplitude sin(2 pi t / period) [N] after a smooth ramp-in from 0 over settle_s.

    amplitude 0 gives the constant target; period defaults to one wiping loop.
    """

    mean: float = 10.0
    amplitude: float = 5.0
    period: float = 6.0


@dataclass(frozen=True)
class ReferenceTracks:
    """pos (N, 3) [m], vel (N, 3) [m/s] in the world; force (N,) [N], force_rate (N,) [N/s]."""

    pos: FloatArray
    vel: FloatArray
    force: FloatArray
    force_rate: FloatArray


def build_tracks(
    surface: Surface,
    pattern: WipingPattern,
    target: TargetForce,
    anchor: tuple[float, float],
    n_steps: int,
    settle_s: float,
) -> ReferenceTracks:
    """Path and target force for pattern steps 0..n_steps-1; the pattern starts at settle_s."""
    t = np.arange(n_steps) * TIMESTEP - settle_s
    p, v = pattern.sample(t)
    x = CENTER_X + anchor[0] + p[:, 0]
    y = CENTER_Y + anchor[1] + p[:, 1]
    z, gx = surface.height_and_slope(x)
    pos = np.stack([x, y, z], axis=1)
    vel = np.stack([v[:, 0], v[:, 1], gx * v[:, 0]], axis=1)
    w = 2.0 * math.pi / target.period
    tp = np.maximum(t, 0.0)
    force = target.mean - target.amplitude * np.sin(w * tp)
    rate = np.where(t > 0.0, -target.amplitude * w * np.cos(w * tp), 0.0)
    # Ramp in over the settle phase: smoothstep from 0 to the mean.
    u = np.clip((t + settle_s) / max(settle_s, 1e-9), 0.0, 1.0)
    ramp = u * u * (3.0 - 2.0 * u)
    d_ramp = np.where(t < 0.0, 6.0 * u * (1.0 - u) / max(settle_s, 1e-9), 0.0)
    rate = np.where(t < 0.0, target.mean * d_ramp, rate)
    force = np.where(t < 0.0, target.mean * ramp, force)
    return ReferenceTracks(pos, vel, force, rate)


def default_pattern(config: WipingConfig) -> WipingPattern:
    """The wiping pattern of `config` around the origin of the surface frame."""
    return WipingPattern(config, anchor=(0.0, 0.0))
