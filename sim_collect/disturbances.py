"""The scenario's actions on the cell, step by step, and the ground truth they leave.

`DisturbanceDriver` runs the spec's plan (`ScenarioSpec.disturbances`: none, one, or a
`sequence` of several, each its own `_Action` acting from its start step). `before_step(i, k)`
acts before physics step i (pattern step k): it drives the table's slide (moving table, dropping
table), changes the friction, puts the tray down (and parks it again after `stay_s`), moves the
person's forearm in (and lifts it off and draws it away after `stay_s`), applies the person's
pull. Objects are placed relative to the tool and the coming path at the action's own start,
with the table's current slide offset (moving or dropped table). `after_step(i, target)` records
what happened: robot-obstacle contacts above CONTACT_ONSET_N, loss and return of the contact
force. `events()` turns that record into `pipeline.episode.Event`s, in time order:
- collision, blocking: first to last robot contact with the tray / forearm (contacts count from
  the action's start until the next action of the plan starts); released_ns: the later of the
  step the person takes the tray / forearm away and the step after the last contact (None when
  it stays to the end, or still touches at the last step). The force-controlled tool that
  rode up onto the forearm is lifted with it as the person takes it away (up to HAND_LIFT and
  the capsule's size, 0.5-2.7 s on the closed-loop seeds): that push is the disturbance still
  acting;
- dragging: while the pull is on; released_ns: the end of the ramp-down;
- contact_loss: from the drop until the force is back; released_ns: when it is back;
- table_edge (event kind contact_loss): from the first step with the tool point past the
  table's edge and the normal force below half the target (the sponge has left the top) until
  the first step, once the tool point is back over the top, with the force above half the target
  (and at least 100 ms after the loss, as for the drop); released_ns: the step the tool point
  comes back over the top. Losses past the edge before that count as the same event (the
  pattern may carry the tool out and in again during one excursion);
- friction_change: from the change to the end of the episode (never released).
"""

from __future__ import annotations

import math
import struct

import mujoco
import numpy as np
from numpy.typing import NDArray

from pipeline.episode import Event
from sim_collect.reference import ReferenceTracks
from sim_collect.scenarios import TABLE_EDGE, Disturbance, ScenarioSpec
from sim_collect.scene import (
    HAND_HOME,
    HAND_SPEED,
    HAND_TRAVEL,
    N_JOINTS,
    PARKED_TRAY,
    TIMESTEP,
    TRAY_HALF,
)
from sim_collect.surfaces import CENTER_X, EDGE_KEY, step_half_width
from sim_collect.table_edge import past_edge

FloatArray = NDArray[np.float64]
RATE_HZ = 1000.0
# The person pulls the arm at the wrist's tool holder, below the F/T sensor (so it is measured).
DRAG_BODY = "ft_body"
DRAG_DISTANCE = 0.2  # m: how far the person wants to pull the tool
DRAG_KP = 600.0  # N/m
DRAG_KD = 60.0  # N*s/m
TRAY_GAP = 0.08  # m from the tool point to the tray edge when put down (the sponge reaches 4.5 cm)
TRAY_MIN_GAP = 0.06  # m: the closest the tray edge is put to the tool point
# m: the same for a tray that is taken away again, on the path the robot reaches before then
# (the sponge's half length is 4.5 cm)
TRAY_NEAR_GAP = 0.05
HOVER = 0.002  # m: the tray is let go this far above the surface
HAND_RADIUS = 0.045  # m: the forearm capsule's radius (scene.py)
PLACE_CLEARANCE = 0.2  # m: the forearm is put down at least this far from the tool
CONTACT_ONSET_N = 1.0  # N: robot-obstacle contact counts for the event above this normal force
HAND_LIFT = 0.15  # m: the forearm is lifted this high when the person takes it away
TABLE_DROP_S = 0.06  # s: the table drops within this time
_PACK3 = struct.Struct("3d").pack_into  # 3 Python floats into a float64 array in one call
_HAND_HOME: list[float] = list(HAND_HOME)
__all__ = ["HAND_SPEED", "HAND_TRAVEL", "DisturbanceDriver"]


