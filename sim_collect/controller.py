"""The reference adaptive force-impedance controller (DESIGN.md "Control"), run at 1 kHz.

Each step, with sigma the gain scale of `export.runtime.gain_law`:
- F/T: sensor wrench minus the tool's weight (gravity compensation), first-order low-pass.
  `force_tool` is the force the tool exerts on the surface in the tool frame, so pressing along
  the tool axis gives force_tool[2] > 0 (the sign of `target_force.z`).
- V_f: PID on the normal force error (target - force_tool[2]) along the tool axis, plus a
  feed-forward of the target's rate through the nominal contact compliance; integrated into an
  offset of the reference along the tool axis (bounded).
- V_r: PID on the angle between the tool axis and the contact normal estimated from the measured
  force with its friction part removed; the friction coefficient comes from an online recursive
  least-squares fit of tangential against normal force.
- V_t (optional, zero gains by default): PID turning the tool to null the contact torque.
- Impedance: F_m = K_c (x_d - x) + D_c (v_d - v), in world coordinates at the tool point, with
  x_d = VMP position + force offset, v_d = V_VMP + V_f and R_d integrated from V_r + V_t. The
  inertia term M_c (a_d - a) of DESIGN.md is left out (M_c = 0): it needs a measured
  acceleration, and the wiping accelerations are small.
- tau = J^T F_m + qfrc_bias + (I - J^T (J J^T + lambda I)^-1 J) tau_posture; motor limits clip.

Mode transitions (the set-point, not only the gains, changes with the mode), so that leaving the
soft mode never slams the tool back onto its path:
- The impedance set-point is x_sp = x_n + delta with x_n = VMP position + force offset (the
  nominal set-point) and delta (3,) [m] a deviation; the orientation set-point is q_sp, or the
  nominal R_d when attached. In NORMAL, delta = 0 and q_sp = R_d: the law above, unchanged.
- ADAPTIVE (`adaptive=True`): the robot yields. delta follows the measured position
  (x_n + delta -> x with time constant `yield_tau`) and q_sp the measured orientation, so the
  impedance error is bled off instead of stored; the force, orientation and torque integrators
  decay with `integrator_decay_tau`. Nothing winds up while a person holds the arm.
- RECOVERY (and NORMAL until reattached): delta shrinks toward 0 at most `return_speed` [m/s],
  slowed to `return_speed_contact` in contact (sliding back fast raises the friction force) and
  within `approach_distance` of the nominal depth (the tool touches down slowly); q_sp turns
  toward R_d at most `return_rot_speed` [rad/s]; meanwhile the gains grow by eq. (8). The
  desired velocity includes that return velocity. While delta != 0 and out of contact the force
  loop may ease but not press deeper (pressing into the air would only wind up the offset). In
  ADAPTIVE the friction fit and the normal estimate hold (the force is the disturbance's).
- RECOVERY pace (`recovery_pace`, a departure from the paper, whose primitive resumes at full
  pace): the movement primitive advances at sigma times its pace, its velocity and the target
  force's rate scaled by sigma (`sim_collect.runner`), so the path speeds up with the gains.
  Why: at full pace a soft arm lags its moving set-point, and as the gains grow the spring
  pulls it after the path; the catch-up (up to 0.3 m/s along the path, the tool bouncing
  4-8 mm over the surface and touching down at 0.1 m/s) re-raised the flag. Closed loop with
  bundle sim2 of `make all` (14 s episodes, event at 3 s): on the seeds it was chosen on
  (500-539) back in NORMAL in time 21 -> 24 of 32 events and ADAPTIVE entries per event
  1.88 -> 1.72; with the contact-loss rule's lift-off disarm as well, on unseen seeds
  (200-219, 700-739) back in time 37 -> 37 of 45 and entries 1.78 -> 1.62. Open-loop episodes
  (training data) never leave NORMAL and are unchanged.
- Contact-loss pace (`contact_loss_pace`, also a departure): when the contact-loss rule alone
  put the arm into ADAPTIVE (`Detection.trigger`), nothing pushes on the tool, so the primitive
  runs on at full pace, in ADAPTIVE and the RECOVERY after it, until the tool has touched a
  surface again for 20 ms or another rule flags (`sim_collect.runner`); in that ADAPTIVE the
  set-point yields along the tool axis only (`follow_path`), so it stays on the path across
  the surface. Why: holding the path kept a tool that wiped over a table's edge out there;
  RECOVERY's force loop then pushed it down beside the table, and climbing the chamfer back
  re-raised the learned flag every 1.5-2.5 s (table_edge, bundle sim2, closed-loop seeds
  9 100 000-019: 19 of 20 events never back on the top in 14 s). Measured on seeds no choice
  was made on (`tests/bench/bench_closed_loop.py --seeds 40 --seed 9300000`, 200 episodes of
  10 s): table_edge events back on the top and in NORMAL in time 0/0 -> 7/7 (still 3.2 ADAPTIVE
  entries per event: the chamfer), the other four scenarios unchanged except contact_loss,
  whose tool finds the dropped table 0.2 s later (median 1.19 -> 1.39 s: the path runs on
  while it searches). Yielding across the surface too kept the force loop from pressing down
  until the set-point had come back, 0.6 s later over a dropped table; running on after the
  touch-down dragged the soft tool after the path and lifted it off again.
- Side touch (`side_touch_ratio`, `side_retract_s`, also a departure): in such a spell a touch
  that pushes sideways more than side_touch_ratio times F_n is a side face, not the surface;
  from it the force offset returns to the path (at most max_force_velocity, no deeper search)
  for up to side_retract_s, or until a touch that is not sideways. Why: past a table's edge the
  force loop searched 20-35 mm below the top, and when the path came back the sponge met the
  chamfer from beside; that touch ended the pace, the learned score flagged the climb, ADAPTIVE
  held the tool below the top and the loop repeated every 1.5 s (table_edge, bundle sim2_p,
  9 of the 12 events of seeds 9 500 004- step 5 never back on the top in 10 s; 1 of 12 with
  the rule, on which it was chosen, after trying and dropping a memory of touched ground, which
  also stopped the search over a dropped table). A dropped table is touched along the tool
  axis, so it is unchanged. Measured on seeds no choice was made on
  (`tests/bench/bench_closed_loop.py --seeds 40 --seed 9600000`, bundle sim2_p): table_edge
  back on the top and in NORMAL in time 8/8 -> 21/21 judgeable events, ADAPTIVE entries per
  event 3.20 -> 1.70, chatter 88 -> 28; the other four scenarios identical; all 1.79 -> 1.48.
  On 9 700 000-199: table_edge 9/9 -> 24/24, 3.15 -> 1.38; contact_loss 26/26 -> 25/25 judgeable,
  1.05 -> 1.02; the rest identical; all 1.75 -> 1.39.
- Stiffness feed-forward (`stiffness_feedforward`, also a departure): eq. 8 grows K_c and the
  force PID's gains together, so a force-loop depth set while the spring was soft presses
  harder by itself as sigma grows (F = sigma K_c e_n); the PID, scaled by sigma too, takes it
  back slowly. While RECOVERY grows sigma and the tool presses harder than the target, the
  depth e_n of the set-point along the tool axis is scaled by sigma_prev / sigma each step (the
  spring's push stays what the force loop made it), as the target's rate is fed forward. Why:
  a tool back on the table at sigma 0.1-0.3 reached 20 N against a 10 N target, its score
  fell to -35 nat and the learned flag re-entered ADAPTIVE (collision seed 9 900 080: NORMAL
  3.9 s after the release, 2.4 s with it). Only pressing harder than the target: over all
  contact it also eased the light contact of a tool still pulled up in dragging, which stayed
  in the air longer and re-flagged (3 more re-entries on 9 900 002- step 5). Chosen on
  9 900 000-199 (`tests/bench/bench_closed_loop.py --seeds 40 --seed 9900000`, bundle
  sim2_p: back in time 66/73 -> 68/73, entries per event 1.43 -> 1.41); measured on
  10 200 000-199, where nothing was chosen: back 65/67 -> 66/67, entries 1.40 -> 1.38, chatter
  80 -> 76 (collision 1.59 -> 1.56, blocking 1.49 -> 1.44, contact_loss 24/25 -> 25/25 and
  1.02 -> 1.00, dragging and table_edge identical). NORMAL keeps sigma at 1, so open-loop
  episodes and the training data are unchanged.
- Safe compliance (a departure from eq. 7, which takes every gain to 0 in ADAPTIVE): the
  damping never drops below `damping_floor` of its k_max value, D = max(sigma, floor) D_max,
  and in ADAPTIVE it damps toward rest (v_d = 0), so a released pull or a bounced contact
  does not fling an undamped arm; above `max_adaptive_speed` an extra brake
  `speed_brake` (|v| - v_max) opposes the tool's motion. Stiffness still goes to 0 by eq. 7.
- Joint-limit guard: within `limit_zone` [rad] of a joint limit (out of NORMAL, i.e. ADAPTIVE
  or sigma < 1) or `normal_limit_zone` (in NORMAL) a spring-damper torque
  `limit_kp` (zone - margin) - `limit_kd` qd pushes the joint back, so a person dragging the
  soft arm cannot drive it into a limit, nor an obstacle that blocks the stiff arm (seed
  4 100 166 of the test suite: blocking on a 17-degree slope drove a joint into its limit in
  NORMAL before the guard acted there). Normal wiping never comes within normal_limit_zone
  (checked on the 160 training and 242 calibration episodes: the guard adds nothing outside
  its zone), so normal episodes and the training data are unchanged. Within
  `hard_limit_zone` of a limit, in any mode, the spring stiffens by `hard_limit_kp`: in open
  loop a person pulling the stiff arm toward the robot base drove the elbow 0.5 mrad past its
  limit against the normal zone's 10 N*m (dragging on a slope, seed 9 500 061 of the 200-seed
  sweep `tests/bench/bench_stability.py`); no episode of the make suites comes that close.
- Always: the spring terms are bounded, |K_c (x_sp - x)| <= `max_spring_force` and
  |K_rot e_rot| <= `max_spring_torque` (error clipped), so a blocked or displaced tool is pushed
  with a bounded force at any stiffness; in normal wiping the bound is never reached.
"""

