"""The reference controller's 1 kHz step, compiled (numba): the law of `sim_collect.controller`.

`step` does everything one control step computes after MuJoCo's Jacobian: the filtered wrench,
the force loop, the contact normal and friction fit, the orientation reference, the set-point
deviation of the mode transitions, the impedance wrench, the posture projector and the joint
torques with the limit guard. `sim_collect.controller.ReferenceController` holds the arrays,
calls `mj_jacSite` (and `mju_mat2Quat` in ADAPTIVE) and then this, and reads the results back.

Why compiled: in Python the step's scalar arithmetic was 24 of its 31 us (about 400 float
operations at ~60 ns each, plus ~10 small numpy calls at ~0.5 us), which held a controlled
episode to 20x real time against the 73x of its physics. One numba call, dispatch of its 16
array, 15 float and 2 bool arguments included, takes ~2.7 us (timeit). The scalar arithmetic is
the Python version's, operation for operation (numba keeps IEEE order, no fused multiply-add
without fastmath), so it gives the same floats; the small matrix products (J qd, J^T F, the
projector's 6x6 solve, now a Cholesky solve) are loops whose summation order differs from
BLAS/LAPACK in the last bits. `NUMBA_DISABLE_JIT=1` runs the same code as plain Python.

State and parameters are flat float64 arrays with the named indices below (flags as 0.0/1.0,
counters as exact integers in float64), so that one call carries them without boxing:
- s (S_SIZE,): the controller's state between steps;
- p (P_SIZE,): gains, bounds and filter constants (`ControllerConfig` and the tool's load);
- limits (2, n): joint lower and upper limits [rad];
- posture (2 n + 1, n): rows 0..n-1 N kp, n..2n-1 N kd, row 2n c = N kp q0 (the posture torque
  tau = c - (N kp) q - (N kd) qd, refreshed every POSTURE_EVERY steps);
- out (24,): the step's log row: filtered wrench (6) [N, N*m] and twist (6) [m/s, rad/s] in the
  tool frame, tool position (3) [m], rotation matrix (9) row-major.
"""

from __future__ import annotations

from collections.abc import Callable
from math import acos, sqrt
from typing import Any, TypeVar, cast

import numba
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
_F = TypeVar("_F", bound=Callable[..., Any])


def _compiled(fn: _F) -> _F:
    """numba.njit with the compiled code cached beside the module (__pycache__), so that only
    the first process after a change compiles (a few seconds); typed for mypy."""
    return cast(_F, numba.njit(cache=True)(fn))


POSTURE_EVERY = 5  # steps between projector refreshes (N changes slowly)

# ------------------------------------------------------------------ state s
S_WRENCH = 0  # (6) filtered wrench, tool frame [N, N*m]
S_OFFSET = 6  # (3) force offset of the reference along the tool axis, world [m]
S_F_INT = 9  # force integrator [N*s]
S_F_ERR_PREV = 10  # last force error [N]
S_R_INT = 11  # (3) orientation integrator [rad*s]
S_T_INT = 14  # (2) torque integrator [N*m*s]
S_N_HAT = 16  # (3) estimated contact normal, world
S_QUAT_D = 19  # (4) orientation reference R_d (w, x, y, z)
S_DEV = 23  # (3) set-point deviation delta [m]
S_Q_SP = 26  # (4) orientation set-point when detached (w, x, y, z)
S_MU = 30  # fitted friction coefficient
S_P_RLS = 31  # its recursive least-squares covariance
S_SIGMA_PREV = 32  # sigma of the last step
S_ATTACHED = 33  # flag: delta is 0
S_ROT_ATTACHED = 34  # flag: q_sp is R_d
S_SIDE_RETRACT = 35  # flag: a side face was met in a contact-loss spell
S_SIDE_UNTIL = 36  # step until which the side retract lasts at most
S_STEPS = 37  # steps taken
S_CLIPPED = 38  # steps where a spring bound was active
S_BRAKED = 39  # ADAPTIVE steps where the speed brake was active
S_GUARDED = 40  # steps where the joint-limit guard acted
S_ADAPTIVE_SPEED = 41  # tool speed of the last ADAPTIVE step [m/s]
S_Z_START = 42  # (3) tool axis at the reference's reset, world
S_SIZE = 45

