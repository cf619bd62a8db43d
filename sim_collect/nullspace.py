"""Null-space posture torque of the reference controller, in preallocated arrays.

tau_posture = N (kp (q0 - q) - kd qd) = c - (N kp) q - (N kd) qd with the projector
N = I - J^T (J J^T + lambda I)^-1 J, J the (6, n) arm Jacobian at the tool point. `update`
refreshes N kp, N kd and c = N kp q0 (the controller does so every few steps, N changes slowly);
`add_torque` adds c and the two state-dependent products to a torque every step.

The operations are those of the plain numpy expressions, in the same order, so the results are
bit-identical to them; only the allocations and np.linalg.solve's per-call Python checks are
gone (the solve calls the same LAPACK gufunc directly: J J^T + lambda I is symmetric positive
definite, never singular).
"""

from __future__ import annotations

import numpy as np
from numpy.linalg import _umath_linalg
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
_solve = _umath_linalg.solve  # (m, m), (m, n) -> (m, n), LAPACK gesv


class PostureProjector:
    """N kp (n, n), N kd (n, n) and c (n,) of the posture torque for an n-joint arm."""

    def __init__(self, n_joints: int, damping_lambda: float, kp: float, kd: float) -> None:
        self._lam = damping_lambda * np.eye(6)
        self._eye = np.eye(n_joints)
        # 0-d arrays: a Python float operand costs a scalar conversion per ufunc call.
        self._kp, self._kd = np.array(kp), np.array(kd)
        self._a = np.zeros((6, 6))
        self._j = np.zeros((6, n_joints))  # J, contiguous (the caller's is a slice of (6, nv))
        self._j_t = self._j.T
        self._null = np.zeros((n_joints, n_joints))
        self.null_kp = np.zeros((n_joints, n_joints))
        self.null_kd = self._null if kd == 1.0 else np.zeros((n_joints, n_joints))
        self.c = np.zeros(n_joints)
        self._pk = np.zeros(n_joints)
        self._pd = np.zeros(n_joints)

    def update(self, J: FloatArray, q_posture: FloatArray) -> None:
        """Recompute the projector from J (6, n) and the posture target q_posture (n,) [rad]."""
        # ndarray.dot and positional out arguments: the dispatch of np.dot / np.matmul and
        # keyword parsing are a measurable part of a 6x6 product (same BLAS calls, same results).
        # A contiguous copy of J: the products of a strided slice go through a copy each.
        np.copyto(self._j, J)
        J, J_t = self._j, self._j_t
        A = J.dot(J_t, self._a)
        np.add(A, self._lam, A)
        null = J_t.dot(_solve(A, J), self._null)
        np.subtract(self._eye, null, null)
        np.multiply(null, self._kp, self.null_kp)
        if self.null_kd is not null:  # kd == 1 keeps N itself: 1.0 * x == x
            np.multiply(null, self._kd, self.null_kd)
        self.null_kp.dot(q_posture, self.c)

    def add_torque(self, tau: FloatArray, q: FloatArray, qd: FloatArray) -> None:
        """tau (n,) [N*m] += c, then -= (N kp) q, then -= (N kd) qd, in place (that order);
        q [rad], qd [rad/s]."""
        np.add(tau, self.c, tau)
        np.subtract(tau, self.null_kp.dot(q, self._pk), tau)
        np.subtract(tau, self.null_kd.dot(qd, self._pd), tau)