from __future__ import annotations

import math
import operator
import struct
from dataclasses import asdict, dataclass, field
from math import sqrt
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from export.runtime.gain_law import GainLaw
from sim_collect.nullspace import PostureProjector
from sim_collect.scene import JOINT_LOWER, JOINT_UPPER, N_JOINTS, SPONGE_STIFFNESS, TIMESTEP

FloatArray = NDArray[np.float64]
# Python floats into float64 arrays in one call (numpy's per-element boxing costs more).
_PACK6 = struct.Struct("6d").pack_into
_PACK12 = struct.Struct("12d").pack_into
_LOWER: list[float] = JOINT_LOWER.tolist()
_UPPER: list[float] = JOINT_UPPER.tolist()
_lt = operator.lt
_DT = TIMESTEP  # s, the control period
# rad: the joint-limit guard's quick test keeps this far inside its zone, far above the
# rounding of q - limit (~1e-16 rad), so that it never skips a joint the exact test would catch.
_GUARD_SLACK = 1e-9


@dataclass(frozen=True)
class ControllerConfig:
    """Gains at k_max (SI units) and filter constants of the reference controller."""

    kc_trans: float = 2500.0  # N/m
    kc_rot: float = 100.0  # N*m/rad
    dc_trans: float = 150.0  # N*s/m
    dc_rot: float = 4.0  # N*m*s/rad
    force_kp: float = 0.03  # (m/s)/N
    force_ki: float = 0.08  # (m/s)/(N*s)
    force_kd: float = 0.0  # (m/s)/(N/s)
    force_feedforward: bool = True
    max_force_velocity: float = 0.15  # m/s
    max_force_offset: float = 0.06  # m
    rot_kp: float = 1.0  # (rad/s)/rad
    rot_ki: float = 0.0  # (rad/s)/(rad*s)
    rot_kd: float = 0.0
    max_rot_velocity: float = 0.8  # rad/s
    rot_deadband_deg: float = 3.0  # no V_r below this angle between tool axis and normal
    max_tilt_deg: float = 25.0  # bound of the orientation reference around the start axis
    torque_kp: float = 0.0  # (rad/s)/(N*m), optional V_t
    torque_ki: float = 0.0
    contact_threshold: float = 2.0  # N: V_r and the friction fit run above this normal force
    min_slide_speed: float = 0.05  # m/s: the normal estimate updates only while sliding
    normal_filter_tau: float = 0.15  # s, low-pass of the estimated contact normal
    force_int_limit: float = 2.0  # N*s, anti-windup of the force integrator
    force_hold_distance: float = 0.03  # m: no deeper pressing while this far off the path
    ft_filter_tau: float = 0.008  # s, first-order F/T low-pass (20 Hz)
    null_kp: float = 8.0  # N*m/rad
    null_kd: float = 1.0  # N*m*s/rad
    damping_lambda: float = 1e-3
    friction_forgetting: float = 0.999
    friction_init: float = 0.3
    yield_tau: float = 0.02  # s: ADAPTIVE set-point follows the measured pose this fast
    integrator_decay_tau: float = 0.1  # s: ADAPTIVE decay of the PID integrators
    return_speed: float = 0.1  # m/s: bounded return of the set-point to the path, off contact
    return_speed_contact: float = 0.04  # m/s: the same in contact or near the surface
    approach_distance: float = 0.02  # m: "near" = this close to the nominal depth
    return_rot_speed: float = 0.5  # rad/s: bounded return of the orientation set-point
    max_spring_force: float = 60.0  # N: bound of |K_c (x_sp - x)|
    max_spring_torque: float = 12.0  # N*m: bound of |K_rot e_rot|
    damping_floor: float = 0.2  # fraction of dc_trans / dc_rot kept at any sigma (not eq. 7)
    limit_zone: float = 0.2  # rad: the joint-limit guard acts this close to a limit
    # rad: the zone in NORMAL (stiff wiping): 0.2 rad is entered by one of the 160 normal
    # training episodes (slope seed 97), which must stay as they were.
    normal_limit_zone: float = 0.05
    limit_kp: float = 200.0  # N*m/rad
    limit_kd: float = 10.0  # N*m*s/rad (toward the limit only)
    # rad: in any mode, within this of a limit the guard's spring stiffens by hard_limit_kp
    # (a person pulling the stiff arm, open-loop dragging seed 9 500 061, beat the 10 N*m the
    # normal zone gives at the limit). No make-suite episode comes this close (the closest:
    # 0.041 rad, blocking seed 4 000 144 of the test suite), so they are unchanged.
    hard_limit_zone: float = 0.02
    hard_limit_kp: float = 2000.0  # N*m/rad
    max_adaptive_speed: float = 0.25  # m/s: ADAPTIVE brakes the tool above this speed
    speed_brake: float = 400.0  # N*s/m: brake gain on the speed above max_adaptive_speed
    # RECOVERY runs the movement primitive at sigma times its pace (see the module docstring).
    recovery_pace: bool = True
    # ADAPTIVE entered on the contact-loss rule alone keeps the primitive at full pace, through
    # the RECOVERY after it, until the tool touches again or another rule flags (module docstring).
    contact_loss_pace: bool = True
    # A touch in such a spell that pushes sideways more than this times F_n is a side face (a
    # table's edge met from beside), not the surface: the force offset returns to the path
    # until the tool is loaded on a surface again (module docstring). inf: off.
    side_touch_ratio: float = 1.0
    side_retract_s: float = 1.0  # s: the longest return to the path after a side touch
    # RECOVERY, pressing harder than the target: as sigma grows, the set-point's depth along
    # the tool axis shrinks so that the spring's push sigma K_c e_n stays what the force loop
    # made it (module docstring, "stiffness feed-forward"). False: eq. 8 alone.
    stiffness_feedforward: bool = True
    gain_law: GainLaw = field(default_factory=GainLaw)

    def to_json(self) -> dict[str, Any]:
        """Plain dict (metadata "gains")."""
        return asdict(self)


