"""Inverse kinematics for the start posture: damped least squares on the tool site."""

from __future__ import annotations

import mujoco
import numpy as np
from numpy.typing import NDArray

from sim_collect.errors import SimulationError
from sim_collect.scene import JOINT_LOWER, JOINT_UPPER, N_JOINTS, Q_POSTURE

FloatArray = NDArray[np.float64]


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
    err = np.zeros(6)
    quat_d = np.zeros(4)
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat_d, rot.reshape(9))
    for it in range(iterations):
        data.qpos[:N_JOINTS] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        err[:3] = pos - data.site_xpos[site]
        mujoco.mju_mat2Quat(quat, data.site_xmat[site])
        mujoco.mju_subQuat(err[3:], quat_d, quat)
        err[3:] = data.site_xmat[site].reshape(3, 3) @ err[3:]
        if float(np.linalg.norm(err)) < tol:
            return q
        mujoco.mj_jacSite(model, data, jac[:3], jac[3:], site)
        J = jac[:, :N_JOINTS]
        A = J @ J.T + 1e-4 * np.eye(6)
        dq = J.T @ np.linalg.solve(A, err)
        # Pull toward the posture inside the null space.
        pull = (0.1 if it < iterations // 2 else 0.0) * (Q_POSTURE - q)
        dq += pull - J.T @ np.linalg.solve(A, J @ pull)
        q = np.clip(q + dq, JOINT_LOWER + 0.05, JOINT_UPPER - 0.05)
    raise SimulationError(
        f"inverse kinematics did not reach the start pose {np.round(pos, 3)} "
        f"(error {float(np.linalg.norm(err)):.2e})"
    )