# ------------------------------------------------------------------ parameters p
P_KC_TRANS = 0  # N/m
P_KC_ROT = 1  # N*m/rad
P_DC_TRANS = 2  # N*s/m
P_DC_ROT = 3  # N*m*s/rad
P_FORCE_KP = 4
P_FORCE_KI = 5
P_FORCE_KD = 6
P_FF_GAIN = 7  # target-rate feed-forward [(m/s)/(N/s)], 0 when off
P_MAX_FORCE_VELOCITY = 8
P_MAX_OFFSET = 9
P_ROT_KP = 10
P_ROT_KI = 11
P_MAX_ROT_VELOCITY = 12
P_DEADBAND = 13  # sin of the rotation dead band
P_COS_MAX_TILT = 14
P_TORQUE_KP = 15
P_TORQUE_KI = 16
P_TORQUE_LOOP = 17  # flag: V_t on
P_CONTACT_THRESHOLD = 18
P_MIN_SLIDE_SPEED = 19
P_A_N = 20  # normal-estimate filter coefficient
P_FORCE_INT_LIMIT = 21
P_HOLD_ERR2 = 22  # force_hold_distance squared [m^2]
P_A_FT = 23  # F/T filter coefficient
P_FORGETTING = 24  # friction fit's forgetting factor
P_A_YIELD = 25  # ADAPTIVE set-point filter coefficient
P_INT_DECAY = 26  # ADAPTIVE integrator decay per step
P_RETURN_SPEED = 27
P_RETURN_SPEED_CONTACT = 28
P_APPROACH_DISTANCE = 29
P_RET_ROT_STEP = 30  # rad per step
P_MAX_SPRING_FORCE = 31
P_MAX_SPRING_TORQUE = 32
P_MAX_FORCE2 = 33
P_MAX_TORQUE2 = 34
P_DAMPING_FLOOR = 35
P_LIMIT_KP = 36
P_LIMIT_KD = 37
P_HARD_LIMIT_ZONE = 38
P_HARD_LIMIT_KP = 39
P_MAX_ADAPTIVE_SPEED = 40
P_SPEED_BRAKE = 41
P_SIDE_RATIO2 = 42
P_SIDE_STEPS = 43
P_STIFFNESS_FF = 44  # flag
P_WEIGHT_Z = 45  # g_z times the tool's mass [N]
P_TOOL_COM_Z = 46  # tool's centre of mass along the tool axis from the sensor [m]
P_FT_TO_TOOL = 47  # sensor to tool point along the tool axis [m]
P_ZONE_NORMAL = 48  # limit guard zone in NORMAL [rad]
P_ZONE_SOFT = 49  # and out of NORMAL
P_DAMPING_LAMBDA = 50
P_NULL_KP = 51
P_NULL_KD = 52
P_DT = 53  # control period [s]
P_SIZE = 54


@_compiled
def _rotation(
    xmat: FloatArray,
) -> tuple[float, float, float, float, float, float, float, float, float]:
    """The 9 entries of R (xmat (9,), row-major) as floats: xmat[3 i + j] = R[i][j]."""
    return xmat[0], xmat[1], xmat[2], xmat[3], xmat[4], xmat[5], xmat[6], xmat[7], xmat[8]


@_compiled
def _filtered_wrench(
    s: FloatArray,
    p: FloatArray,
    ft: FloatArray,
    r20: float,
    r21: float,
    r22: float,
    n0: float,
    n1: float,
    n2: float,
    n3: float,
    n4: float,
    n5: float,
) -> tuple[float, float, float, float, float, float]:
    """The gravity-compensated, low-pass filtered wrench (fx, fy, f_n, mx, my, mz) [N, N*m] the
    tool exerts, tool frame, at the tool point, from the sensor's ft (6,) plus noise n (6,); r2j
    is the world z row of R.

    The sensor reads the flange's wrench on the tool: add back the tool's weight and move the
    torque to the tool point (the tool frame's axes are the sensor's)."""
    wz = p[P_WEIGHT_Z]
    # The tool's weight (0, 0, m g_z) (world) in the tool frame: R^T (0, 0, m g_z).
    g0, g1, g2 = r20 * wz, r21 * wz, r22 * wz
    f0, f1, f2 = ft[0] + n0, ft[1] + n1, ft[2] + n2
    t0, t1, t2 = ft[3] + n3, ft[4] + n4, ft[5] + n5
    f0, f1, f2 = f0 + g0, f1 + g1, f2 + g2
    c, L = p[P_TOOL_COM_Z], p[P_FT_TO_TOOL]
    t0 += -c * g1 + L * f1
    t1 += c * g0 - L * f0
    a = p[P_A_FT]
    fx = s[S_WRENCH] + a * (f0 - s[S_WRENCH])
    fy = s[S_WRENCH + 1] + a * (f1 - s[S_WRENCH + 1])
    f_n = s[S_WRENCH + 2] + a * (f2 - s[S_WRENCH + 2])
    mx = s[S_WRENCH + 3] + a * (t0 - s[S_WRENCH + 3])
    my = s[S_WRENCH + 4] + a * (t1 - s[S_WRENCH + 4])
    mz = s[S_WRENCH + 5] + a * (t2 - s[S_WRENCH + 5])
    s[S_WRENCH], s[S_WRENCH + 1], s[S_WRENCH + 2] = fx, fy, f_n
    s[S_WRENCH + 3], s[S_WRENCH + 4], s[S_WRENCH + 5] = mx, my, mz
    return fx, fy, f_n, mx, my, mz