class _Action:
    """One disturbance of the plan: its steps, its state and its ground-truth record.

    stop: the step from which the next action of the plan acts (contacts with this action's
    obstacle count before it only).
    """

    def __init__(self, dist: Disturbance, n: int, stop: int) -> None:
        self.dist, self.kind, self.n, self.stop = dist, dist.kind, n, stop
        self.start = round(dist.start_s * RATE_HZ) if dist.kind else n + 1
        self.drag_end = self.start + round((2.0 * dist.ramp_s + dist.duration_s) * RATE_HZ)
        # Step at which the person takes the tray / forearm away again (never when None).
        self.remove_at = (
            self.start + round(dist.stay_s * RATE_HZ) if dist.stay_s is not None else n + 1
        )
        self.obstacle = -1
        self.hand_from = self.hand_to = np.zeros(3)
        # The same as floats for the per-step servo target: hand_from, hand_to - hand_from.
        self.hand_base = self.hand_way = [0.0, 0.0, 0.0]
        self.drag_goal = self.tool_prev = [0.0, 0.0, 0.0]
        self.touching: list[int] = []
        self.lost_at = self.regained_at = self.back_at = -1
        self.past = False  # table_edge: the tool point was past the edge at the last step

    def events(self) -> list[Event]:
        """This action's ground-truth events (none if it left no trace)."""
        ms, n, kind = 1_000_000, self.n, self.kind
        if kind in ("collision", "blocking") and self.touching:
            last = self.touching[-1]
            gone = self.remove_at < n and last < n - 1
            released = max(self.remove_at, last + 1) * ms if gone else None
            return [Event(kind, self.touching[0] * ms, (last + 1) * ms, released)]
        if kind == "dragging" and self.start < n:
            released = self.drag_end * ms if self.drag_end < n else None
            return [Event("dragging", self.start * ms, min(self.drag_end, n) * ms, released)]
        if kind == "contact_loss" and self.lost_at >= 0:
            back = self.regained_at >= 0
            end = self.regained_at if back else n
            return [Event("contact_loss", self.lost_at * ms, end * ms, end * ms if back else None)]
        if kind == TABLE_EDGE and self.lost_at >= 0:
            end = self.regained_at if self.regained_at >= 0 else n
            released = self.back_at * ms if self.back_at >= 0 else None
            return [Event("contact_loss", self.lost_at * ms, end * ms, released)]
        if kind == "friction_change" and self.start < n:
            return [Event("friction_change", self.start * ms, n * ms)]
        return []


