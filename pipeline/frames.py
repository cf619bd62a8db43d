"""Rotations and velocities from poses: quaternions (w, x, y, z), tool and world frames.

A pose is the tool's position in the world (m) and its orientation q_world_tool, so that a
vector in the tool frame maps to the world as v_world = R(q) v_tool.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]


def quat_normalize(q: F64) -> F64:
    """(N, 4) quaternions scaled to unit norm."""
    n = np.linalg.norm(q, axis=1, keepdims=True)
    return np.asarray(q / np.where(n > 0, n, 1.0), dtype=np.float64)


def quat_continuous(q: F64, previous: F64 | None = None) -> F64:
    """(N, 4) quaternions with signs flipped so that neighbours never point apart (q ~ -q).

    previous: the (4,) quaternion that came before q[0] (already continuous), for streaming.
    """
    if len(q) == 0:
        return q.copy()
    ref = np.vstack([q[:1] if previous is None else previous[None, :], q[:-1]])
    dots = np.einsum("ij,ij->i", q, ref)
    flips = np.cumprod(np.where(dots < 0, -1.0, 1.0))
    return np.asarray(q * flips[:, None], dtype=np.float64)


def quat_from_xyzw(q_xyzw: F64) -> F64:
    """(N, 4) quaternions (x, y, z, w), as ROS writes them, reordered to (w, x, y, z)."""
    return np.asarray(q_xyzw[:, [3, 0, 1, 2]], dtype=np.float64)


def quat_from_euler_xyz(rpy: F64) -> F64:
    """(N, 3) roll, pitch, yaw (rad; fixed axes x, y, z: R = Rz Ry Rx) as (N, 4) quaternions.

    Going through quaternions removes the ±π wrap of the angles before any differentiation.
    """
    hr, hp, hy = (rpy[:, i] / 2.0 for i in range(3))
    cr, sr, cp, sp, cy, sy = np.cos(hr), np.sin(hr), np.cos(hp), np.sin(hp), np.cos(hy), np.sin(hy)
    return np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=1,
    )


def quat_multiply(a: F64, b: F64) -> F64:
    """(N, 4) Hamilton products a ⊗ b of (N, 4) quaternions."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=1,
    )


def quat_conjugate(q: F64) -> F64:
    """(N, 4) conjugates (inverse rotations of unit quaternions)."""
    return np.asarray(q * np.array([1.0, -1.0, -1.0, -1.0]), dtype=np.float64)


def quat_to_matrix(q: F64) -> F64:
    """(N, 3, 3) rotation matrices R(q) of unit quaternions (N, 4)."""
    w, x, y, z = quat_normalize(q).T
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1),
        ],
        axis=1,
    )


def world_to_tool(v_world: F64, q_world_tool: F64) -> F64:
    """(N, 3) world-frame vectors expressed in the tool frame: R(q)ᵀ v."""
    R = quat_to_matrix(q_world_tool)
    return np.asarray(np.einsum("nji,nj->ni", R, v_world), dtype=np.float64)


def savgol_derivative(x: F64, window: int, order: int, dt_s: float) -> F64:
    """First derivative (n, k) of uniform samples x (n, k) by Savitzky-Golay smoothing.

    Interior samples use the centred least-squares polynomial of `order` over `window` samples;
    the first and last window // 2 samples use the polynomial fitted to the first or last
    window (scipy's mode="interp"). Numpy only: scipy.signal costs ~70 MB to import.
    """
    n, half = len(x), window // 2
    if n < window:
        raise ValueError(f"need at least {window} samples, got {n}")
    offsets = np.arange(-half, half + 1, dtype=np.float64)
    vander = np.vander(offsets, order + 1, increasing=True)  # (window, order + 1)
    pinv = np.linalg.pinv(vander)  # rows: polynomial coefficients from samples
    out = np.empty_like(x, dtype=np.float64)
    windows = np.lib.stride_tricks.sliding_window_view(x, window, axis=0)  # (n-w+1, k, w)
    out[half : n - half] = np.einsum("nkw,w->nk", windows, pinv[1]) / dt_s
    powers = np.arange(1, order + 1)
    for rows, block in ((slice(0, half), x[:window]), (slice(n - half, n), x[n - window :])):
        coef = pinv @ block  # (order + 1, k): polynomial in the sample offset from the centre
        pos = offsets[:half] if rows.start == 0 else offsets[-half:]
        deriv = (powers * pos[:, None] ** (powers - 1)) @ coef[1:]
        out[rows] = deriv / dt_s
    return out


def velocity_from_pose(
    pos_world: F64, q_world_tool: F64, dt_s: float, window: int, order: int
) -> tuple[F64, F64]:
    """Tool-frame (lin_vel (N, 3) m/s, ang_vel (N, 3) rad/s) from uniform poses.

    Savitzky-Golay derivatives (window samples, polynomial order) of the position and of the
    sign-continuous quaternion; ω_tool = 2 vec(q* ⊗ q̇) and v_tool = R(q)ᵀ ṗ.
    """
    q = quat_normalize(quat_continuous(q_world_tool))
    p_dot = savgol_derivative(pos_world, window, order, dt_s)
    q_dot = savgol_derivative(q, window, order, dt_s)
    omega = 2.0 * quat_multiply(quat_conjugate(q), np.asarray(q_dot, dtype=np.float64))[:, 1:]
    return world_to_tool(np.asarray(p_dot, dtype=np.float64), q), np.asarray(omega, np.float64)


__all__ = [
    "quat_conjugate",
    "quat_continuous",
    "quat_from_euler_xyz",
    "quat_from_xyzw",
    "quat_multiply",
    "quat_normalize",
    "quat_to_matrix",
    "savgol_derivative",
    "velocity_from_pose",
    "world_to_tool",
]