@_compiled
def _force_loop(
    s: FloatArray,
    p: FloatArray,
    target_force: float,
    target_rate: float,
    f_n: float,
    ex: float,
    ey: float,
    ez: float,
    z0: float,
    z1: float,
    z2: float,
    sigma: float,
    adaptive: bool,
) -> tuple[float, float, float, float]:
    """V_f [m/s] along the tool axis z (3,) and the force offset (3,) [m] (world) of the
    reference it integrates into (+= V_f dt z, bounded in norm by max_force_offset).

    V_f: PID on the normal force error target_force - f_n [N] plus the feed-forward of
    target_rate [N/s]; (ex, ey, ez) [m] is ref_pos - x. Pressing deeper is held while the tool
    is far from its reference across the surface (it was pushed or pulled away: it would only
    slam in on return) or returning off contact."""
    dt = p[P_DT]
    err = target_force - f_n
    en = ex * z0 + ey * z1 + ez * z2
    ex, ey, ez = ex - en * z0, ey - en * z1, ez - en * z2
    returning = s[S_ATTACHED] == 0.0 and f_n < p[P_CONTACT_THRESHOLD]
    if err > 0.0 and (returning or ex * ex + ey * ey + ez * ez > p[P_HOLD_ERR2]):
        err = 0.0
    if adaptive:
        s[S_F_INT] *= p[P_INT_DECAY]
    elif sigma > 0.0:
        # Clamps as comparisons: exactly min(max(x, lo), hi).
        lim = p[P_FORCE_INT_LIMIT]
        f_int = s[S_F_INT] + sigma * err * dt
        if f_int < -lim:
            f_int = -lim
        if f_int > lim:
            f_int = lim
        s[S_F_INT] = f_int
    d_err = (err - s[S_F_ERR_PREV]) / dt
    s[S_F_ERR_PREV] = err
    v_f = sigma * (
        p[P_FORCE_KP] * err
        + p[P_FORCE_KI] * s[S_F_INT]
        + p[P_FORCE_KD] * d_err
        + p[P_FF_GAIN] * target_rate
    )
    lim = p[P_MAX_FORCE_VELOCITY]
    if v_f < -lim:
        v_f = -lim
    if v_f > lim:
        v_f = lim
    o0, o1, o2 = s[S_OFFSET], s[S_OFFSET + 1], s[S_OFFSET + 2]
    if s[S_SIDE_RETRACT] != 0.0:  # no search: the offset returns to the path at most lim
        s[S_F_INT] = 0.0
        n_off = sqrt(o0 * o0 + o1 * o1 + o2 * o2)
        k = max(0.0, 1.0 - lim * dt / n_off) if n_off > 0.0 else 0.0
        o0, o1, o2 = o0 * k, o1 * k, o2 * k
        s[S_OFFSET], s[S_OFFSET + 1], s[S_OFFSET + 2] = o0, o1, o2
        return 0.0, o0, o1, o2
    # The stiffness feed-forward: pressing harder than the target, the spring's depth e_n along
    # the tool axis scales by sigma_prev / sigma, so that the growing gains do not press harder
    # still by themselves.
    s_prev = s[S_SIGMA_PREV]
    if sigma > s_prev > 0.0 and p[P_STIFFNESS_FF] != 0.0 and err < 0.0:
        e_sp = en + (o0 + s[S_DEV]) * z0 + (o1 + s[S_DEV + 1]) * z1 + (o2 + s[S_DEV + 2]) * z2
        if e_sp > 0.0:
            v_f -= e_sp * (sigma - s_prev) / (sigma * dt)
    o0 += v_f * dt * z0
    o1 += v_f * dt * z1
    o2 += v_f * dt * z2
    n_off = sqrt(o0 * o0 + o1 * o1 + o2 * o2)
    if n_off > p[P_MAX_OFFSET]:
        k = p[P_MAX_OFFSET] / n_off
        o0, o1, o2 = o0 * k, o1 * k, o2 * k
    s[S_OFFSET], s[S_OFFSET + 1], s[S_OFFSET + 2] = o0, o1, o2
    return v_f, o0, o1, o2


@_compiled
def _update_contact_normal(
    s: FloatArray,
    p: FloatArray,
    xmat: FloatArray,
    fx: float,
    fy: float,
    f_n: float,
    v0: float,
    v1: float,
    v2: float,
) -> None:
    """Refit the friction coefficient mu and low-pass the contact normal estimate n_hat (3,)
    (world) from the wrench (fx, fy, f_n) [N] (tool frame; xmat (9,) R row-major) and the world
    tool velocity v [m/s], while sliding faster than min_slide_speed (static friction makes the
    force direction ambiguous)."""
    # Sliding velocity in the plane of the current normal estimate.
    n0, n1, n2 = s[S_N_HAT], s[S_N_HAT + 1], s[S_N_HAT + 2]
    vn = v0 * n0 + v1 * n1 + v2 * n2
    vt0, vt1, vt2 = v0 - vn * n0, v1 - vn * n1, v2 - vn * n2
    speed = sqrt(vt0 * vt0 + vt1 * vt1 + vt2 * vt2)
    if not speed > p[P_MIN_SLIDE_SPEED]:
        return
    # Force of the surface on the tool (world) and its friction part along -v_t.
    e0 = -(xmat[0] * fx + xmat[1] * fy + xmat[2] * f_n)
    e1 = -(xmat[3] * fx + xmat[4] * fy + xmat[5] * f_n)
    e2 = -(xmat[6] * fx + xmat[7] * fy + xmat[8] * f_n)
    u0, u1, u2 = vt0 / speed, vt1 / speed, vt2 / speed
    f_t = -(e0 * u0 + e1 * u1 + e2 * u2)
    # Recursive least squares of f_t = mu f_n with forgetting.
    lam = p[P_FORGETTING]
    pr = s[S_P_RLS]
    gain = pr * f_n / (lam + f_n * pr * f_n)
    mu = s[S_MU] + gain * (f_t - s[S_MU] * f_n)
    if mu < 0.0:
        mu = 0.0
    if mu > 1.5:
        mu = 1.5
    s[S_MU] = mu
    pr = (pr - gain * f_n * pr) / lam
    s[S_P_RLS] = 10.0 if pr > 10.0 else pr
    # The normal: the surface's force with the fitted friction part removed.
    mf = mu * f_n
    e0, e1, e2 = e0 + mf * u0, e1 + mf * u1, e2 + mf * u2
    nrm = sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    an = p[P_A_N]
    s[S_N_HAT] = n0 + an * (e0 / nrm - n0)
    s[S_N_HAT + 1] = n1 + an * (e1 / nrm - n1)
    s[S_N_HAT + 2] = n2 + an * (e2 / nrm - n2)


