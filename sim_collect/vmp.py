"""Via-point movement primitive (VMP): y(x) = h(x) + f(x) over a phase x from 1 to 0 (numpy only).

Method (Zhou, Gao, Asfour, "Learning Via-Point Movement Primitives with Inter- and Extrapolation
Capabilities"; the motion part of DESIGN.md):

- Phase: linear, x = 1 - (t - t_start) / duration, so x = 1 at the start and 0 at the end and
  dx/dt = -1 / duration. Outside [t_start, t_start + duration] the primitive holds its end point
  with zero velocity.
- Elementary trajectory h: a cubic Hermite curve in x through knots (x=1: start, re-routed
  via-points, x=0: goal). Without via-points it is the straight line h(x) = goal + (start - goal) x.
  The end slopes stay those of that line and interior slopes are three-point estimates, so a
  re-routed h is C1 and the velocity at the start and the goal does not change (the
  acceleration there may).
- Shape term f(x) = sum_k phi_k(x) w_k with NORMALISED Gaussian kernels
  phi_k = psi_k / sum_j psi_j, psi_k = exp(-(x - c_k)^2 / (2 width^2)), centres evenly in [0, 1],
  width 1.5 x the centre spacing by default.
- Fit: f is fitted to y_demo - h by ridge least squares under equality constraints f(1) = f(0) = 0
  (start and goal are exact, so re-targeting is exact), optionally also the end velocities and
  accelerations.
- Via-points: the weights have the prior N(w_fit, Sigma0) per dimension, Sigma0 the identity
  projected onto the null space of the fit's constraints (so conditioning keeps them). A via-point
  inside the range of the trajectory (its axis-aligned bounding box without via-points) conditions
  the weights exactly (zero observation noise, posterior mean); outside, the elementary trajectory
  is re-routed through the via-point and f is held at its value there. All via-points are solved
  jointly from the fitted primitive, so the order of insertion does not matter.

API (objects are immutable; `with_*` return new primitives):

    vmp = VMP.fit(t (N,) [s], y (N, dim) [m], n_kernels=30, width=None, regularization=1e-9,
                  end_velocities=None | (v_start (dim,), v_end (dim,)) [m/s],
                  end_accelerations=None | (a_start (dim,), a_end (dim,)) [m/s^2])
    pos, vel = vmp.evaluate(t)        # t float -> (dim,), (dim,); t (M,) -> (M, dim), (M, dim)
    acc = vmp.acceleration(t)         # [m/s^2], same shapes as pos
    vmp2 = vmp.with_via_point(t_via, y_via (dim,), mode="auto" | "shape" | "elementary")
    vmp3 = vmp.with_start_goal(start (dim,), goal (dim,))
    vmp.t_start, vmp.duration, vmp.dim, vmp.n_kernels, vmp.start, vmp.goal, vmp.via_points,
    vmp.demo_range -> (low (dim,), high (dim,))

Bad input raises `MotionError` (a SimError, so a ForcewatchError) with a one-line message.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sim_collect.errors import SimError

FloatArray = NDArray[np.float64]
ViaMode = Literal["auto", "shape", "elementary"]

# Relative threshold under which a via-point cannot be reached by conditioning the shape term
# (phi^T Sigma0 phi / phi^T phi): it sits on a constrained end where f is pinned.
_MIN_SHAPE_GAIN = 1e-6
# Number of phases sampled to find the trajectory's bounding box (the "demonstrated range").
_RANGE_SAMPLES = 1024


class MotionError(SimError):
    """Bad input to a motion primitive or a wiping pattern: wrong shape, range or value."""


@dataclass(frozen=True)
class ViaPoint:
    """A via-point at time t [s] with position y (dim,) and the resolved mode."""

    t: float
    y: tuple[float, ...]
    mode: Literal["shape", "elementary"]


@dataclass(frozen=True)
class _Fitted:
    """The primitive as fitted from the demonstration, before via-points."""

    t_start: float
    duration: float
    centers: FloatArray  # (K,) kernel centres in phase units
    width: float  # kernel standard deviation in phase units
    weights: FloatArray  # (K, dim)
    prior_cov: FloatArray  # (K, K), Sigma0
    start: FloatArray  # (dim,)
    goal: FloatArray  # (dim,)


class VMP:
    """A fitted via-point movement primitive; see the module docstring for the method and API."""

    __slots__ = (
        "_base",
        "_centers",
        "_inv_two_var",
        "_inv_var",
        "_knot_slopes",
        "_knot_values",
        "_knot_x",
        "_knot_x_list",
        "_range",
        "_via",
        "_weights",
    )

    def __init__(
        self,
        base: _Fitted,
        via_points: tuple[ViaPoint, ...] = (),
        demo_range: tuple[FloatArray, FloatArray] | None = None,
    ) -> None:
        """Build from a fitted base and via-points; use `VMP.fit` instead of calling this."""
        self._base = base
        self._centers = base.centers
        self._inv_var = 1.0 / (base.width * base.width)
        self._inv_two_var = 0.5 * self._inv_var
        self._via = via_points
        slope = base.start - base.goal
        elementary = sorted((v for v in via_points if v.mode == "elementary"), key=lambda v: v.t)
        # Knots ascending in phase: goal (x=0), re-routed via-points, start (x=1).
        knot_x = [0.0] + [self._phase(v.t) for v in reversed(elementary)] + [1.0]
        f0 = [
            _basis(np.array([self._phase(v.t)]), base.centers, base.width)[0] @ base.weights
            for v in reversed(elementary)
        ]
        values = (
            [base.goal]
            + [np.asarray(v.y) - f for v, f in zip(reversed(elementary), f0, strict=True)]
            + [base.start]
        )
        self._knot_x = np.asarray(knot_x)
        self._knot_x_list = knot_x
        self._knot_values = np.asarray(values, dtype=np.float64)
        self._knot_slopes = _knot_slopes(self._knot_x, self._knot_values, slope)
        self._weights = self._condition_weights()
        if demo_range is None:
            x = np.linspace(0.0, 1.0, _RANGE_SAMPLES)
            y = base.goal + np.outer(x, slope) + _basis(x, base.centers, base.width) @ base.weights
            demo_range = (y.min(axis=0), y.max(axis=0))
        self._range = demo_range

    # ------------------------------------------------------------------ construction

    @classmethod
    def fit(
        cls,
        t: ArrayLike,
        y: ArrayLike,
        n_kernels: int = 30,
        *,
        width: float | None = None,
        regularization: float = 1e-9,
        end_velocities: tuple[ArrayLike, ArrayLike] | None = None,
        end_accelerations: tuple[ArrayLike, ArrayLike] | None = None,
    ) -> VMP:
        """Fit to one demonstration: t (N,) [s] strictly increasing, y (N, dim) [m].

        width: kernel standard deviation in phase units (default: 1.5 x the centre spacing,
        smooth enough for a clean acceleration; 1 x leaves ripples of the kernel spacing).
        regularization: ridge weight relative to the mean diagonal of Phi^T Phi.
        end_velocities: (v_start, v_end) (dim,) [m/s] imposed exactly, and end_accelerations
        (a_start, a_end) (dim,) [m/s^2]: equal ones at both ends make a periodic pattern join its
        loops with continuous velocity and acceleration.
        """
        t_arr = np.asarray(t, dtype=np.float64)
        y_arr = np.asarray(y, dtype=np.float64)
        if t_arr.ndim != 1 or t_arr.size < 2:
            raise MotionError(f"VMP.fit: t must have shape (N,) with N >= 2, got {t_arr.shape}")
        if y_arr.ndim != 2 or y_arr.shape[0] != t_arr.size or y_arr.shape[1] < 1:
            raise MotionError(f"VMP.fit: y must have shape ({t_arr.size}, dim), got {y_arr.shape}")
        if not (np.all(np.isfinite(t_arr)) and np.all(np.isfinite(y_arr))):
            raise MotionError("VMP.fit: t and y must be finite (found nan or inf)")
        if np.any(np.diff(t_arr) <= 0.0):
            raise MotionError("VMP.fit: t must be strictly increasing")
        if n_kernels < 2:
            raise MotionError(f"VMP.fit: n_kernels must be >= 2, got {n_kernels}")
        if regularization < 0.0:
            raise MotionError(f"VMP.fit: regularization must be >= 0, got {regularization}")
        spacing = 1.0 / (n_kernels - 1)
        kernel_width = 1.5 * spacing if width is None else float(width)
        if not kernel_width > 0.0:
            raise MotionError(f"VMP.fit: width must be > 0, got {width}")

        t_start = float(t_arr[0])
        duration = float(t_arr[-1] - t_arr[0])
        dim = y_arr.shape[1]
        start, goal = y_arr[0].copy(), y_arr[-1].copy()
        slope = start - goal  # dh/dx of the straight elementary trajectory
        x = 1.0 - (t_arr - t_start) / duration
        centers = np.linspace(0.0, 1.0, n_kernels)
        phi = _basis(x, centers, kernel_width)
        residual = y_arr - (goal + np.outer(x, slope))

        rows = [_basis(np.array([1.0, 0.0]), centers, kernel_width)]
        rhs = [np.zeros((2, dim))]
        if end_velocities is not None:
            v_ends = _end_pair(end_velocities, dim, "end_velocities")
            rows.append(_basis_derivative(np.array([1.0, 0.0]), centers, kernel_width))
            # y' = (h' + f') dx/dt with dx/dt = -1/duration, so f' = -duration v - slope.
            rhs.append(-duration * v_ends - slope)
        if end_accelerations is not None:
            a_ends = _end_pair(end_accelerations, dim, "end_accelerations")
            rows.append(_basis_second_derivative(np.array([1.0, 0.0]), centers, kernel_width))
            # y'' = (h'' + f'') / duration^2 and the straight h has h'' = 0.
            rhs.append(duration * duration * a_ends)
        c_mat = np.vstack(rows)
        d_mat = np.vstack(rhs)

        gram = phi.T @ phi
        lam = regularization * float(np.trace(gram)) / n_kernels
        n_c = c_mat.shape[0]
        kkt = np.zeros((n_kernels + n_c, n_kernels + n_c))
        kkt[:n_kernels, :n_kernels] = gram + lam * np.eye(n_kernels)
        kkt[:n_kernels, n_kernels:] = c_mat.T
        kkt[n_kernels:, :n_kernels] = c_mat
        rhs_all = np.vstack([phi.T @ residual, d_mat])
        solution = np.linalg.lstsq(kkt, rhs_all, rcond=None)[0]
        weights = solution[:n_kernels]

        # Prior covariance: identity projected onto the null space of the constraints, so that
        # conditioning on via-points never moves the pinned ends or their velocities.
        projector = np.eye(n_kernels) - np.linalg.pinv(c_mat) @ c_mat
        prior_cov = 0.5 * (projector + projector.T)
        base = _Fitted(t_start, duration, centers, kernel_width, weights, prior_cov, start, goal)
        return cls(base)

    def with_via_point(self, t_via: float, y_via: ArrayLike, mode: ViaMode = "auto") -> VMP:
        """A primitive that passes y_via (dim,) [m] at t_via [s], strictly inside the time range.

        mode "auto": condition the shape term when y_via lies in `demo_range`, otherwise re-route
        the elementary trajectory; "shape" / "elementary" force one of the two. Once a shape
        via-point exists, every via-point (re-routed ones hold f at their phase) uses one free
        kernel weight: MotionError when there are more via-points than free weights.
        """
        base = self._base
        t_v = float(t_via)
        y_v = np.asarray(y_via, dtype=np.float64)
        t_end = base.t_start + base.duration
        if not (base.t_start < t_v < t_end):
            raise MotionError(
                f"via-point time {t_v} s must lie strictly inside ({base.t_start}, {t_end}) s"
                " (use with_start_goal for the ends)"
            )
        if y_v.shape != (self.dim,) or not np.all(np.isfinite(y_v)):
            raise MotionError(f"via-point position must be a finite ({self.dim},) array")
        if any(math.isclose(v.t, t_v, rel_tol=0.0, abs_tol=1e-12) for v in self._via):
            raise MotionError(f"the primitive already has a via-point at t={t_v} s")
        if mode not in ("auto", "shape", "elementary"):
            raise MotionError(f"via-point mode must be auto, shape or elementary, got {mode!r}")
        phi = _basis(np.array([self._phase(t_v)]), base.centers, base.width)[0]
        gain = float(phi @ base.prior_cov @ phi) / float(phi @ phi)
        if mode == "auto":
            low, high = self._range
            span = np.maximum(high - low, 1.0)
            tol = 1e-9 * span
            inside = bool(np.all(y_v >= low - tol) and np.all(y_v <= high + tol))
            resolved: Literal["shape", "elementary"] = (
                "shape" if inside and gain > _MIN_SHAPE_GAIN else "elementary"
            )
        elif mode == "shape":
            if gain <= _MIN_SHAPE_GAIN:
                raise MotionError(
                    f"via-point at t={t_v} s is too close to a constrained end for mode 'shape'"
                )
            resolved = "shape"
        else:
            resolved = "elementary"
        via = (*self._via, ViaPoint(t_v, tuple(float(v) for v in y_v), resolved))
        return VMP(base, via, self._range)

    def with_start_goal(self, start: ArrayLike, goal: ArrayLike) -> VMP:
        """A re-targeted primitive: exact new start and goal (dim,) [m], same shape term.

        Via-points are kept (re-solved against the new elementary trajectory); the range used by
        mode "auto" moves with the trajectory.
        """
        s = np.asarray(start, dtype=np.float64)
        g = np.asarray(goal, dtype=np.float64)
        for name, v in (("start", s), ("goal", g)):
            if v.shape != (self.dim,) or not np.all(np.isfinite(v)):
                raise MotionError(f"with_start_goal: {name} must be a finite ({self.dim},) array")
        b = self._base
        base = _Fitted(b.t_start, b.duration, b.centers, b.width, b.weights, b.prior_cov, s, g)
        return VMP(base, self._via)

    # ------------------------------------------------------------------ evaluation

    def evaluate(self, t: float | ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Position [m] and analytic velocity [m/s] at t [s]: float -> (dim,); (M,) -> (M, dim)."""
        if isinstance(t, float | int):
            return self._evaluate_scalar(float(t))
        t_arr = np.asarray(t, dtype=np.float64)
        if t_arr.ndim == 0:
            return self._evaluate_scalar(float(t_arr))
        if t_arr.ndim != 1:
            raise MotionError(f"evaluate: t must be a float or an (M,) array, got {t_arr.shape}")
        if not np.all(np.isfinite(t_arr)):
            raise MotionError("VMP.evaluate: times must be finite (found nan or inf)")
        base = self._base
        x_raw = 1.0 - (t_arr - base.t_start) / base.duration
        x = np.clip(x_raw, 0.0, 1.0)
        dxdt = np.where(x_raw == x, -1.0 / base.duration, 0.0)
        h, dh = self._h(x)
        phi, dphi = _basis_and_derivative(x, base.centers, base.width)
        pos = h + phi @ self._weights
        vel = (dh + dphi @ self._weights) * dxdt[:, None]
        return pos, vel

    def acceleration(self, t: float | ArrayLike) -> FloatArray:
        """Analytic acceleration [m/s^2] at t [s]: float -> (dim,); (M,) -> (M, dim).

        Zero outside the time range; a re-routed elementary trajectory is C1, so the
        acceleration may step at a re-routed via-point.
        """
        scalar = np.ndim(t) == 0
        t_arr = np.atleast_1d(np.asarray(t, dtype=np.float64))
        if t_arr.ndim != 1:
            raise MotionError(
                f"acceleration: t must be a float or an (M,) array, got {t_arr.shape}"
            )
        if not np.all(np.isfinite(t_arr)):
            raise MotionError("VMP.acceleration: times must be finite (found nan or inf)")
        base = self._base
        x_raw = 1.0 - (t_arr - base.t_start) / base.duration
        x = np.clip(x_raw, 0.0, 1.0)
        rate2 = np.where(x_raw == x, 1.0 / base.duration**2, 0.0)
        ddphi = _basis_second_derivative(x, base.centers, base.width)
        acc: FloatArray = (self._h_second(x) + ddphi @ self._weights) * rate2[:, None]
        return acc[0] if scalar else acc

    def _evaluate_scalar(self, t: float) -> tuple[FloatArray, FloatArray]:
        """Scalar fast path: a handful of (K,) temporaries, no matrices."""
        base = self._base
        if not math.isfinite(t):
            raise MotionError(f"VMP.evaluate: t must be finite, got {t}")
        x = 1.0 - (t - base.t_start) / base.duration
        dxdt = -1.0 / base.duration
        if x > 1.0 or x < 0.0:  # before the start or after the end: hold, zero velocity
            x = 1.0 if x > 1.0 else 0.0
            dxdt = 0.0
        d = x - self._centers
        psi = np.exp(d * d * -self._inv_two_var)
        dpsi = d * psi
        s = float(psi.sum())
        s_d = float(dpsi.sum())
        f = psi @ self._weights / s
        # f' = (sum psi'_k w_k - S' f) / S with psi'_k = -d_k psi_k / width^2, S' = -S_d / width^2.
        df = (s_d * f - dpsi @ self._weights) * (self._inv_var / s)
        h, dh = self._h_scalar(x)
        return h + f, (dh + df) * dxdt

    def _h(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Elementary trajectory and its phase derivative at phases x (M,): (M, dim) each."""
        xs, ys, ms = self._knot_x, self._knot_values, self._knot_slopes
        i = np.clip(np.searchsorted(xs, x, side="right") - 1, 0, xs.size - 2)
        dx = (xs[i + 1] - xs[i])[:, None]
        u = ((x - xs[i])[:, None]) / dx
        h00, h10, h01, h11 = _hermite(u)
        d00, d10, d01, d11 = _hermite_derivative(u)
        h = h00 * ys[i] + h10 * dx * ms[i] + h01 * ys[i + 1] + h11 * dx * ms[i + 1]
        dh = (d00 * ys[i] + d10 * dx * ms[i] + d01 * ys[i + 1] + d11 * dx * ms[i + 1]) / dx
        return h, dh

    def _h_second(self, x: FloatArray) -> FloatArray:
        """Second phase derivative of the elementary trajectory at phases x (M,): (M, dim)."""
        xs, ys, ms = self._knot_x, self._knot_values, self._knot_slopes
        i = np.clip(np.searchsorted(xs, x, side="right") - 1, 0, xs.size - 2)
        dx = (xs[i + 1] - xs[i])[:, None]
        u = ((x - xs[i])[:, None]) / dx
        ddh: FloatArray = (
            (12 * u - 6) * ys[i]
            + (6 * u - 4) * dx * ms[i]
            + (6 - 12 * u) * ys[i + 1]
            + (6 * u - 2) * dx * ms[i + 1]
        ) / (dx * dx)
        return ddh

    def _h_scalar(self, x: float) -> tuple[FloatArray, FloatArray]:
        """Elementary trajectory and its phase derivative at one phase: (dim,) each."""
        ys = self._knot_values
        if len(self._knot_x_list) == 2:
            slope = ys[1] - ys[0]
            return ys[0] + slope * x, slope
        xs = self._knot_x_list
        i = min(max(bisect.bisect_right(xs, x) - 1, 0), len(xs) - 2)
        dx = xs[i + 1] - xs[i]
        u = (x - xs[i]) / dx
        u2, u3 = u * u, u * u * u
        ms = self._knot_slopes
        h = (
            (2 * u3 - 3 * u2 + 1) * ys[i]
            + (u3 - 2 * u2 + u) * dx * ms[i]
            + (-2 * u3 + 3 * u2) * ys[i + 1]
            + (u3 - u2) * dx * ms[i + 1]
        )
        dh = (
            (6 * u2 - 6 * u) * ys[i]
            + (3 * u2 - 4 * u + 1) * dx * ms[i]
            + (-6 * u2 + 6 * u) * ys[i + 1]
            + (3 * u2 - 2 * u) * dx * ms[i + 1]
        ) / dx
        return h, dh

    # ------------------------------------------------------------------ internals

    def _phase(self, t: float) -> float:
        """Phase x (1 at the start, 0 at the end) of time t [s]."""
        return 1.0 - (t - self._base.t_start) / self._base.duration

    def _condition_weights(self) -> FloatArray:
        """Posterior-mean weights (K, dim) given all via-points (exact, zero noise)."""
        base = self._base
        if not any(v.mode == "shape" for v in self._via):
            return base.weights  # re-routing alone leaves the shape term as fitted
        x_v = np.array([self._phase(v.t) for v in self._via])
        phi_v = _basis(x_v, base.centers, base.width)  # (n, K)
        h_v, _ = self._h(x_v)
        targets = np.empty((len(self._via), self.dim))
        for j, v in enumerate(self._via):
            if v.mode == "shape":
                targets[j] = np.asarray(v.y) - h_v[j]
            else:  # re-routed: keep f where h was moved so the knot stays exact
                targets[j] = phi_v[j] @ base.weights
        gain = base.prior_cov @ phi_v.T  # (K, n)
        gram = phi_v @ gain  # (n, n)
        free = round(float(np.trace(base.prior_cov)))  # kernel weights left by the constraints
        times = ", ".join(f"{v.t:g}" for v in self._via)
        if len(self._via) > free:
            raise MotionError(
                f"via-points at t = {times} s need {len(self._via)} free kernel weights but the"
                f" fit leaves {free} of {self.n_kernels}: fit with more kernels"
            )
        eig = np.linalg.eigvalsh(gram)
        if eig[0] <= 1e-10 * max(eig[-1], 1e-300):
            raise MotionError(
                f"via-points at t = {times} s cannot all be met by the shape term (too close"
                " together in time for the kernel width)"
            )
        correction = np.linalg.solve(gram, targets - phi_v @ base.weights)
        weights: FloatArray = base.weights + gain @ correction
        return weights

    # ------------------------------------------------------------------ properties

    @property
    def t_start(self) -> float:
        """Time of the start [s] (phase 1)."""
        return self._base.t_start

    @property
    def duration(self) -> float:
        """Duration [s]: the primitive ends at t_start + duration (phase 0)."""
        return self._base.duration

    @property
    def dim(self) -> int:
        """Number of position dimensions."""
        return int(self._base.start.size)

    @property
    def n_kernels(self) -> int:
        """Number of Gaussian kernels K."""
        return int(self._base.centers.size)

    @property
    def start(self) -> FloatArray:
        """Start position (dim,) [m] (a copy)."""
        return self._base.start.copy()

    @property
    def goal(self) -> FloatArray:
        """Goal position (dim,) [m] (a copy)."""
        return self._base.goal.copy()

    @property
    def via_points(self) -> tuple[ViaPoint, ...]:
        """Inserted via-points, in insertion order, with their resolved modes."""
        return self._via

    @property
    def demo_range(self) -> tuple[FloatArray, FloatArray]:
        """Bounding box (low (dim,), high (dim,)) [m] of the trajectory without via-points."""
        return self._range[0].copy(), self._range[1].copy()


def _end_pair(pair: tuple[ArrayLike, ArrayLike], dim: int, name: str) -> FloatArray:
    """Validate (start value, end value), each (dim,) and finite: (2, dim)."""
    parts = [np.asarray(v, dtype=np.float64) for v in pair]
    if len(parts) != 2 or any(v.shape != (dim,) or not np.all(np.isfinite(v)) for v in parts):
        shapes = ", ".join(str(v.shape) for v in parts)
        raise MotionError(f"VMP.fit: {name} must be two finite ({dim},) arrays, got {shapes}")
    return np.stack(parts)


def _basis(x: FloatArray, centers: FloatArray, width: float) -> FloatArray:
    """Normalised Gaussian kernels phi (M, K) at phases x (M,)."""
    psi = np.exp(-0.5 * ((x[:, None] - centers[None, :]) / width) ** 2)
    out: FloatArray = psi / psi.sum(axis=1, keepdims=True)
    return out


def _basis_derivative(x: FloatArray, centers: FloatArray, width: float) -> FloatArray:
    """Phase derivative d phi / dx (M, K) of the normalised kernels at phases x (M,)."""
    return _basis_and_derivative(x, centers, width)[1]


def _basis_and_derivative(
    x: FloatArray, centers: FloatArray, width: float
) -> tuple[FloatArray, FloatArray]:
    """Normalised kernels phi and d phi / dx, each (M, K), at phases x (M,)."""
    d = x[:, None] - centers[None, :]
    psi = np.exp(-0.5 * (d / width) ** 2)
    dpsi = -d / (width * width) * psi
    s = psi.sum(axis=1, keepdims=True)
    phi = psi / s
    dphi: FloatArray = (dpsi - phi * dpsi.sum(axis=1, keepdims=True)) / s
    return phi, dphi


def _basis_second_derivative(x: FloatArray, centers: FloatArray, width: float) -> FloatArray:
    """Second phase derivative d2 phi / dx2 (M, K) of the normalised kernels at phases x (M,)."""
    d = x[:, None] - centers[None, :]
    inv_var = 1.0 / (width * width)
    psi = np.exp(-0.5 * d * d * inv_var)
    dpsi = -d * inv_var * psi
    ddpsi = (d * d * inv_var - 1.0) * inv_var * psi
    s = psi.sum(axis=1, keepdims=True)
    ds = dpsi.sum(axis=1, keepdims=True)
    dds = ddpsi.sum(axis=1, keepdims=True)
    phi = psi / s
    dphi = (dpsi - phi * ds) / s
    # phi = psi / S  =>  phi'' = (psi'' - 2 phi' S' - phi S'') / S
    out: FloatArray = (ddpsi - 2.0 * dphi * ds - phi * dds) / s
    return out


def _knot_slopes(xs: FloatArray, ys: FloatArray, end_slope: FloatArray) -> FloatArray:
    """Hermite slopes dh/dx (n, dim): fixed end slopes, three-point estimates inside."""
    slopes = np.empty_like(ys)
    slopes[0] = end_slope
    slopes[-1] = end_slope
    if xs.size > 2:
        dx = np.diff(xs)[:, None]
        secant = np.diff(ys, axis=0) / dx
        slopes[1:-1] = (dx[1:] * secant[:-1] + dx[:-1] * secant[1:]) / (dx[:-1] + dx[1:])
    return slopes


def _hermite(u: FloatArray) -> Sequence[FloatArray]:
    """Cubic Hermite basis h00, h10, h01, h11 at u in [0, 1]."""
    u2, u3 = u * u, u * u * u
    return (2 * u3 - 3 * u2 + 1, u3 - 2 * u2 + u, -2 * u3 + 3 * u2, u3 - u2)


def _hermite_derivative(u: FloatArray) -> Sequence[FloatArray]:
    """Derivatives of the cubic Hermite basis with respect to u."""
    u2 = u * u
    return (6 * u2 - 6 * u, 3 * u2 - 4 * u + 1, -6 * u2 + 6 * u, 3 * u2 - 2 * u)