class ReferenceController:
    """Computes and applies the joint torques of one control step on (model, data).

    `step()` must be called between `mujoco.mj_step1` and `mujoco.mj_step2`, so that the
    kinematics match the state the torques act on. After a step, `force_tool` (3,),
    `torque_tool` (3,) [N, N*m] hold the filtered wrench, `velocity_tool` (6,) the tool twist
    [m/s, rad/s] in the tool frame, `sample` the step's log row (wrench, twist, tool position
    and rotation matrix as 24 floats) and `mu` the fitted friction coefficient.
    """

    # Slots: at 1 kHz the attribute and method look-ups of a plain instance of this many
    # attributes (a dict without shared keys) cost a few % of the step. "__dict__" keeps
    # instances open to other attributes (the benches wrap `step` on the instance).
    __slots__ = (
        "_J",
        "__dict__",
        "_a_ft",
        "_a_n",
        "_a_yield",
        "_attached",
        "_bias",
        "_contact_threshold",
        "_cos_max_tilt",
        "_ctrl",
        "_damping_floor",
        "_dc_rot",
        "_dc_trans",
        "_deadband",
        "_dev",
        "_f_err_prev",
        "_f_int",
        "_ff_gain",
        "_fm",
        "_fm_mv",
        "_ft",
        "_ft_to_tool",
        "_guard_zones",
        "_hold_err2",
        "_int_decay",
        "_jac",
        "_jac_t",
        "_jacp",
        "_jacr",
        "_kc_rot",
        "_kc_trans",
        "_max_force2",
        "_max_offset",
        "_max_rot_velocity",
        "_max_spring_force",
        "_max_spring_torque",
        "_max_torque2",
        "_n_hat",
        "_offset",
        "_p_rls",
        "_posture",
        "_q_sp",
        "_qpos",
        "_quat_d",
        "_quat_meas",
        "_qvel",
        "_qvel_all",
        "_r_int",
        "_ret_rot_step",
        "_rot_attached",
        "_rot_ki",
        "_rot_kp",
        "_side_ratio2",
        "_side_retract",
        "_side_steps",
        "_side_until",
        "_sigma_prev",
        "_state_mv",
        "_steps",
        "_stiffness_ff",
        "_t_int",
        "_tau",
        "_tau_arm",
        "_tool_com_z",
        "_tool_mass",
        "_torque_loop",
        "_twist",
        "_weight_z",
        "_wrench",
        "_x",
        "_xmat",
        "_z_start",
        "adaptive_speed",
        "braked_steps",
        "clipped_steps",
        "config",
        "d",
        "force_tool",
        "guarded_steps",
        "m",
        "mu",
        "q_posture",
        "sample",
        "site_id",
        "state",
        "torque_tool",
        "velocity_tool",
    )

    def __init__(
        self, model: mujoco.MjModel, data: mujoco.MjData, config: ControllerConfig | None = None
    ) -> None:
        self.config = config if config is not None else ControllerConfig()
        self.m, self.d = model, data
        cfg = self.config
        self.site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tool")
        ft_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "ft")
        ft_body = int(model.site_bodyid[ft_site])
        self._x = data.site_xpos[self.site_id]
        self._xmat = data.site_xmat[self.site_id]
        self._qpos = data.qpos[:N_JOINTS]
        self._qvel = data.qvel[:N_JOINTS]
        self._qvel_all = data.qvel
        self._bias = data.qfrc_bias[:N_JOINTS]
        self._ctrl = data.ctrl[:N_JOINTS]
        self._ft = data.sensordata[0:6]
        self._jac = np.zeros((6, model.nv))
        self._jacp = self._jac[:3]
        self._jacr = self._jac[3:]
        self._jac_t = self._jac.T
        self._J = self._jac[:, :N_JOINTS]
        self._twist = np.zeros(6)
        self._tau = np.zeros(model.nv)
        self._tau_arm = self._tau[:N_JOINTS]
        # Tool load below the sensor: its mass and centre of mass along the tool axis.
        mujoco.mj_forward(model, data)
        self._tool_mass = float(model.body_subtreemass[ft_body])
        com = data.subtree_com[ft_body] - data.site_xpos[ft_site]
        self._tool_com_z = float(data.site_xmat[ft_site].reshape(3, 3)[:, 2] @ com)
        self._ft_to_tool = float(model.site_pos[self.site_id][2] - model.site_pos[ft_site][2])
        self._weight_z = float(model.opt.gravity[2]) * self._tool_mass
        k_series = 1.0 / (1.0 / cfg.kc_trans + 1.0 / SPONGE_STIFFNESS)
        self._ff_gain = 1.0 / k_series if cfg.force_feedforward else 0.0
        self._a_ft = TIMESTEP / (cfg.ft_filter_tau + TIMESTEP)
        self._a_n = TIMESTEP / (cfg.normal_filter_tau + TIMESTEP)
        self._deadband = math.sin(math.radians(cfg.rot_deadband_deg))
        self._hold_err2 = cfg.force_hold_distance**2
        self._side_retract = False  # a side face was met in a contact-loss spell
        self._side_ratio2 = cfg.side_touch_ratio**2
        self._side_steps = round(cfg.side_retract_s / TIMESTEP)
        self._side_until = 0
        self._stiffness_ff = cfg.stiffness_feedforward
        self._sigma_prev = 1.0  # sigma of the last step (the stiffness feed-forward)
        self._cos_max_tilt = math.cos(math.radians(cfg.max_tilt_deg))
        self._max_force2 = cfg.max_spring_force * cfg.max_spring_force
        self._max_torque2 = cfg.max_spring_torque * cfg.max_spring_torque
        self._z_start = [0.0, 0.0, -1.0]
        self.q_posture = data.qpos[:N_JOINTS].copy()
        # state = force_tool (3), torque_tool (3), velocity_tool (6): one row of the log.
        self.state = np.zeros(12)
        self.force_tool = self.state[0:3]
        self.torque_tool = self.state[3:6]
        self.velocity_tool = self.state[6:12]
        self._state_mv = self.state.data  # writable buffers for _PACK*
        self._wrench = (0.0,) * 6
        self.sample: tuple[float, ...] = (0.0,) * 24
        self.mu = cfg.friction_init
        self._p_rls = 10.0
        self._offset = (0.0, 0.0, 0.0)
        self._f_int = 0.0
        self._f_err_prev = 0.0
        self._r_int = (0.0, 0.0, 0.0)
        self._t_int = (0.0, 0.0)
        self._n_hat = (0.0, 0.0, 1.0)
        self._quat_d = [1.0, 0.0, 0.0, 0.0]
        self._fm = np.zeros(6)
        self._fm_mv = self._fm.data
        self._posture = PostureProjector(N_JOINTS, cfg.damping_lambda, cfg.null_kp, cfg.null_kd)
        self._steps = 0
        self._a_yield = TIMESTEP / (cfg.yield_tau + TIMESTEP)
        self._int_decay = math.exp(-TIMESTEP / cfg.integrator_decay_tau)
        self._ret_rot_step = cfg.return_rot_speed * TIMESTEP
        self._quat_meas = np.zeros(4)
        # Set-point deviation from the nominal (mode transitions, see the module docstring).
        self._dev = (0.0, 0.0, 0.0)
        self._attached = True
        self._q_sp = [1.0, 0.0, 0.0, 0.0]
        self._rot_attached = True
        self.clipped_steps = 0  # steps where a spring bound was active
        self.braked_steps = 0  # ADAPTIVE steps where the speed brake was active
        # Tool speed [m/s] of the last ADAPTIVE step (the mode machine's rest test reads it).
        self.adaptive_speed = 0.0
        self.guarded_steps = 0  # steps where the joint-limit guard acted
        # Gains and bounds read every step, as attributes of their own (the config is frozen).
        self._contact_threshold = cfg.contact_threshold
        self._torque_loop = bool(cfg.torque_kp or cfg.torque_ki)
        self._rot_kp, self._rot_ki = cfg.rot_kp, cfg.rot_ki
        self._max_rot_velocity = cfg.max_rot_velocity
        self._max_offset = cfg.max_force_offset
        self._kc_trans, self._kc_rot = cfg.kc_trans, cfg.kc_rot
        self._dc_trans, self._dc_rot = cfg.dc_trans, cfg.dc_rot
        self._damping_floor = cfg.damping_floor
        self._max_spring_force = cfg.max_spring_force
        self._max_spring_torque = cfg.max_spring_torque
        # The joint-limit guard's zones, NORMAL (index 0) and soft (1), with their quick-test
        # bounds (N_JOINTS,) [rad].
        self._guard_zones: tuple[tuple[float, list[float], list[float]], ...] = tuple(
            (
                zone,
                [lo + zone + _GUARD_SLACK for lo in _LOWER],
                [hi - zone - _GUARD_SLACK for hi in _UPPER],
            )
            for zone in (cfg.normal_limit_zone, cfg.limit_zone)
        )
        self.reset_reference()

    # ------------------------------------------------------------------ state

    def reset_reference(self) -> None:
        """Take the current tool pose as the orientation reference; clear integrators."""
        mujoco.mj_kinematics(self.m, self.d)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, self._xmat)
        self._quat_d = quat.tolist()
        z = self._xmat.reshape(3, 3)[:, 2]
        n0, n1, n2 = (-z).tolist()
        self._n_hat = (n0, n1, n2)
        self._z_start = z.tolist()
        self._offset = (0.0, 0.0, 0.0)
        self._f_int = 0.0
        self._r_int = (0.0, 0.0, 0.0)
        self._t_int = (0.0, 0.0)
        self._wrench = (0.0,) * 6
        self.state[:] = 0.0
        self._dev = (0.0, 0.0, 0.0)
        self._attached = True
        self._q_sp = list(self._quat_d)
        self._rot_attached = True

    @property
    def rotation_reference(self) -> FloatArray:
        """(3, 3) desired tool orientation in the world frame."""
        out = np.zeros(9)
        mujoco.mju_quat2Mat(out, np.array(self._quat_d))
        return out.reshape(3, 3)

    @property
    def force_offset(self) -> FloatArray:
        """(3,) [m] world offset of the reference along the tool axis built by the force loop."""
        return np.array(self._offset)

    @property
    def setpoint_deviation(self) -> FloatArray:
        """(3,) [m] world offset of the impedance set-point from the nominal one (0 when
        attached)."""
        return np.array(self._dev)

    @property
    def attached(self) -> bool:
        """Whether the set-point is back on the nominal path and orientation."""
        return self._attached and self._rot_attached

    @property
    def normal_estimate(self) -> FloatArray:
        """(3,) world contact normal estimated from force and friction (filtered)."""
        return np.array(self._n_hat)

    # ------------------------------------------------------------------ control step

    def step(
        self,
        target_force: float,
        target_rate: float,
        ref_pos: list[float],
        ref_vel: list[float],
        sigma: float,
        noise: list[float] | None = None,
        adaptive: bool = False,
        follow_path: bool = False,
    ) -> None:
        """One 1 ms control step; writes data.ctrl for the arm motors.

        target_force [N] and its rate [N/s] along the tool axis; ref_pos (3,) [m] and ref_vel (3,)
        [m/s] the VMP reference in the world frame; sigma the gain scale in [0, 1]; noise (6,)
        [N, N*m] added to the raw F/T reading (sensor noise); adaptive: the mode is ADAPTIVE (the
        set-point yields); follow_path: in ADAPTIVE the primitive runs on (a contact loss,
        `contact_loss_pace`), so the set-point yields along the tool axis only and stays on the
        path across the surface. Small vectors are Python floats here: at 1 kHz numpy's
        per-call cost would dominate. The matrix products stay numpy (BLAS) calls, into
        preallocated arrays, so the numbers are the same as with plain numpy expressions;
        ndarray.dot rather than np.dot / @ (the same products, without the ~0.7 us dispatch of
        the function forms).

        The parts, in order (module docstring): measured twist and filtered wrench, V_f and the
        force offset, V_r (+ V_t) and the orientation reference R_d, the set-point deviation of
        the mode transitions, the impedance wrench F_m, the joint torques with the limit guard.
        """
        mujoco.mj_jacSite(self.m, self.d, self._jacp, self._jacr, self.site_id)
        # rot[3 i + j] = R[i][j]: column j is tool axis j in the world.
        rot: list[float] = self._xmat.tolist()
        # World twist of the tool point; the full (contiguous) Jacobian has zero columns for the
        # dofs that do not move the tool (sponge slide, table, tray, forearm).
        v0, v1, v2, w0, w1, w2 = self._jac.dot(self._qvel_all, self._twist).tolist()
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
        # The tool twist R^T (v, w) in the tool frame.
        twist_tool = (
            r00 * v0 + r10 * v1 + r20 * v2,
            r01 * v0 + r11 * v1 + r21 * v2,
            r02 * v0 + r12 * v1 + r22 * v2,
            r00 * w0 + r10 * w1 + r20 * w2,
            r01 * w0 + r11 * w1 + r21 * w2,
            r02 * w0 + r12 * w1 + r22 * w2,
        )
        wrench = self._filtered_wrench(rot, noise)
        _PACK12(self._state_mv, 0, *wrench, *twist_tool)
        x0, x1, x2 = self._x.tolist()
        # One log row: wrench (6), twist (6) in the tool frame, position (3), rotation (9).
        self.sample = (*wrench, *twist_tool, x0, x1, x2, *rot)
        f_n = wrench[2]
        z0, z1, z2 = r02, r12, r22  # tool axis (world)
        p0, p1, p2 = ref_pos[0], ref_pos[1], ref_pos[2]

        # A side face met in a contact-loss spell: back up to the path until a surface is met.
        # (Only in such a spell or while backing up: elsewhere a touch latches and clears nothing.)
        if f_n > self._contact_threshold and (follow_path or self._side_retract):
            side = wrench[0] * wrench[0] + wrench[1] * wrench[1] > self._side_ratio2 * f_n * f_n
            if follow_path and side:
                self._side_retract = True
                self._side_until = self._steps + self._side_steps
            elif not side:
                self._side_retract = False
        if self._side_retract and self._steps >= self._side_until:
            self._side_retract = False  # search again: the path may be back over the top

        # V_f and the force offset o: the nominal set-point is x_n = ref_pos + o.
        v_f, o0, o1, o2 = self._force_loop(
            target_force, target_rate, f_n, p0 - x0, p1 - x1, p2 - x2, z0, z1, z2, sigma, adaptive
        )
        self._sigma_prev = sigma

        # V_r (+ V_t) and the orientation reference R_d: in contact only.
        if f_n > self._contact_threshold and sigma > 0.0:
            # In ADAPTIVE the measured force is the disturbance's, not the surface's: hold the
            # friction fit and the normal estimate.
            if not adaptive:
                self._update_contact_normal(rot, wrench, v0, v1, v2)
            wr0, wr1, wr2 = self._rotation_velocity(rot, wrench[3], wrench[4], sigma, adaptive)
            quat = self._integrate_rotation_reference(wr0, wr1, wr2)
        else:
            wr0 = wr1 = wr2 = 0.0
            quat = self._quat_d

        # The set-point deviation delta of the mode transitions, and v_d.
        if adaptive:
            e0, e1, e2 = x0 - p0 - o0, x1 - p1 - o1, x2 - p2 - o2
            if follow_path:
                en = e0 * z0 + e1 * z1 + e2 * z2
                e0, e1, e2 = en * z0, en * z1, en * z2
            d0, d1, d2 = self._yield_setpoint(e0, e1, e2)
            vd0 = vd1 = vd2 = 0.0  # damped toward rest (see _impedance_wrench)
        else:
            if self._attached:
                d0, d1, d2 = self._dev
                rv0 = rv1 = rv2 = 0.0
            else:
                d0, d1, d2, rv0, rv1, rv2 = self._return_setpoint(f_n, z0, z1, z2)
            if not self._rot_attached:
                self._return_rotation_setpoint(quat)
            # v_d = V_VMP + V_f (along the tool axis) + the set-point's return velocity.
            vd0 = ref_vel[0] + v_f * z0 + rv0
            vd1 = ref_vel[1] + v_f * z1 + rv1
            vd2 = ref_vel[2] + v_f * z2 + rv2
        if not self._rot_attached:
            quat = self._q_sp

        # F_m with x_sp = x_n + delta, then the joint torques.
        self._impedance_wrench(
            p0 + o0 + d0 - x0,
            p1 + o1 + d1 - x1,
            p2 + o2 + d2 - x2,
            quat,
            rot,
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
        self._joint_torques(adaptive or sigma < 1.0)

    # ------------------------------------------------------------------ parts of a step

    def _filtered_wrench(
        self, rot: list[float], noise: list[float] | None
    ) -> tuple[float, float, float, float, float, float]:
        """The gravity-compensated, low-pass filtered wrench (fx, fy, f_n, mx, my, mz) [N, N*m]
        the tool exerts, tool frame, at the tool point; rot (9,) R row-major, noise (6,) or None.

        The sensor reads the flange's wrench on the tool: add back the tool's weight and move
        the torque to the tool point (the tool frame's axes are the sensor's)."""
        wz = self._weight_z
        # The tool's weight (0, 0, m g_z) (world) in the tool frame: R^T (0, 0, m g_z).
        g0, g1, g2 = rot[6] * wz, rot[7] * wz, rot[8] * wz
        f0, f1, f2, t0, t1, t2 = self._ft.tolist()
        if noise is not None:
            f0, f1, f2 = f0 + noise[0], f1 + noise[1], f2 + noise[2]
            t0, t1, t2 = t0 + noise[3], t1 + noise[4], t2 + noise[5]
        f0, f1, f2 = f0 + g0, f1 + g1, f2 + g2
        c, L = self._tool_com_z, self._ft_to_tool
        t0 += -c * g1 + L * f1
        t1 += c * g0 - L * f0
        a = self._a_ft
        fx, fy, f_n, mx, my, mz = self._wrench
        fx += a * (f0 - fx)
        fy += a * (f1 - fy)
        f_n += a * (f2 - f_n)
        mx += a * (t0 - mx)
        my += a * (t1 - my)
        mz += a * (t2 - mz)
        wrench = (fx, fy, f_n, mx, my, mz)
        self._wrench = wrench
        return wrench

    def _force_loop(
        self,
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
        target_rate [N/s]; (ex, ey, ez) [m] is ref_pos - x. Pressing deeper is held while the
        tool is far from its reference across the surface (it was pushed or pulled away: it
        would only slam in on return) or returning off contact."""
        cfg = self.config
        err = target_force - f_n
        en = ex * z0 + ey * z1 + ez * z2
        ex, ey, ez = ex - en * z0, ey - en * z1, ez - en * z2
        returning = not self._attached and f_n < cfg.contact_threshold
        if err > 0.0 and (returning or ex * ex + ey * ey + ez * ez > self._hold_err2):
            err = 0.0
        if adaptive:
            self._f_int *= self._int_decay
        elif sigma > 0.0:
            # Clamps as comparisons: exactly min(max(x, lo), hi), without two calls.
            lim = cfg.force_int_limit
            f_int = self._f_int + sigma * err * _DT
            if f_int < -lim:
                f_int = -lim
            if f_int > lim:
                f_int = lim
            self._f_int = f_int
        d_err = (err - self._f_err_prev) / _DT
        self._f_err_prev = err
        v_f = sigma * (
            cfg.force_kp * err
            + cfg.force_ki * self._f_int
            + cfg.force_kd * d_err
            + self._ff_gain * target_rate
        )
        lim = cfg.max_force_velocity
        if v_f < -lim:
            v_f = -lim
        if v_f > lim:
            v_f = lim
        o0, o1, o2 = self._offset
        if self._side_retract:  # no search: the offset returns to the path at most lim
            self._f_int = 0.0
            n_off = sqrt(o0 * o0 + o1 * o1 + o2 * o2)
            k = max(0.0, 1.0 - lim * _DT / n_off) if n_off > 0.0 else 0.0
            self._offset = (o0 * k, o1 * k, o2 * k)
            return 0.0, o0 * k, o1 * k, o2 * k
        # The stiffness feed-forward: pressing harder than the target, the spring's depth e_n
        # along the tool axis scales by sigma_prev / sigma, so that the growing gains do not
        # press harder still by themselves.
        s_prev = self._sigma_prev
        if sigma > s_prev > 0.0 and self._stiffness_ff and err < 0.0:
            d0, d1, d2 = self._dev
            e_sp = en + (o0 + d0) * z0 + (o1 + d1) * z1 + (o2 + d2) * z2
            if e_sp > 0.0:
                v_f -= e_sp * (sigma - s_prev) / (sigma * _DT)
        o0 += v_f * _DT * z0
        o1 += v_f * _DT * z1
        o2 += v_f * _DT * z2
        n_off = sqrt(o0 * o0 + o1 * o1 + o2 * o2)
        if n_off > self._max_offset:
            k = self._max_offset / n_off
            o0, o1, o2 = o0 * k, o1 * k, o2 * k
        self._offset = (o0, o1, o2)
        return v_f, o0, o1, o2

    def _update_contact_normal(
        self, rot: list[float], wrench: tuple[float, ...], v0: float, v1: float, v2: float
    ) -> None:
        """Refit the friction coefficient `mu` and low-pass the contact normal estimate n_hat
        (3,) (world) from the wrench (6,) [N] and the world tool velocity v [m/s], while sliding
        faster than min_slide_speed (static friction makes the force direction ambiguous)."""
        cfg = self.config
        # Sliding velocity in the plane of the current normal estimate.
        n0, n1, n2 = self._n_hat
        vn = v0 * n0 + v1 * n1 + v2 * n2
        vt0, vt1, vt2 = v0 - vn * n0, v1 - vn * n1, v2 - vn * n2
        speed = sqrt(vt0 * vt0 + vt1 * vt1 + vt2 * vt2)
        if not speed > cfg.min_slide_speed:
            return
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
        fx, fy, f_n = wrench[0], wrench[1], wrench[2]
        # Force of the surface on the tool (world) and its friction part along -v_t.
        e0 = -(r00 * fx + r01 * fy + r02 * f_n)
        e1 = -(r10 * fx + r11 * fy + r12 * f_n)
        e2 = -(r20 * fx + r21 * fy + r22 * f_n)
        u0, u1, u2 = vt0 / speed, vt1 / speed, vt2 / speed
        f_t = -(e0 * u0 + e1 * u1 + e2 * u2)
        # Recursive least squares of f_t = mu f_n with forgetting.
        lam = cfg.friction_forgetting
        p = self._p_rls
        gain = p * f_n / (lam + f_n * p * f_n)
        mu = self.mu + gain * (f_t - self.mu * f_n)
        if mu < 0.0:
            mu = 0.0
        if mu > 1.5:
            mu = 1.5
        self.mu = mu
        p = (p - gain * f_n * p) / lam
        self._p_rls = 10.0 if p > 10.0 else p
        # The normal: the surface's force with the fitted friction part removed.
        mf = mu * f_n
        e0, e1, e2 = e0 + mf * u0, e1 + mf * u1, e2 + mf * u2
        nrm = sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        an = self._a_n
        n0 += an * (e0 / nrm - n0)
        n1 += an * (e1 / nrm - n1)
        n2 += an * (e2 / nrm - n2)
        self._n_hat = (n0, n1, n2)

    def _rotation_velocity(
        self, rot: list[float], mx: float, my: float, sigma: float, adaptive: bool
    ) -> tuple[float, float, float]:
        """V_r (+ V_t) (3,) [rad/s], world, bounded in norm by max_rot_velocity. V_r: PI on the
        rotation taking the tool axis (column 2 of rot (9,), R row-major) onto the inward contact
        normal -n_hat, with a dead band of rot_deadband_deg (the estimate's noise, a few degrees
        at mu ~ 0.5, must not steer the tool); the integrator decays in ADAPTIVE."""
        z0, z1, z2 = rot[2], rot[5], rot[8]
        n0, n1, n2 = self._n_hat
        # e = z x (-n_hat).
        e0, e1, e2 = z2 * n1 - z1 * n2, z0 * n2 - z2 * n0, z1 * n0 - z0 * n1
        e_norm = sqrt(e0 * e0 + e1 * e1 + e2 * e2)
        if e_norm > self._deadband:
            k = 1.0 - self._deadband / e_norm
            e0, e1, e2 = e0 * k, e1 * k, e2 * k
        else:
            e0 = e1 = e2 = 0.0
        ri0, ri1, ri2 = self._r_int
        if adaptive:
            decay = self._int_decay
            ri0, ri1, ri2 = ri0 * decay, ri1 * decay, ri2 * decay
        else:
            ri0 += e0 * _DT
            ri1 += e1 * _DT
            ri2 += e2 * _DT
        self._r_int = (ri0, ri1, ri2)
        kp, ki = sigma * self._rot_kp, sigma * self._rot_ki
        wr0, wr1, wr2 = kp * e0 + ki * ri0, kp * e1 + ki * ri1, kp * e2 + ki * ri2
        if self._torque_loop:
            # V_t about the tool's x and y axes, in the world: columns 0 and 1 of R.
            a0, a1 = self._torque_velocity(mx, my, sigma, adaptive)
            wr0, wr1, wr2 = (
                wr0 + rot[0] * a0 + rot[1] * a1,
                wr1 + rot[3] * a0 + rot[4] * a1,
                wr2 + rot[6] * a0 + rot[7] * a1,
            )
        w_norm = sqrt(wr0 * wr0 + wr1 * wr1 + wr2 * wr2)
        if w_norm > self._max_rot_velocity:
            k = self._max_rot_velocity / w_norm
            wr0, wr1, wr2 = wr0 * k, wr1 * k, wr2 * k
        return wr0, wr1, wr2

    def _torque_velocity(
        self, mx: float, my: float, sigma: float, adaptive: bool
    ) -> tuple[float, float]:
        """V_t [rad/s] about the tool's x and y axes: PI turning the tool against the contact
        torque (mx, my) [N*m] (tool frame); the integrator decays in ADAPTIVE. Only called with
        torque_kp or torque_ki set (both zero by default)."""
        cfg = self.config
        ti0, ti1 = self._t_int
        if adaptive:
            decay = self._int_decay
            ti0, ti1 = ti0 * decay, ti1 * decay
        else:
            ti0 += mx * _DT
            ti1 += my * _DT
        self._t_int = (ti0, ti1)
        return (
            -sigma * (cfg.torque_kp * mx + cfg.torque_ki * ti0),
            -sigma * (cfg.torque_kp * my + cfg.torque_ki * ti1),
        )

    def _integrate_rotation_reference(self, wr0: float, wr1: float, wr2: float) -> list[float]:
        """R_d, the quaternion (w, x, y, z), integrated over one step with the world angular
        velocity V_r (+ V_t) (3,) [rad/s]: dq = w q / 2, normalised. The step is refused when the
        new tool axis would leave max_tilt_deg around the start axis (a safety bound: an
        obstacle's push must not steer the tool into the arm's joint limits)."""
        qw, qx, qy, qz = quat = self._quat_d
        h = 0.5 * _DT
        qw, qx, qy, qz = (
            qw - h * (wr0 * qx + wr1 * qy + wr2 * qz),
            qx + h * (wr0 * qw + wr1 * qz - wr2 * qy),
            qy + h * (wr1 * qw + wr2 * qx - wr0 * qz),
            qz + h * (wr2 * qw + wr0 * qy - wr1 * qx),
        )
        qn = 1.0 / sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw, qx, qy, qz = qw * qn, qx * qn, qy * qn, qz * qn
        za = self._z_start
        # The new tool axis (column 2 of R_d) against the start axis.
        cos_tilt = (
            2.0 * (qx * qz + qy * qw) * za[0]
            + 2.0 * (qy * qz - qx * qw) * za[1]
            + (1.0 - 2.0 * (qx * qx + qy * qy)) * za[2]
        )
        if cos_tilt >= self._cos_max_tilt:
            quat = [qw, qx, qy, qz]
            self._quat_d = quat
        return quat

    def _yield_setpoint(self, e0: float, e1: float, e2: float) -> tuple[float, float, float]:
        """ADAPTIVE: the set-point deviation delta (3,) [m] moved toward (e0, e1, e2) = x - x_n
        (the measured position's offset from the nominal set-point) with time constant
        yield_tau, and the orientation set-point q_sp toward the measured orientation; both
        detach."""
        d0, d1, d2 = self._dev
        b = self._a_yield
        d0 += b * (e0 - d0)
        d1 += b * (e1 - d1)
        d2 += b * (e2 - d2)
        dev = (d0, d1, d2)
        self._dev = dev
        self._attached = False
        mujoco.mju_mat2Quat(self._quat_meas, self._xmat)
        mw, mx, my, mz = self._quat_meas.tolist()
        self._q_sp = self._toward(mw, mx, my, mz, b, 0.0)
        self._rot_attached = False
        return dev

    def _return_setpoint(
        self, f_n: float, z0: float, z1: float, z2: float
    ) -> tuple[float, float, float, float, float, float]:
        """NORMAL / RECOVERY: the set-point deviation delta (3,) [m] shrunk toward 0 at most
        return_speed, or return_speed_contact in contact (f_n [N]) or within approach_distance
        of the nominal depth along the tool axis z (3,) (the tool must touch down gently), and
        the return velocity (3,) [m/s] that adds to v_d; it reattaches on reaching 0. Only
        called while detached."""
        d0, d1, d2 = self._dev
        cfg = self.config
        rv0 = rv1 = rv2 = 0.0
        above = -(d0 * z0 + d1 * z1 + d2 * z2)
        speed = (
            cfg.return_speed_contact
            if f_n > cfg.contact_threshold or above < cfg.approach_distance
            else cfg.return_speed
        )
        n_dev = sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if n_dev <= speed * _DT:
            d0 = d1 = d2 = 0.0
            self._attached = True
        else:
            k = 1.0 - speed * _DT / n_dev
            d0, d1, d2 = d0 * k, d1 * k, d2 * k
            k = -speed / n_dev
            rv0, rv1, rv2 = d0 * k, d1 * k, d2 * k
        self._dev = (d0, d1, d2)
        return d0, d1, d2, rv0, rv1, rv2

    def _return_rotation_setpoint(self, quat: list[float]) -> None:
        """NORMAL / RECOVERY, detached: turn q_sp toward R_d (quat (4,), w first) at most
        return_rot_speed; it reattaches on reaching it."""
        qw, qx, qy, qz = quat
        self._q_sp = self._toward(qw, qx, qy, qz, 0.0, self._ret_rot_step)
        self._rot_attached = self._q_sp == quat

    def _impedance_wrench(
        self,
        ep0: float,
        ep1: float,
        ep2: float,
        quat: list[float],
        rot: list[float],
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
    ) -> None:
        """F_m = K_c e + D_c (v_d - v) (6,) [N, N*m], world, into the wrench buffer.

        ep = x_sp - x (3,) [m] is the position error; the orientation error e_rot (3,) [rad] is
        the vee of the skew part of R_sp R^T, R_sp from the set-point quaternion quat (4,) (w, x,
        y, z), R from rot (9,) row-major. v_d (3,) [m/s] and w_d (3,) [rad/s] (V_r + V_t) are
        the desired velocities, v, w the measured ones. K_c = sigma (kc_trans, kc_rot), each
        error clipped so that the spring term stays within max_spring_force / max_spring_torque
        (counted in clipped_steps); D_c = max(sigma, damping_floor) (dc_trans, dc_rot). ADAPTIVE
        damps toward rest instead (v_d = 0: the held reference velocity would drive the soft
        arm) and brakes the tool above max_adaptive_speed: the safe-compliance departure from
        eq. 7.
        """
        qw, qx, qy, qz = quat
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = rot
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
        kt, kr = sigma * self._kc_trans, sigma * self._kc_rot
        s_d = sigma if sigma >= self._damping_floor else self._damping_floor
        dtr, drr = s_d * self._dc_trans, s_d * self._dc_rot
        e2 = (ep0 * ep0 + ep1 * ep1 + ep2 * ep2) * kt * kt
        if e2 > self._max_force2:
            k = self._max_spring_force / sqrt(e2)
            ep0, ep1, ep2 = ep0 * k, ep1 * k, ep2 * k
            self.clipped_steps += 1
        e2 = (eo0 * eo0 + eo1 * eo1 + eo2 * eo2) * kr * kr
        if e2 > self._max_torque2:
            k = self._max_spring_torque / sqrt(e2)
            eo0, eo1, eo2 = eo0 * k, eo1 * k, eo2 * k
            self.clipped_steps += 1
        if adaptive:
            cfg = self.config
            speed = sqrt(v0 * v0 + v1 * v1 + v2 * v2)
            self.adaptive_speed = speed
            brake = 0.0
            if speed > cfg.max_adaptive_speed:
                brake = cfg.speed_brake * (speed - cfg.max_adaptive_speed) / speed
                self.braked_steps += 1
            c = dtr + brake
            _PACK6(
                self._fm_mv,
                0,
                kt * ep0 - c * v0,
                kt * ep1 - c * v1,
                kt * ep2 - c * v2,
                kr * eo0 - drr * w0,
                kr * eo1 - drr * w1,
                kr * eo2 - drr * w2,
            )
        else:
            _PACK6(
                self._fm_mv,
                0,
                kt * ep0 + dtr * (vd0 - v0),
                kt * ep1 + dtr * (vd1 - v1),
                kt * ep2 + dtr * (vd2 - v2),
                kr * eo0 + drr * (wd0 - w0),
                kr * eo1 + drr * (wd1 - w1),
                kr * eo2 + drr * (wd2 - w2),
            )

    def _joint_torques(self, soft: bool) -> None:
        """data.ctrl (N_JOINTS,) [N*m] = J^T F_m + qfrc_bias + the null-space posture torque,
        plus the joint-limit guard (its wider zone when soft: out of NORMAL).

        The posture torque is projected out of the task space (projector every 5 ms):
        tau_posture = c - (N kp) q - (N kd) qd."""
        posture = self._posture
        if self._steps % 5 == 0:
            posture.update(self._J, self.q_posture)
        self._steps += 1
        ctrl = self._ctrl
        self._jac_t.dot(self._fm, self._tau)
        np.add(self._tau_arm, self._bias, ctrl)
        posture.add_torque(ctrl, self._qpos, self._qvel)
        # The joint-limit guard, unless every joint is strictly inside bounds a hair
        # (_GUARD_SLACK) inside its zone, so surely at least `zone` from both limits (the common
        # case, tested in C-level comparisons). Joints nearer (or NaN) go on to the exact test.
        zone, inner_low, inner_high = self._guard_zones[soft]
        q_list = self._qpos.tolist()
        if not (all(map(_lt, inner_low, q_list)) and all(map(_lt, q_list, inner_high))):
            self._limit_guard(zone)

    def _limit_guard(self, zone: float) -> None:
        """Add the joint-limit guard torque (module docstring) to data.ctrl (N_JOINTS,) where a
        joint is within `zone` [rad] (limit_zone out of NORMAL, else normal_limit_zone) of a
        limit."""
        cfg = self.config
        q = self._qpos
        low = q - JOINT_LOWER
        high = JOINT_UPPER - q
        if low.min() >= zone and high.min() >= zone:
            return
        qd = self._qvel
        push = cfg.limit_kp * (np.maximum(zone - low, 0.0) - np.maximum(zone - high, 0.0))
        hard = cfg.hard_limit_zone
        if low.min() < hard or high.min() < hard:
            push += cfg.hard_limit_kp * (np.maximum(hard - low, 0.0) - np.maximum(hard - high, 0.0))
        near_low, near_high = low < zone, high < zone
        damp = np.where((near_low & (qd < 0.0)) | (near_high & (qd > 0.0)), -cfg.limit_kd * qd, 0.0)
        self._ctrl[:] += push + damp
        self.guarded_steps += 1

    def _toward(
        self, gw: float, gx: float, gy: float, gz: float, fraction: float, max_angle: float
    ) -> list[float]:
        """The orientation set-point q_sp moved toward the goal quaternion g: by `fraction` of
        the way (fraction > 0), else by at most `max_angle` [rad], reaching g exactly when closer.
        """
        pw, px, py, pz = self._q_sp
        goal = [gw, gx, gy, gz]
        dot = pw * gw + px * gx + py * gy + pz * gz
        if dot < 0.0:  # the same rotation, the short way round
            gw, gx, gy, gz, dot = -gw, -gx, -gy, -gz, -dot
        if fraction <= 0.0:
            angle = 2.0 * math.acos(min(dot, 1.0))
            if angle <= max_angle:
                return goal  # exactly the goal, so that the caller sees it is reached
            fraction = max_angle / angle
        qw = pw + fraction * (gw - pw)
        qx = px + fraction * (gx - px)
        qy = py + fraction * (gy - py)
        qz = pz + fraction * (gz - pz)
        qn = 1.0 / sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        return [qw * qn, qx * qn, qy * qn, qz * qn]