@_compiled
def _rotation_velocity(
    s: FloatArray,
    p: FloatArray,
    xmat: FloatArray,
    mx: float,
    my: float,
    sigma: float,
    adaptive: bool,
) -> tuple[float, float, float]:
    """V_r (+ V_t) (3,) [rad/s], world, bounded in norm by max_rot_velocity. V_r: PI on the
    rotation taking the tool axis (column 2 of xmat (9,), R row-major) onto the inward contact
    normal -n_hat, with a dead band (the estimate's noise, a few degrees at mu ~ 0.5, must not
    steer the tool); the integrator decays in ADAPTIVE. V_t (torque_kp or torque_ki set, both
    zero by default): PI turning the tool about its x and y axes against the contact torque
    (mx, my) [N*m] (tool frame)."""
    dt = p[P_DT]
    z0, z1, z2 = xmat[2], xmat[5], xmat[8]
    n0, n1, n2 = s[S_N_HAT], s[S_N_HAT + 1], s[S_N_HAT + 2]
    # e = z x (-n_hat).
    e0, e1, e2 = z2 * n1 - z1 * n2, z0 * n2 - z2 * n0, z1 * n0 - z0 * n1
    e_norm = sqrt(e0 * e0 + e1 * e1 + e2 * e2)
    deadband = p[P_DEADBAND]
    if e_norm > deadband:
        k = 1.0 - deadband / e_norm
        e0, e1, e2 = e0 * k, e1 * k, e2 * k
    else:
        e0 = e1 = e2 = 0.0
    ri0, ri1, ri2 = s[S_R_INT], s[S_R_INT + 1], s[S_R_INT + 2]
    if adaptive:
        decay = p[P_INT_DECAY]
        ri0, ri1, ri2 = ri0 * decay, ri1 * decay, ri2 * decay
    else:
        ri0 += e0 * dt
        ri1 += e1 * dt
        ri2 += e2 * dt
    s[S_R_INT], s[S_R_INT + 1], s[S_R_INT + 2] = ri0, ri1, ri2
    kp, ki = sigma * p[P_ROT_KP], sigma * p[P_ROT_KI]
    wr0, wr1, wr2 = kp * e0 + ki * ri0, kp * e1 + ki * ri1, kp * e2 + ki * ri2
    if p[P_TORQUE_LOOP] != 0.0:
        ti0, ti1 = s[S_T_INT], s[S_T_INT + 1]
        if adaptive:
            decay = p[P_INT_DECAY]
            ti0, ti1 = ti0 * decay, ti1 * decay
        else:
            ti0 += mx * dt
            ti1 += my * dt
        s[S_T_INT], s[S_T_INT + 1] = ti0, ti1
        a0 = -sigma * (p[P_TORQUE_KP] * mx + p[P_TORQUE_KI] * ti0)
        a1 = -sigma * (p[P_TORQUE_KP] * my + p[P_TORQUE_KI] * ti1)
        # V_t about the tool's x and y axes, in the world: columns 0 and 1 of R.
        wr0, wr1, wr2 = (
            wr0 + xmat[0] * a0 + xmat[1] * a1,
            wr1 + xmat[3] * a0 + xmat[4] * a1,
            wr2 + xmat[6] * a0 + xmat[7] * a1,
        )
    w_norm = sqrt(wr0 * wr0 + wr1 * wr1 + wr2 * wr2)
    if w_norm > p[P_MAX_ROT_VELOCITY]:
        k = p[P_MAX_ROT_VELOCITY] / w_norm
        wr0, wr1, wr2 = wr0 * k, wr1 * k, wr2 * k
    return wr0, wr1, wr2


@_compiled
def _integrate_rotation_reference(
    s: FloatArray, p: FloatArray, wr0: float, wr1: float, wr2: float
) -> tuple[float, float, float, float]:
    """R_d, the quaternion (w, x, y, z), integrated over one step with the world angular
    velocity V_r (+ V_t) (3,) [rad/s]: dq = w q / 2, normalised. The step is refused when the
    new tool axis would leave max_tilt_deg around the start axis (a safety bound: an obstacle's
    push must not steer the tool into the arm's joint limits)."""
    qw, qx, qy, qz = s[S_QUAT_D], s[S_QUAT_D + 1], s[S_QUAT_D + 2], s[S_QUAT_D + 3]
    h = 0.5 * p[P_DT]
    qw, qx, qy, qz = (
        qw - h * (wr0 * qx + wr1 * qy + wr2 * qz),
        qx + h * (wr0 * qw + wr1 * qz - wr2 * qy),
        qy + h * (wr1 * qw + wr2 * qx - wr0 * qz),
        qz + h * (wr2 * qw + wr0 * qy - wr1 * qx),
    )
    qn = 1.0 / sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw * qn, qx * qn, qy * qn, qz * qn
    # The new tool axis (column 2 of R_d) against the start axis.
    cos_tilt = (
        2.0 * (qx * qz + qy * qw) * s[S_Z_START]
        + 2.0 * (qy * qz - qx * qw) * s[S_Z_START + 1]
        + (1.0 - 2.0 * (qx * qx + qy * qy)) * s[S_Z_START + 2]
    )
    if cos_tilt >= p[P_COS_MAX_TILT]:
        s[S_QUAT_D], s[S_QUAT_D + 1], s[S_QUAT_D + 2], s[S_QUAT_D + 3] = qw, qx, qy, qz
    return s[S_QUAT_D], s[S_QUAT_D + 1], s[S_QUAT_D + 2], s[S_QUAT_D + 3]


