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
from dataclasses import asdict, dataclass, field
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

from export.runtime.gain_law import GainLaw
from sim_collect import control_step as cs
from sim_collect.scene import JOINT_LOWER, JOINT_UPPER, N_JOINTS, SPONGE_STIFFNESS, TIMESTEP

FloatArray = NDArray[np.float64]
_STEP = cs.step
_NO_NOISE = (0.0,) * 6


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


def control_parameters(
    cfg: ControllerConfig, weight_z: float, tool_com_z: float, ft_to_tool: float
) -> FloatArray:
    """The parameter array p (`sim_collect.control_step`'s P_*) of cfg and of the tool's load:
    weight_z = g_z times its mass [N], tool_com_z its centre of mass along the tool axis from
    the sensor [m], ft_to_tool the sensor to the tool point along the tool axis [m]."""
    k_series = 1.0 / (1.0 / cfg.kc_trans + 1.0 / SPONGE_STIFFNESS)
    p = np.full(cs.P_SIZE, np.nan)  # NaN until set: a forgotten entry shows (tests)
    p[cs.P_KC_TRANS], p[cs.P_KC_ROT] = cfg.kc_trans, cfg.kc_rot
    p[cs.P_DC_TRANS], p[cs.P_DC_ROT] = cfg.dc_trans, cfg.dc_rot
    p[cs.P_FORCE_KP], p[cs.P_FORCE_KI], p[cs.P_FORCE_KD] = (
        cfg.force_kp,
        cfg.force_ki,
        cfg.force_kd,
    )
    p[cs.P_FF_GAIN] = 1.0 / k_series if cfg.force_feedforward else 0.0
    p[cs.P_MAX_FORCE_VELOCITY] = cfg.max_force_velocity
    p[cs.P_MAX_OFFSET] = cfg.max_force_offset
    p[cs.P_ROT_KP], p[cs.P_ROT_KI] = cfg.rot_kp, cfg.rot_ki
    p[cs.P_MAX_ROT_VELOCITY] = cfg.max_rot_velocity
    p[cs.P_DEADBAND] = math.sin(math.radians(cfg.rot_deadband_deg))
    p[cs.P_COS_MAX_TILT] = math.cos(math.radians(cfg.max_tilt_deg))
    p[cs.P_TORQUE_KP], p[cs.P_TORQUE_KI] = cfg.torque_kp, cfg.torque_ki
    p[cs.P_TORQUE_LOOP] = float(bool(cfg.torque_kp or cfg.torque_ki))
    p[cs.P_CONTACT_THRESHOLD] = cfg.contact_threshold
    p[cs.P_MIN_SLIDE_SPEED] = cfg.min_slide_speed
    p[cs.P_A_N] = TIMESTEP / (cfg.normal_filter_tau + TIMESTEP)
    p[cs.P_FORCE_INT_LIMIT] = cfg.force_int_limit
    p[cs.P_HOLD_ERR2] = cfg.force_hold_distance**2
    p[cs.P_A_FT] = TIMESTEP / (cfg.ft_filter_tau + TIMESTEP)
    p[cs.P_FORGETTING] = cfg.friction_forgetting
    p[cs.P_A_YIELD] = TIMESTEP / (cfg.yield_tau + TIMESTEP)
    p[cs.P_INT_DECAY] = math.exp(-TIMESTEP / cfg.integrator_decay_tau)
    p[cs.P_RETURN_SPEED] = cfg.return_speed
    p[cs.P_RETURN_SPEED_CONTACT] = cfg.return_speed_contact
    p[cs.P_APPROACH_DISTANCE] = cfg.approach_distance
    p[cs.P_RET_ROT_STEP] = cfg.return_rot_speed * TIMESTEP
    p[cs.P_MAX_SPRING_FORCE] = cfg.max_spring_force
    p[cs.P_MAX_SPRING_TORQUE] = cfg.max_spring_torque
    p[cs.P_MAX_FORCE2] = cfg.max_spring_force * cfg.max_spring_force
    p[cs.P_MAX_TORQUE2] = cfg.max_spring_torque * cfg.max_spring_torque
    p[cs.P_DAMPING_FLOOR] = cfg.damping_floor
    p[cs.P_LIMIT_KP], p[cs.P_LIMIT_KD] = cfg.limit_kp, cfg.limit_kd
    p[cs.P_HARD_LIMIT_ZONE], p[cs.P_HARD_LIMIT_KP] = cfg.hard_limit_zone, cfg.hard_limit_kp
    p[cs.P_MAX_ADAPTIVE_SPEED] = cfg.max_adaptive_speed
    p[cs.P_SPEED_BRAKE] = cfg.speed_brake
    p[cs.P_SIDE_RATIO2] = cfg.side_touch_ratio**2
    p[cs.P_SIDE_STEPS] = round(cfg.side_retract_s / TIMESTEP)
    p[cs.P_STIFFNESS_FF] = float(cfg.stiffness_feedforward)
    p[cs.P_WEIGHT_Z] = weight_z
    p[cs.P_TOOL_COM_Z] = tool_com_z
    p[cs.P_FT_TO_TOOL] = ft_to_tool
    p[cs.P_ZONE_NORMAL], p[cs.P_ZONE_SOFT] = cfg.normal_limit_zone, cfg.limit_zone
    p[cs.P_DAMPING_LAMBDA] = cfg.damping_lambda
    p[cs.P_NULL_KP], p[cs.P_NULL_KD] = cfg.null_kp, cfg.null_kd
    p[cs.P_DT] = TIMESTEP
    return p