class DisturbanceDriver:
    """Applies `spec`'s disturbances to (model, data) and records their ground truth."""

    def __init__(
        self,
        spec: ScenarioSpec,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        tracks: ReferenceTracks,
        tool_site: int,
    ) -> None:
        self.spec, self.m, self.d, self.tracks = spec, model, data, tracks
        self.n = len(tracks.force) - 1
        self.tool = data.site_xpos[tool_site]
        n = self.n
        plan = spec.disturbances
        starts = [round(d.start_s * RATE_HZ) for d in plan]
        self.actions = [
            _Action(dist, n, starts[j + 1] if j + 1 < len(plan) else n + 1)
            for j, dist in enumerate(plan)
        ]
        kinds = {a.kind for a in self.actions}
        self.start = min((a.start for a in self.actions), default=n + 1)
        m = model
        surface = spec.surface
        self.table_ctrl = self.table_q = -1
        if surface.drive_axis is not None:
            self.table_ctrl = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "table_drive")
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "table_slide")
            self.table_q = int(m.jnt_qposadr[jid])
        self.drive_w = 2.0 * math.pi / surface.drive_period
        self.drop: _Action | None = None  # the contact_loss action once it has begun
        self.hand_ctrl = -1
        if "blocking" in kinds:
            self.hand_ctrl = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "hand_x")
            data.ctrl[self.hand_ctrl : self.hand_ctrl + 3] = 0.0
        for a in self.actions:
            if a.kind in ("collision", "blocking"):
                name = "tray" if a.kind == "collision" else "hand"
                a.obstacle = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name))
        self.surface_geoms = [
            i
            for i in range(m.ngeom)
            if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or "").startswith("surface")
        ]
        bodies = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"link{i}") for i in range(8)}
        bodies |= {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in ("ft_body", "sponge")}
        self.robot_geoms = {i for i in range(m.ngeom) if int(m.geom_bodyid[i]) in bodies}
        self.wrist = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, DRAG_BODY)
        # Views into data written every step (a fresh view per access costs as much as the write).
        self._ctrl = data.ctrl
        self._pull_force = data.xfrc_applied[self.wrist, :3]
        servo = data.ctrl[self.hand_ctrl : self.hand_ctrl + 3] if self.hand_ctrl >= 0 else None
        self._hand_servo = servo.data if servo is not None else None
        self._force6 = np.zeros(6)
        # idle: no action but at `start` (the common case); records: after_step has work to do.
        self.idle = (
            self.table_ctrl < 0 and len(self.actions) <= 1 and kinds <= {"", "friction_change"}
        )
        self.records = any(
            a.obstacle >= 0 or a.kind in ("contact_loss", TABLE_EDGE) for a in self.actions
        )
        self.edge_y = float(surface.extra.get(EDGE_KEY, math.nan))
        assert N_JOINTS == 7

    # ------------------------------------------------------------------ per step

    def before_step(self, i: int, k: int) -> None:
        """Act on the cell before physics step i (pattern step k); a no-op when `idle` except at
        `start`."""
        for a in self.actions:
            if i == a.start:
                self._begin(a, k)
        if self.idle:
            return
        if self.table_ctrl >= 0:
            if self.spec.surface.drive_axis == "y":
                amp = self.spec.surface.drive_amplitude
                self._ctrl[self.table_ctrl] = amp * math.sin(self.drive_w * i * TIMESTEP)
            elif self.drop is not None:
                s = min((i - self.drop.start) * TIMESTEP / TABLE_DROP_S, 1.0)
                self._ctrl[self.table_ctrl] = -self.drop.dist.magnitude * s
        for a in self.actions:
            if i < a.start:
                continue
            if a.kind == "collision" and i == a.remove_at:
                self._park_tray()
            elif a.kind == "blocking" and i < a.stop:
                self._move_hand(a, i)
            elif a.kind == "dragging" and i <= a.drag_end:
                self._pull_force[:] = self._pull(a, i) if i < a.drag_end else 0.0

    def after_step(self, i: int, target_force: float, normal_force: float) -> None:
        """Record the ground truth of step i (normal force [N] along the tool axis); only needed
        from `start` on and when `records`."""
        for a in self.actions:
            if not a.start <= i < a.stop:
                continue
            if a.obstacle >= 0:
                if self._robot_touches(a.obstacle):
                    a.touching.append(i)
            elif a.kind == "contact_loss" and a.regained_at < 0:
                if a.lost_at < 0:
                    a.lost_at = i
                elif i - a.lost_at > 100 and normal_force > 0.5 * target_force:
                    a.regained_at = i
            elif a.kind == TABLE_EDGE:
                self._edge_step(a, i, 0.5 * target_force, normal_force)

    def _edge_step(self, a: _Action, i: int, half_target: float, normal_force: float) -> None:
        """table_edge's ground truth at step i (module docstring)."""
        past = past_edge(float(self.tool[1]), self.edge_y, a.dist.direction[1])
        if past and normal_force < half_target and (a.lost_at < 0 or a.regained_at >= 0):
            if a.lost_at < 0:
                a.lost_at = i
            a.regained_at = a.back_at = -1  # lost again: the same event goes on
        if a.lost_at >= 0 and a.regained_at < 0:
            if a.past and not past:
                a.back_at = i
            if a.back_at >= 0 and not past and i - a.lost_at > 100 and normal_force > half_target:
                a.regained_at = i
        a.past = past

    def events(self) -> list[Event]:
        """The ground-truth events of the episode so far, in time order."""
        out = [e for a in self.actions for e in a.events()]
        return sorted(out, key=lambda e: e.start_ns)

    # ------------------------------------------------------------------ actions

    def _begin(self, a: _Action, k: int) -> None:
        m, d, dist = self.m, self.d, a.dist
        if a.kind == "friction_change":
            for g in self.surface_geoms:
                m.geom_friction[g, 0] = dist.magnitude
        elif a.kind == "collision":
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "tray_free")
            qadr, dadr = int(m.jnt_qposadr[jid]), int(m.jnt_dofadr[jid])
            d.qpos[qadr : qadr + 7] = self._tray_pose(k, dist.lead_s, dist.stay_s)
            d.qvel[dadr : dadr + 6] = 0.0
        elif a.kind == "blocking":
            a.hand_to = self._hand_rest(self._place_point(k, dist.lead_s))
            a.hand_from = self._hand_start(a.hand_to)
            a.hand_base, a.hand_way = a.hand_from.tolist(), (a.hand_to - a.hand_from).tolist()
        elif a.kind == "dragging":
            goal = np.array(self.tool) + DRAG_DISTANCE * np.asarray(dist.direction)
            a.drag_goal, a.tool_prev = goal.tolist(), self.tool.tolist()
        elif a.kind == "contact_loss":
            self.drop = a

    def _move_hand(self, a: _Action, i: int) -> None:
        """The forearm's servo target at step i: slide in from hand_from, and from remove_at
        lift it off and draw it back past hand_from, as far again (the person steps away, so
        the forearm does not hover where a yielding arm may have been pushed to)."""
        s = min((i - a.start) * TIMESTEP * HAND_SPEED / HAND_TRAVEL, 1.0)
        lift = 0.0
        if i >= a.remove_at:  # the person lifts the forearm and draws it back
            back = (i - a.remove_at) * TIMESTEP * HAND_SPEED
            s = min(s, max(1.0 - back / HAND_TRAVEL, -1.0))
            lift = min(back, HAND_LIFT)
        # target = hand_from + s (hand_to - hand_from), lifted; in floats, the same operations.
        (b0, b1, b2), (w0, w1, w2), (h0, h1, h2) = a.hand_base, a.hand_way, _HAND_HOME
        servo = self._hand_servo
        assert servo is not None
        _PACK3(servo, 0, b0 + s * w0 - h0, b1 + s * w1 - h1, b2 + s * w2 + lift - h2)

    def _park_tray(self) -> None:
        """The person takes the tray away: back to its parking pose, at rest."""
        m, d = self.m, self.d
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "tray_free")
        qadr, dadr = int(m.jnt_qposadr[jid]), int(m.jnt_dofadr[jid])
        d.qpos[qadr : qadr + 7] = (*PARKED_TRAY, 1.0, 0.0, 0.0, 0.0)
        d.qvel[dadr : dadr + 6] = 0.0

    def _pull(self, a: _Action, i: int) -> FloatArray:
        """The person's pull [N] (world) at step i: a ramped, force-limited spring-damper toward
        a point DRAG_DISTANCE away, so a soft arm follows the hand instead of flying off."""
        dist = a.dist
        tau = (i - a.start) * TIMESTEP
        ramp = min(tau / dist.ramp_s, 1.0, max((a.drag_end - i) * TIMESTEP / dist.ramp_s, 0.0))
        # pull = KP (goal - tool) - KD (tool - tool_prev) / dt, per component in floats.
        t0, t1, t2 = tool = self.tool.tolist()
        (g0, g1, g2), (p0, p1, p2) = a.drag_goal, a.tool_prev
        pull = np.array(
            [
                DRAG_KP * (g0 - t0) - DRAG_KD * (t0 - p0) / TIMESTEP,
                DRAG_KP * (g1 - t1) - DRAG_KD * (t1 - p1) / TIMESTEP,
                DRAG_KP * (g2 - t2) - DRAG_KD * (t2 - p2) / TIMESTEP,
            ]
        )
        a.tool_prev = tool
        size = math.sqrt(float(pull.dot(pull)))  # np.linalg.norm's own computation, less its checks
        limit = dist.magnitude * ramp
        if size > limit:
            pull *= limit / size
        return pull

    def _robot_touches(self, geom: int) -> bool:
        """Whether a robot geom presses on obstacle `geom` with more than CONTACT_ONSET_N."""
        m, d, robot = self.m, self.d, self.robot_geoms
        # The geom pairs in one array read (a contact struct view per contact costs ~5 us).
        for k, (g1, g2) in enumerate(d.contact.geom.tolist()):
            if (g1 == geom and g2 in robot) or (g2 == geom and g1 in robot):
                mujoco.mj_contactForce(m, d, k, self._force6)
                if self._force6[0] > CONTACT_ONSET_N:
                    return True
        return False

    def _table_offset(self) -> FloatArray:
        """Where the table's slide has moved it now (world, m): along y (moving) or z (dropped)."""
        off = np.zeros(3)
        if self.table_q >= 0:
            off[1 if self.spec.surface.drive_axis == "y" else 2] = float(self.d.qpos[self.table_q])
        return off

    # ------------------------------------------------------------------ placement

    def _place_point(self, k_now: int, lead_s: float) -> FloatArray:
        """A point on the path (world, where the table is now) at least `lead_s` ahead of step
        k_now and PLACE_CLEARANCE from the tool (the farthest point of the coming path if none is
        that far)."""
        lead = round(lead_s * RATE_HZ)
        tool = np.array(self.tool[:2])
        ahead = self.tracks.pos[min(k_now + lead, self.n) :] + self._table_offset()
        dist = np.linalg.norm(ahead[:, :2] - tool, axis=1)
        far = np.flatnonzero(dist >= PLACE_CLEARANCE)
        k = int(far[0]) if far.size else int(np.argmax(dist))
        return np.array(ahead[k])

    def _tray_pose(self, k_now: int, lead_s: float, reach_s: float | None) -> FloatArray:
        """Free-joint pose (7,) of the tray put down on the path ahead: its near edge on the
        path about `lead_s` ahead of step k_now and TRAY_GAP clear of the tool, on the table
        where its slide has moved it now. With `reach_s` (the tray is taken away that long after
        it is put down), a pose the path reaches by then is taken first (gap >= TRAY_GAP, else
        the best >= TRAY_NEAR_GAP; lengthwise, then also turned across the path), so the robot
        meets the tray before it is gone."""
        lead = round(lead_s * RATE_HZ)
        k0 = min(k_now + lead, self.n)
        if reach_s is not None:
            k1 = min(k_now + round(reach_s * RATE_HZ), self.n)
            for across in (False, True):
                pose, gap = self._tray_search(k0, k1, across)
                if gap >= TRAY_NEAR_GAP:
                    return pose
        pose, gap = self._tray_search(k0, self.n, False)
        if gap >= TRAY_MIN_GAP:
            return pose
        # No such pose: beyond the path's farthest point, as seen from the tool.
        hx, hy, _ = TRAY_HALF
        tool = np.array(self.tool[:2])
        p = self._place_point(k_now, lead_s)
        away = p[:2] - tool
        away /= max(float(np.linalg.norm(away)), 1e-9)
        c = p[:2] + (math.hypot(hx, hy) + TRAY_GAP) * away
        return self._tray_on_surface(c, 0.0)

    def _tray_search(self, k0: int, k1: int, across: bool) -> tuple[FloatArray, float]:
        """(pose, gap [m]) of the first tray pose on the path between pattern steps k0 and k1
        whose edge is TRAY_GAP from the tool, else the one with the largest gap. The tray lies
        lengthwise along the path's heading, or also turned across it when `across`."""
        off = self._table_offset()
        tool = np.array(self.tool[:2])
        turns = (0.0, 0.5 * math.pi) if across else (0.0,)
        best, best_gap = np.zeros(7), -1.0
        for k in range(k0, k1, 20):
            p, v = self.tracks.pos[k] + off, self.tracks.vel[k, :2]
            speed = float(np.linalg.norm(v))
            if speed < 0.02:
                continue
            u = v / speed
            for turn in turns:
                # Half sizes along and across the heading.
                hx, hy = TRAY_HALF[:2] if turn == 0.0 else TRAY_HALF[1::-1]
                c = p[:2] + (hx + 0.01) * u
                rel = tool - c
                gx = abs(float(rel @ u)) - hx
                gy = abs(float(rel[0] * -u[1] + rel[1] * u[0])) - hy
                gap = math.hypot(max(gx, 0.0), max(gy, 0.0))
                if gap > best_gap:
                    best_gap = gap
                    best = self._tray_on_surface(c, math.atan2(float(u[1]), float(u[0])) + turn)
                    if gap >= TRAY_GAP:
                        return best, best_gap
        return best, best_gap

    def _tray_on_surface(self, c: FloatArray, yaw: float) -> FloatArray:
        """Free-joint pose (7,) of the tray centred over world (x, y) = c with heading `yaw`,
        resting on the surface where the table is now: tilted to the local normal (slope,
        concave, convex), lifted by the sagitta of a concave surface, on the plateau when its
        footprint reaches the step's threshold."""
        hx, hy, hz = TRAY_HALF
        surf = self.spec.surface
        off = self._table_offset()
        x, y = float(c[0]) - off[0], float(c[1]) - off[1]  # in the table's own place
        g = surf.slope_x(x, y)
        cos_t = 1.0 / math.sqrt(1.0 + g * g)
        lift = HOVER
        if surf.kind == "concave":
            lift += (hx * hx + hy * hy) / (2.0 * surf.radius)
        if surf.kind == "step":
            reach = abs(math.cos(yaw)) * hx + abs(math.sin(yaw)) * hy
            if abs(x - CENTER_X) - reach < step_half_width(surf.step_height):
                lift += surf.step_height
        n = np.array([-g * cos_t, 0.0, cos_t])
        centre = np.array([c[0], c[1], surf.height(x, y) + off[2]]) + (hz + lift) * n
        # Heading about z, then the tilt about y that takes z onto the normal.
        tilt = -math.atan(g)
        qy = (math.cos(tilt / 2), 0.0, math.sin(tilt / 2), 0.0)
        qz = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        q = np.zeros(4)
        mujoco.mju_mulQuat(q, np.array(qy), np.array(qz))
        return np.array([*centre, *q])

    def _hand_rest(self, p: FloatArray) -> FloatArray:
        """Where the forearm (a capsule of HAND_RADIUS along y) lies on the surface at the path
        point p (world): its axis HAND_RADIUS off the local tangent plane, over the plateau when
        it reaches the step's threshold."""
        surf = self.spec.surface
        off = self._table_offset()
        x = float(p[0]) - off[0]
        g = surf.slope_x(x, float(p[1]) - off[1])
        z = surf.height(x, float(p[1]) - off[1]) + off[2] + HAND_RADIUS * math.sqrt(1.0 + g * g)
        if surf.kind == "step" and abs(x - CENTER_X) - HAND_RADIUS < step_half_width(
            surf.step_height
        ):
            z += surf.step_height
        return np.array([p[0], p[1], z])

    def _hand_start(self, target: FloatArray) -> FloatArray:
        """Where the forearm starts sliding in from (resting on the surface there), so that its
        way to `target` misses the tool."""
        tool = np.array(self.tool[:2])
        best, best_clear = target, -1.0
        for dx, dy in ((1.0, 0.0), (0.0, 1.0), (0.0, -1.0), (0.7, 0.7), (0.7, -0.7)):
            start = target + HAND_TRAVEL * np.array([dx, dy, 0.0])
            seg = start[:2] - target[:2]
            u = float(np.clip((tool - target[:2]) @ seg / (seg @ seg), 0.0, 1.0))
            clear = float(np.linalg.norm(target[:2] + u * seg - tool))
            if clear > best_clear:
                best, best_clear = start, clear
        return self._hand_rest(best)