@_compiled
def _toward(
    s: FloatArray, gw: float, gx: float, gy: float, gz: float, fraction: float, max_angle: float
) -> bool:
    """Move the orientation set-point q_sp toward the goal quaternion g: by `fraction` of the
    way (fraction > 0), else by at most `max_angle` [rad], reaching g exactly when closer;
    whether it reached g."""
    pw, px, py, pz = s[S_Q_SP], s[S_Q_SP + 1], s[S_Q_SP + 2], s[S_Q_SP + 3]
    dot = pw * gw + px * gx + py * gy + pz * gz
    hw, hx, hy, hz = gw, gx, gy, gz
    if dot < 0.0:  # the same rotation, the short way round
        hw, hx, hy, hz, dot = -gw, -gx, -gy, -gz, -dot
    if fraction <= 0.0:
        angle = 2.0 * acos(min(dot, 1.0))
        if angle <= max_angle:
            s[S_Q_SP], s[S_Q_SP + 1], s[S_Q_SP + 2], s[S_Q_SP + 3] = gw, gx, gy, gz
            return True
        fraction = max_angle / angle
    qw = pw + fraction * (hw - pw)
    qx = px + fraction * (hx - px)
    qy = py + fraction * (hy - py)
    qz = pz + fraction * (hz - pz)
    qn = 1.0 / sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    qw, qx, qy, qz = qw * qn, qx * qn, qy * qn, qz * qn
    s[S_Q_SP], s[S_Q_SP + 1], s[S_Q_SP + 2], s[S_Q_SP + 3] = qw, qx, qy, qz
    return bool(qw == gw and qx == gx and qy == gy and qz == gz)


@_compiled
def _yield_setpoint(
    s: FloatArray, p: FloatArray, quat_meas: FloatArray, e0: float, e1: float, e2: float
) -> tuple[float, float, float]:
    """ADAPTIVE: the set-point deviation delta (3,) [m] moved toward (e0, e1, e2) = x - x_n (the
    measured position's offset from the nominal set-point) with time constant yield_tau, and
    the orientation set-point q_sp toward the measured orientation quat_meas (4,) (w first);
    both detach."""
    b = p[P_A_YIELD]
    d0 = s[S_DEV] + b * (e0 - s[S_DEV])
    d1 = s[S_DEV + 1] + b * (e1 - s[S_DEV + 1])
    d2 = s[S_DEV + 2] + b * (e2 - s[S_DEV + 2])
    s[S_DEV], s[S_DEV + 1], s[S_DEV + 2] = d0, d1, d2
    s[S_ATTACHED] = 0.0
    _toward(s, quat_meas[0], quat_meas[1], quat_meas[2], quat_meas[3], b, 0.0)
    s[S_ROT_ATTACHED] = 0.0
    return d0, d1, d2


@_compiled
def _return_setpoint(
    s: FloatArray, p: FloatArray, f_n: float, z0: float, z1: float, z2: float
) -> tuple[float, float, float, float, float, float]:
    """NORMAL / RECOVERY: the set-point deviation delta (3,) [m] shrunk toward 0 at most
    return_speed, or return_speed_contact in contact (f_n [N]) or within approach_distance of
    the nominal depth along the tool axis z (3,) (the tool must touch down gently), and the
    return velocity (3,) [m/s] that adds to v_d; it reattaches on reaching 0. Only called while
    detached."""
    dt = p[P_DT]
    d0, d1, d2 = s[S_DEV], s[S_DEV + 1], s[S_DEV + 2]
    rv0 = rv1 = rv2 = 0.0
    above = -(d0 * z0 + d1 * z1 + d2 * z2)
    speed = (
        p[P_RETURN_SPEED_CONTACT]
        if f_n > p[P_CONTACT_THRESHOLD] or above < p[P_APPROACH_DISTANCE]
        else p[P_RETURN_SPEED]
    )
    n_dev = sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if n_dev <= speed * dt:
        d0 = d1 = d2 = 0.0
        s[S_ATTACHED] = 1.0
    else:
        k = 1.0 - speed * dt / n_dev
        d0, d1, d2 = d0 * k, d1 * k, d2 * k
        k = -speed / n_dev
        rv0, rv1, rv2 = d0 * k, d1 * k, d2 * k
    s[S_DEV], s[S_DEV + 1], s[S_DEV + 2] = d0, d1, d2
    return d0, d1, d2, rv0, rv1, rv2


