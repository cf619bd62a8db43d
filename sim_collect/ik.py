"""Inverse kinematics for the start posture: damped least squares on the tool site."""

from __future__ import annotations

import math

import mujoco
import numpy as np
from numpy.linalg import _umath_linalg
from numpy.typing import NDArray

from sim_collect.errors import SimulationError
from sim_collect.scene import JOINT_LOWER, JOINT_UPPER, N_JOINTS, Q_POSTURE

FloatArray = NDArray[np.float64]
_solve1 = _umath_linalg.solve1  # (m, m), (m,) -> (m,): what np.linalg.solve calls for 1-D b


def tool_rotation(axis: FloatArray, yaw_hint: FloatArray) -> FloatArray:
    """(3, 3) rotation whose z column is `axis` (3,) and whose x column is nearest `yaw_hint`."""
    z = axis / np.linalg.norm(axis)
    x = yaw_hint - (yaw_hint @ z) * z
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def solve_ik(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    pos: FloatArray,
    rot: FloatArray,
    q_start: FloatArray = Q_POSTURE,
    iterations: int = 300,
    tol: float = 1e-5,
) -> FloatArray:
    """Arm joint angles (7,) placing site `tool` at pos (3,) [m] with orientation rot (3, 3).

    Leaves data.qpos[:7] at the solution. Raises SimulationError if the pose is not reached.
    """
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tool")
    q = np.array(q_start, dtype=np.float64)
    jac = np.zeros((6, model.nv))
    jacp, jacr, J = jac[:3], jac[3:], jac[:, :N_JOINTS]
    err = np.zeros(6)
    pos_err, rot_err = err[:3], err[3:]
    quat_d = np.zeros(4)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat_d, rot.reshape(9))
    # Loop invariants and views, hoisted; every operation on the iterate is the one of the plain
    # expressions (np.linalg.solve -> its LAPACK gufunc, norm -> sqrt(e . e), clip -> max/min,
    # @ -> ndarray.dot where that is the same product), so the solution is bit-identical, at a
    # fraction of the per-call overhead. J.T @ v stays: for the (6, 7) slice J, ndarray.dot of
    # its transpose takes another BLAS path and differs in the last bits.
    lam = 1e-4 * np.eye(6)
    low, high = JOINT_LOWER + 0.05, JOINT_UPPER - 0.05
    qpos = data.qpos[:N_JOINTS]
    site_pos, site_mat = data.site_xpos[site], data.site_xmat[site]
    site_rot = site_mat.reshape(3, 3)
    A = np.zeros((6, 6))
    for it in range(iterations):
        qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        np.subtract(pos, site_pos, pos_err)
        mujoco.mju_mat2Quat(quat, site_mat)
        mujoco.mju_subQuat(rot_err, quat_d, quat)
        rot_err[:] = site_rot.dot(rot_err)
        if math.sqrt(float(err.dot(err))) < tol:
            return q
        mujoco.mj_jacSite(model, data, jacp, jacr, site)
        J.dot(J.T, A)
        np.add(A, lam, A)
        dq = J.T @ _solve1(A, err)
        # Pull toward the posture inside the null space.
        pull = (0.1 if it < iterations // 2 else 0.0) * (Q_POSTURE - q)
        dq += pull - J.T @ _solve1(A, J.dot(pull))
        q = np.minimum(np.maximum(q + dq, low), high)
    raise SimulationError(
        f"inverse kinematics did not reach the start pose {np.round(pos, 3)} "
        f"(error {float(np.linalg.norm(err)):.2e})"
    )