class ReferenceController:
    """Computes and applies the joint torques of one control step on (model, data).

    `step()` must be called between `mujoco.mj_step1` and `mujoco.mj_step2`, so that the
    kinematics match the state the torques act on. After a step, `force_tool` (3,),
    `torque_tool` (3,) [N, N*m] hold the filtered wrench, `velocity_tool` (6,) the tool twist
    [m/s, rad/s] in the tool frame, `row` (24,) the step's log row (wrench, twist, tool
    position and rotation matrix; `sample` as a list) and `mu` the fitted friction coefficient.

    The law runs compiled (`sim_collect.control_step`); this class holds its arrays, views of
    MjData and the Jacobian, and names the state it keeps.
    """

    def __init__(
        self, model: mujoco.MjModel, data: mujoco.MjData, config: ControllerConfig | None = None
    ) -> None:
        self.config = config if config is not None else ControllerConfig()
        self.m, self.d = model, data
        cfg = self.config
        self.site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tool")
        ft_site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "ft")
        ft_body = int(model.site_bodyid[ft_site])
        self._xmat = data.site_xmat[self.site_id]
        self._jac = np.zeros((6, model.nv))
        self._jacp = self._jac[:3]
        self._jacr = self._jac[3:]
        self._quat_meas = np.zeros(4)
        # Tool load below the sensor: its mass and centre of mass along the tool axis.
        mujoco.mj_forward(model, data)
        tool_mass = float(model.body_subtreemass[ft_body])
        com = data.subtree_com[ft_body] - data.site_xpos[ft_site]
        self._p = control_parameters(
            cfg,
            weight_z=float(model.opt.gravity[2]) * tool_mass,
            tool_com_z=float(data.site_xmat[ft_site].reshape(3, 3)[:, 2] @ com),
            ft_to_tool=float(model.site_pos[self.site_id][2] - model.site_pos[ft_site][2]),
        )
        self._limits = np.stack([JOINT_LOWER, JOINT_UPPER]).astype(np.float64)  # (2, n) [rad]
        self._posture = np.zeros((2 * N_JOINTS + 1, N_JOINTS))
        self._q_posture: FloatArray = data.qpos[:N_JOINTS].copy()
        self._s = np.zeros(cs.S_SIZE)
        self._s[cs.S_MU] = cfg.friction_init
        self._s[cs.S_P_RLS] = 10.0
        self._s[cs.S_SIGMA_PREV] = 1.0
        # row = force_tool (3), torque_tool (3), velocity_tool (6), tool position (3), rotation
        # (9): the step's log row, written in place; state is its first 12.
        self.row = np.zeros(24)
        self.state = self.row[:12]
        self.force_tool = self.row[0:3]
        self.torque_tool = self.row[3:6]
        self.velocity_tool = self.row[6:12]
        self._call = (
            self._s,
            self._p,
            self._limits,
            self._posture,
            self._q_posture,
            self.row,
            self._jac,
            data.qvel,
            data.qpos[:N_JOINTS],
            data.qvel[:N_JOINTS],
            data.qfrc_bias[:N_JOINTS],
            data.ctrl[:N_JOINTS],
            data.sensordata[0:6],
            data.site_xpos[self.site_id],
            self._xmat,
            self._quat_meas,
        )
        self.reset_reference()

    # ------------------------------------------------------------------ state

    def reset_reference(self) -> None:
        """Take the current tool pose as the orientation reference; clear integrators."""
        mujoco.mj_kinematics(self.m, self.d)
        s = self._s
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, self._xmat)
        s[cs.S_QUAT_D : cs.S_QUAT_D + 4] = quat
        s[cs.S_Q_SP : cs.S_Q_SP + 4] = quat
        z = self._xmat.reshape(3, 3)[:, 2]
        s[cs.S_N_HAT : cs.S_N_HAT + 3] = -z
        s[cs.S_Z_START : cs.S_Z_START + 3] = z
        s[cs.S_OFFSET : cs.S_OFFSET + 3] = 0.0
        s[cs.S_F_INT] = 0.0
        s[cs.S_R_INT : cs.S_R_INT + 3] = 0.0
        s[cs.S_T_INT : cs.S_T_INT + 2] = 0.0
        s[cs.S_WRENCH : cs.S_WRENCH + 6] = 0.0
        self.state[:] = 0.0
        s[cs.S_DEV : cs.S_DEV + 3] = 0.0
        s[cs.S_ATTACHED] = 1.0
        s[cs.S_ROT_ATTACHED] = 1.0

    @property
    def q_posture(self) -> FloatArray:
        """(N_JOINTS,) [rad] the null-space posture target (a copy)."""
        return self._q_posture.copy()

    @q_posture.setter
    def q_posture(self, q: FloatArray) -> None:
        self._q_posture[:] = q

    @property
    def sample(self) -> list[float]:
        """The last step's log row (24 floats, a fresh list): wrench (6), twist (6) in the tool
        frame, position (3), rotation (9) row-major."""
        return self.row.tolist()

    @property
    def mu(self) -> float:
        """Fitted friction coefficient (recursive least squares, forgetting)."""
        return float(self._s[cs.S_MU])

    @property
    def clipped_steps(self) -> int:
        """Steps where a spring bound was active."""
        return int(self._s[cs.S_CLIPPED])

    @property
    def braked_steps(self) -> int:
        """ADAPTIVE steps where the speed brake was active."""
        return int(self._s[cs.S_BRAKED])

    @property
    def guarded_steps(self) -> int:
        """Steps where the joint-limit guard acted."""
        return int(self._s[cs.S_GUARDED])

    @property
    def adaptive_speed(self) -> float:
        """Tool speed [m/s] of the last ADAPTIVE step (the mode machine's rest test reads it)."""
        return float(self._s[cs.S_ADAPTIVE_SPEED])

    @property
    def rotation_reference(self) -> FloatArray:
        """(3, 3) desired tool orientation in the world frame."""
        out = np.zeros(9)
        mujoco.mju_quat2Mat(out, self._s[cs.S_QUAT_D : cs.S_QUAT_D + 4].copy())
        return out.reshape(3, 3)

    @property
    def force_offset(self) -> FloatArray:
        """(3,) [m] world offset of the reference along the tool axis built by the force loop."""
        return self._s[cs.S_OFFSET : cs.S_OFFSET + 3].copy()

    @property
    def setpoint_deviation(self) -> FloatArray:
        """(3,) [m] world offset of the impedance set-point from the nominal one (0 when
        attached)."""
        return self._s[cs.S_DEV : cs.S_DEV + 3].copy()

    @property
    def attached(self) -> bool:
        """Whether the set-point is back on the nominal path and orientation."""
        return bool(self._s[cs.S_ATTACHED]) and bool(self._s[cs.S_ROT_ATTACHED])

    @property
    def normal_estimate(self) -> FloatArray:
        """(3,) world contact normal estimated from force and friction (filtered)."""
        return self._s[cs.S_N_HAT : cs.S_N_HAT + 3].copy()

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
        path across the surface. The law is `sim_collect.control_step.step`.
        """
        mujoco.mj_jacSite(self.m, self.d, self._jacp, self._jacr, self.site_id)
        if adaptive:  # the set-point yields toward the measured orientation
            mujoco.mju_mat2Quat(self._quat_meas, self._xmat)
        n0, n1, n2, n3, n4, n5 = _NO_NOISE if noise is None else noise
        _STEP(
            *self._call,
            target_force,
            target_rate,
            ref_pos[0],
            ref_pos[1],
            ref_pos[2],
            ref_vel[0],
            ref_vel[1],
            ref_vel[2],
            sigma,
            n0,
            n1,
            n2,
            n3,
            n4,
            n5,
            adaptive,
            follow_path,
        )