@_compiled
def _impedance_wrench(
    s: FloatArray,
    p: FloatArray,
    xmat: FloatArray,
    ep0: float,
    ep1: float,
    ep2: float,
    qw: float,
    qx: float,
    qy: float,
    qz: float,
    vd0: float,
    vd1: float,
    vd2: float,
    wd0: float,
    wd1: float,
    wd2: float,
    v0: float,
    v1: float,
    v2: float,
    w0: float,
    w1: float,
    w2: float,
    sigma: float,
    adaptive: bool,
) -> tuple[float, float, float, float, float, float]:
    """F_m = K_c e + D_c (v_d - v) (6,) [N, N*m], world.

    ep = x_sp - x (3,) [m] is the position error; the orientation error e_rot (3,) [rad] is the
    vee of the skew part of R_sp R^T, R_sp from the set-point quaternion q (w, x, y, z), R from
    xmat (9,) row-major. v_d (3,) [m/s] and w_d (3,) [rad/s] (V_r + V_t) are the desired
    velocities, v, w the measured ones. K_c = sigma (kc_trans, kc_rot), each error clipped so
    that the spring term stays within max_spring_force / max_spring_torque (counted in
    S_CLIPPED); D_c = max(sigma, damping_floor) (dc_trans, dc_rot). ADAPTIVE damps toward rest
    instead (v_d = 0: the held reference velocity would drive the soft arm) and brakes the tool
    above max_adaptive_speed: the safe-compliance departure from eq. 7.
    """
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rotation(xmat)
    # R_sp, row-major.
    c00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    c01 = 2.0 * (qx * qy - qz * qw)
    c02 = 2.0 * (qx * qz + qy * qw)
    c10 = 2.0 * (qx * qy + qz * qw)
    c11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    c12 = 2.0 * (qy * qz - qx * qw)
    c20 = 2.0 * (qx * qz - qy * qw)
    c21 = 2.0 * (qy * qz + qx * qw)
    c22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    eo0 = 0.5 * ((c20 * r10 + c21 * r11 + c22 * r12) - (c10 * r20 + c11 * r21 + c12 * r22))
    eo1 = 0.5 * ((c00 * r20 + c01 * r21 + c02 * r22) - (c20 * r00 + c21 * r01 + c22 * r02))
    eo2 = 0.5 * ((c10 * r00 + c11 * r01 + c12 * r02) - (c00 * r10 + c01 * r11 + c02 * r12))
    kt, kr = sigma * p[P_KC_TRANS], sigma * p[P_KC_ROT]
    s_d = sigma if sigma >= p[P_DAMPING_FLOOR] else p[P_DAMPING_FLOOR]
    dtr, drr = s_d * p[P_DC_TRANS], s_d * p[P_DC_ROT]
    e2 = (ep0 * ep0 + ep1 * ep1 + ep2 * ep2) * kt * kt
    if e2 > p[P_MAX_FORCE2]:
        k = p[P_MAX_SPRING_FORCE] / sqrt(e2)
        ep0, ep1, ep2 = ep0 * k, ep1 * k, ep2 * k
        s[S_CLIPPED] += 1.0
    e2 = (eo0 * eo0 + eo1 * eo1 + eo2 * eo2) * kr * kr
    if e2 > p[P_MAX_TORQUE2]:
        k = p[P_MAX_SPRING_TORQUE] / sqrt(e2)
        eo0, eo1, eo2 = eo0 * k, eo1 * k, eo2 * k
        s[S_CLIPPED] += 1.0
    if adaptive:
        speed = sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        s[S_ADAPTIVE_SPEED] = speed
        brake = 0.0
        if speed > p[P_MAX_ADAPTIVE_SPEED]:
            brake = p[P_SPEED_BRAKE] * (speed - p[P_MAX_ADAPTIVE_SPEED]) / speed
            s[S_BRAKED] += 1.0
        c = dtr + brake
        return (
            kt * ep0 - c * v0,
            kt * ep1 - c * v1,
            kt * ep2 - c * v2,
            kr * eo0 - drr * w0,
            kr * eo1 - drr * w1,
            kr * eo2 - drr * w2,
        )
    return (
        kt * ep0 + dtr * (vd0 - v0),
        kt * ep1 + dtr * (vd1 - v1),
        kt * ep2 + dtr * (vd2 - v2),
        kr * eo0 + drr * (wd0 - w0),
        kr * eo1 + drr * (wd1 - w1),
        kr * eo2 + drr * (wd2 - w2),
    )


@_compiled
def _update_posture(
    p: FloatArray, jac: FloatArray, q_posture: FloatArray, posture: FloatArray
) -> None:
    """The posture projector N = I - J^T (J J^T + lambda I)^-1 J from the arm's (6, n) part of
    jac (6, nv), into posture (2 n + 1, n): N kp, N kd and c = N kp q_posture [N*m]. The 6x6
    system is symmetric positive definite (lambda > 0): a Cholesky solve."""
    n = q_posture.shape[0]
    a = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            acc = 0.0
            for k in range(n):
                acc += jac[i, k] * jac[j, k]
            a[i, j] = acc
        a[i, i] += p[P_DAMPING_LAMBDA]
    # A = L L^T, L lower triangular (in place, below and on the diagonal).
    for j in range(6):
        acc = a[j, j]
        for k in range(j):
            acc -= a[j, k] * a[j, k]
        a[j, j] = sqrt(acc)
        for i in range(j + 1, 6):
            acc = a[i, j]
            for k in range(j):
                acc -= a[i, k] * a[j, k]
            a[i, j] = acc / a[j, j]
    # X = A^-1 J (6, n): forward then back substitution, column by column.
    x = np.empty((6, n))
    for c in range(n):
        for i in range(6):
            acc = jac[i, c]
            for k in range(i):
                acc -= a[i, k] * x[k, c]
            x[i, c] = acc / a[i, i]
        for i in range(5, -1, -1):
            acc = x[i, c]
            for k in range(i + 1, 6):
                acc -= a[k, i] * x[k, c]
            x[i, c] = acc / a[i, i]
    kp, kd = p[P_NULL_KP], p[P_NULL_KD]
    for i in range(n):
        for j in range(n):
            acc = 0.0
            for k in range(6):
                acc += jac[k, i] * x[k, j]
            v = (1.0 if i == j else 0.0) - acc
            posture[i, j] = v * kp
            posture[n + i, j] = v * kd
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += posture[i, j] * q_posture[j]
        posture[2 * n, i] = acc


@_compiled
def _limit_guard(
    s: FloatArray,
    p: FloatArray,
    limits: FloatArray,
    qpos: FloatArray,
    qvel: FloatArray,
    ctrl: FloatArray,
    soft: bool,
) -> None:
    """Add the joint-limit guard torque to ctrl (n,) [N*m] where a joint of qpos (n,) [rad] is
    within the zone (P_ZONE_SOFT when soft: out of NORMAL, else P_ZONE_NORMAL) of a limit: the
    spring limit_kp (zone - margin), stiffer by hard_limit_kp within hard_limit_zone, and the
    damper -limit_kd qd toward the limit only. A NaN joint counts as inside no zone (and makes
    ctrl NaN, which the runner reports)."""
    n = qpos.shape[0]
    zone = p[P_ZONE_SOFT] if soft else p[P_ZONE_NORMAL]
    hard = p[P_HARD_LIMIT_ZONE]
    inside = True
    very_near = False
    for j in range(n):
        low = qpos[j] - limits[0, j]
        high = limits[1, j] - qpos[j]
        if not (low >= zone and high >= zone):
            inside = False
        if low < hard or high < hard:
            very_near = True
    if inside:
        return
    for j in range(n):
        low = qpos[j] - limits[0, j]
        high = limits[1, j] - qpos[j]
        a = zone - low
        b = zone - high
        push = p[P_LIMIT_KP] * ((a if not a < 0.0 else 0.0) - (b if not b < 0.0 else 0.0))
        if very_near:
            a = hard - low
            b = hard - high
            push += p[P_HARD_LIMIT_KP] * ((a if not a < 0.0 else 0.0) - (b if not b < 0.0 else 0.0))
        qd = qvel[j]
        toward = (low < zone and qd < 0.0) or (high < zone and qd > 0.0)
        damp = -p[P_LIMIT_KD] * qd if toward else 0.0
        ctrl[j] += push + damp
    s[S_GUARDED] += 1.0


@_compiled
def step(
    s: FloatArray,
    p: FloatArray,
    limits: FloatArray,
    posture: FloatArray,
    q_posture: FloatArray,
    out: FloatArray,
    jac: FloatArray,
    qvel_all: FloatArray,
    qpos: FloatArray,
    qvel: FloatArray,
    bias: FloatArray,
    ctrl: FloatArray,
    ft: FloatArray,
    x: FloatArray,
    xmat: FloatArray,
    quat_meas: FloatArray,
    target_force: float,
    target_rate: float,
    p0: float,
    p1: float,
    p2: float,
    rv0: float,
    rv1: float,
    rv2: float,
    sigma: float,
    n0: float,
    n1: float,
    n2: float,
    n3: float,
    n4: float,
    n5: float,
    adaptive: bool,
    follow_path: bool,
) -> None:
    """One 1 ms control step: ctrl (n,) [N*m] for the arm motors, the log row into out (24,),
    the state s updated (module docstring for the arrays).

    jac (6, nv) is the tool point's Jacobian (mj_jacSite, translation rows first) and qvel_all
    (nv,) all velocities; qpos, qvel, bias (qfrc_bias) and ctrl are the arm's (n,) slices of
    MjData, ft (6,) the F/T sensor's reading, x (3,) [m] and xmat (9,) the tool site's position
    and rotation, quat_meas (4,) that rotation as a quaternion (filled by the caller in ADAPTIVE
    only, where it is read). target_force [N] and its rate [N/s] are along the tool axis; p
    (3,) [m] and rv (3,) [m/s] the VMP reference in the world frame; sigma the gain scale in
    [0, 1]; n (6,) [N, N*m] the sensor noise added to ft; adaptive: the mode is ADAPTIVE (the
    set-point yields); follow_path: in ADAPTIVE the primitive runs on (a contact loss), so the
    set-point yields along the tool axis only and stays on the path across the surface.

    The parts, in order (`sim_collect.controller`'s docstring): measured twist and filtered
    wrench, V_f and the force offset, V_r (+ V_t) and the orientation reference R_d, the
    set-point deviation of the mode transitions, the impedance wrench F_m, the joint torques
    with the limit guard.
    """
    nv = qvel_all.shape[0]
    # World twist of the tool point; the full Jacobian has zero columns for the dofs that do
    # not move the tool (sponge slide, table, tray, forearm).
    v0 = v1 = v2 = w0 = w1 = w2 = 0.0
    for k in range(nv):
        qd = qvel_all[k]
        v0 += jac[0, k] * qd
        v1 += jac[1, k] * qd
        v2 += jac[2, k] * qd
        w0 += jac[3, k] * qd
        w1 += jac[4, k] * qd
        w2 += jac[5, k] * qd
    # xmat[3 i + j] = R[i][j]: column j is tool axis j in the world.
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rotation(xmat)
    # The tool twist R^T (v, w) in the tool frame.
    out[6] = r00 * v0 + r10 * v1 + r20 * v2
    out[7] = r01 * v0 + r11 * v1 + r21 * v2
    out[8] = r02 * v0 + r12 * v1 + r22 * v2
    out[9] = r00 * w0 + r10 * w1 + r20 * w2
    out[10] = r01 * w0 + r11 * w1 + r21 * w2
    out[11] = r02 * w0 + r12 * w1 + r22 * w2
    fx, fy, f_n, mx, my, mz = _filtered_wrench(s, p, ft, r20, r21, r22, n0, n1, n2, n3, n4, n5)
    out[0], out[1], out[2], out[3], out[4], out[5] = fx, fy, f_n, mx, my, mz
    x0, x1, x2 = x[0], x[1], x[2]
    out[12], out[13], out[14] = x0, x1, x2
    for k in range(9):
        out[15 + k] = xmat[k]
    z0, z1, z2 = r02, r12, r22  # tool axis (world)
    threshold = p[P_CONTACT_THRESHOLD]

    # A side face met in a contact-loss spell: back up to the path until a surface is met.
    # (Only in such a spell or while backing up: elsewhere a touch latches and clears nothing.)
    if f_n > threshold and (follow_path or s[S_SIDE_RETRACT] != 0.0):
        side = fx * fx + fy * fy > p[P_SIDE_RATIO2] * f_n * f_n
        if follow_path and side:
            s[S_SIDE_RETRACT] = 1.0
            s[S_SIDE_UNTIL] = s[S_STEPS] + p[P_SIDE_STEPS]
        elif not side:
            s[S_SIDE_RETRACT] = 0.0
    if s[S_SIDE_RETRACT] != 0.0 and s[S_STEPS] >= s[S_SIDE_UNTIL]:
        s[S_SIDE_RETRACT] = 0.0  # search again: the path may be back over the top

    # V_f and the force offset o: the nominal set-point is x_n = ref_pos + o.
    v_f, o0, o1, o2 = _force_loop(
        s, p, target_force, target_rate, f_n, p0 - x0, p1 - x1, p2 - x2, z0, z1, z2, sigma, adaptive
    )
    s[S_SIGMA_PREV] = sigma

    # V_r (+ V_t) and the orientation reference R_d: in contact only.
    if f_n > threshold and sigma > 0.0:
        # In ADAPTIVE the measured force is the disturbance's, not the surface's: hold the
        # friction fit and the normal estimate.
        if not adaptive:
            _update_contact_normal(s, p, xmat, fx, fy, f_n, v0, v1, v2)
        wr0, wr1, wr2 = _rotation_velocity(s, p, xmat, mx, my, sigma, adaptive)
        qw, qx, qy, qz = _integrate_rotation_reference(s, p, wr0, wr1, wr2)
    else:
        wr0 = wr1 = wr2 = 0.0
        qw, qx, qy, qz = s[S_QUAT_D], s[S_QUAT_D + 1], s[S_QUAT_D + 2], s[S_QUAT_D + 3]

    # The set-point deviation delta of the mode transitions, and v_d.
    if adaptive:
        e0, e1, e2 = x0 - p0 - o0, x1 - p1 - o1, x2 - p2 - o2
        if follow_path:
            en = e0 * z0 + e1 * z1 + e2 * z2
            e0, e1, e2 = en * z0, en * z1, en * z2
        d0, d1, d2 = _yield_setpoint(s, p, quat_meas, e0, e1, e2)
        vd0 = vd1 = vd2 = 0.0  # damped toward rest (see _impedance_wrench)
    else:
        if s[S_ATTACHED] != 0.0:
            d0, d1, d2 = s[S_DEV], s[S_DEV + 1], s[S_DEV + 2]
            dv0 = dv1 = dv2 = 0.0
        else:
            d0, d1, d2, dv0, dv1, dv2 = _return_setpoint(s, p, f_n, z0, z1, z2)
        if s[S_ROT_ATTACHED] == 0.0:
            # Turn q_sp toward R_d at most return_rot_speed; reattach on reaching it.
            reached = _toward(s, qw, qx, qy, qz, 0.0, p[P_RET_ROT_STEP])
            s[S_ROT_ATTACHED] = 1.0 if reached else 0.0
        # v_d = V_VMP + V_f (along the tool axis) + the set-point's return velocity.
        vd0 = rv0 + v_f * z0 + dv0
        vd1 = rv1 + v_f * z1 + dv1
        vd2 = rv2 + v_f * z2 + dv2
    if s[S_ROT_ATTACHED] == 0.0:
        qw, qx, qy, qz = s[S_Q_SP], s[S_Q_SP + 1], s[S_Q_SP + 2], s[S_Q_SP + 3]

    # F_m with x_sp = x_n + delta.
    f0, f1, f2, t0, t1, t2 = _impedance_wrench(
        s,
        p,
        xmat,
        p0 + o0 + d0 - x0,
        p1 + o1 + d1 - x1,
        p2 + o2 + d2 - x2,
        qw,
        qx,
        qy,
        qz,
        vd0,
        vd1,
        vd2,
        wr0,
        wr1,
        wr2,
        v0,
        v1,
        v2,
        w0,
        w1,
        w2,
        sigma,
        adaptive,
    )

    # The joint torques: J^T F_m + qfrc_bias + the null-space posture torque
    # tau_posture = c - (N kp) q - (N kd) qd (projector every POSTURE_EVERY steps), then the
    # joint-limit guard (its wider zone when soft: out of NORMAL).
    n = ctrl.shape[0]
    if s[S_STEPS] % POSTURE_EVERY == 0.0:
        _update_posture(p, jac, q_posture, posture)
    s[S_STEPS] += 1.0
    for j in range(n):
        tau = (
            jac[0, j] * f0
            + jac[1, j] * f1
            + jac[2, j] * f2
            + jac[3, j] * t0
            + jac[4, j] * t1
            + jac[5, j] * t2
        )
        kq = 0.0
        kd = 0.0
        for k in range(n):
            kq += posture[j, k] * qpos[k]
            kd += posture[n + j, k] * qvel[k]
        ctrl[j] = tau + bias[j] + posture[2 * n, j] - kq - kd
    _limit_guard(s, p, limits, qpos, qvel, ctrl, adaptive or sigma < 1.0)
