"""The scenario's actions on the cell, step by step, and the ground truth they leave.

`DisturbanceDriver.before_step(i, k)` acts before physics step i (pattern step k): it drives the
table's slide (moving table, dropping table), changes the friction, puts the tray down (and parks
it again after `stay_s`), moves the person's forearm in (and out after `stay_s`), applies the
person's pull. `after_step(i, target)` records what happened:
robot-obstacle contacts above CONTACT_ONSET_N, loss and return of the contact force. `events()`
turns that record into `pipeline.episode.Event`s:
- collision, blocking: first to last robot contact with the tray / forearm;
- dragging: while the pull is on; contact_loss: from the drop until the force is back;
- friction_change: from the change to the end of the episode.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
from numpy.typing import NDArray

from pipeline.episode import Event
from sim_collect.reference import ReferenceTracks
from sim_collect.scenarios import ScenarioSpec
from sim_collect.scene import HAND_HOME, N_JOINTS, PARKED_TRAY, TIMESTEP, TRAY_HALF

FloatArray = NDArray[np.float64]
RATE_HZ = 1000.0
# The person pulls the arm at the wrist's tool holder, below the F/T sensor (so it is measured).
DRAG_BODY = "ft_body"
DRAG_DISTANCE = 0.2  # m: how far the person wants to pull the tool
DRAG_KP = 600.0  # N/m
DRAG_KD = 60.0  # N*s/m
TRAY_GAP = 0.08  # m from the tool point to the tray edge when put down (the sponge reaches 4.5 cm)
PLACE_CLEARANCE = 0.2  # m: the forearm is put down at least this far from the tool
CONTACT_ONSET_N = 1.0  # N: robot-obstacle contact counts for the event above this normal force
HAND_TRAVEL = 0.4  # m: the person's forearm slides in over the table this far
HAND_SPEED = 0.3  # m/s
HAND_LIFT = 0.15  # m: the forearm is lifted this high when the person takes it away
TABLE_DROP_S = 0.06  # s: the table drops within this time


class DisturbanceDriver:
    """Applies `spec`'s disturbance to (model, data) and records its ground truth."""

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
        dist = spec.disturbance
        self.kind = dist.kind
        self.start = round(dist.start_s * RATE_HZ) if dist.kind else self.n + 1
        self.drag_end = self.start + round((2.0 * dist.ramp_s + dist.duration_s) * RATE_HZ)
        # Step at which the person takes the tray / forearm away again (never when None).
        self.remove_at = (
            self.start + round(dist.stay_s * RATE_HZ) if dist.stay_s is not None else self.n + 1
        )
        m = model
        surface = spec.surface
        self.table_ctrl = -1
        if surface.drive_axis is not None:
            self.table_ctrl = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "table_drive")
        self.drive_w = 2.0 * math.pi / surface.drive_period
        self.hand_ctrl = -1
        if dist.kind == "blocking":
            self.hand_ctrl = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "hand_x")
            data.ctrl[self.hand_ctrl : self.hand_ctrl + 3] = 0.0
        self.obstacle = -1
        if dist.kind in ("collision", "blocking"):
            name = "tray" if dist.kind == "collision" else "hand"
            self.obstacle = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name))
        self.surface_geoms = [
            i
            for i in range(m.ngeom)
            if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or "").startswith("surface")
        ]
        bodies = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"link{i}") for i in range(8)}
        bodies |= {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, b) for b in ("ft_body", "sponge")}
        self.robot_geoms = {i for i in range(m.ngeom) if int(m.geom_bodyid[i]) in bodies}
        self.wrist = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, DRAG_BODY)
        self._force6 = np.zeros(6)
        self.hand_from = self.hand_to = np.zeros(3)
        self.drag_goal = self.tool_prev = np.zeros(3)
        self.touching: list[int] = []
        self.lost_at = self.regained_at = -1
        # idle: no action but at `start` (the common case); records: after_step has work to do.
        self.idle = self.table_ctrl < 0 and dist.kind in ("", "friction_change")
        self.records = self.obstacle >= 0 or dist.kind == "contact_loss"
        assert N_JOINTS == 7

    # ------------------------------------------------------------------ per step

    def before_step(self, i: int, k: int) -> None:
        """Act on the cell before physics step i (pattern step k); a no-op when `idle` except at
        `start`."""
        if i == self.start:
            self._begin(k)
        if self.idle:
            return
        d, dist = self.d, self.spec.disturbance
        if self.table_ctrl >= 0:
            if self.spec.surface.drive_axis == "y":
                amp = self.spec.surface.drive_amplitude
                d.ctrl[self.table_ctrl] = amp * math.sin(self.drive_w * i * TIMESTEP)
            elif i >= self.start:
                s = min((i - self.start) * TIMESTEP / TABLE_DROP_S, 1.0)
                d.ctrl[self.table_ctrl] = -dist.magnitude * s
        if self.kind == "collision" and i == self.remove_at:
            self._park_tray()
        if self.kind == "blocking" and i >= self.start:
            s = min((i - self.start) * TIMESTEP * HAND_SPEED / HAND_TRAVEL, 1.0)
            lift = 0.0
            if i >= self.remove_at:  # the person lifts the forearm and draws it back
                back = (i - self.remove_at) * TIMESTEP * HAND_SPEED
                s = min(s, max(1.0 - back / HAND_TRAVEL, 0.0))
                lift = min(back, HAND_LIFT)
            target = self.hand_from + s * (self.hand_to - self.hand_from)
            target[2] += lift
            d.ctrl[self.hand_ctrl : self.hand_ctrl + 3] = target - np.asarray(HAND_HOME)
        elif self.kind == "dragging" and self.start <= i <= self.drag_end:
            d.xfrc_applied[self.wrist, :3] = self._pull(i) if i < self.drag_end else 0.0

    def after_step(self, i: int, target_force: float, normal_force: float) -> None:
        """Record the ground truth of step i (normal force [N] along the tool axis); only needed
        from `start` on and when `records`."""
        if i < self.start:
            return
        if self.obstacle >= 0 and self._robot_touches():
            self.touching.append(i)
        elif self.kind == "contact_loss" and self.regained_at < 0:
            if self.lost_at < 0:
                self.lost_at = i
            elif i - self.lost_at > 100 and normal_force > 0.5 * target_force:
                self.regained_at = i

    def events(self) -> list[Event]:
        """The ground-truth events of the episode so far."""
        ms, n, kind = 1_000_000, self.n, self.kind
        if kind in ("collision", "blocking") and self.touching:
            return [Event(kind, self.touching[0] * ms, (self.touching[-1] + 1) * ms)]
        if kind == "dragging" and self.start < n:
            return [Event("dragging", self.start * ms, min(self.drag_end, n) * ms)]
        if kind == "contact_loss" and self.lost_at >= 0:
            end = self.regained_at if self.regained_at >= 0 else n
            return [Event("contact_loss", self.lost_at * ms, end * ms)]
        if kind == "friction_change" and self.start < n:
            return [Event("friction_change", self.start * ms, n * ms)]
        return []

    # ------------------------------------------------------------------ actions

    def _begin(self, k: int) -> None:
        m, d, dist = self.m, self.d, self.spec.disturbance
        if self.kind == "friction_change":
            for g in self.surface_geoms:
                m.geom_friction[g, 0] = dist.magnitude
        elif self.kind == "collision":
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "tray_free")
            qadr, dadr = int(m.jnt_qposadr[jid]), int(m.jnt_dofadr[jid])
            d.qpos[qadr : qadr + 7] = self._tray_pose(k)
            d.qvel[dadr : dadr + 6] = 0.0
        elif self.kind == "blocking":
            self.hand_to = self._place_point(k) + np.array([0.0, 0.0, 0.045])
            self.hand_from = self._hand_start(self.hand_to)
        elif self.kind == "dragging":
            self.drag_goal = np.array(self.tool) + DRAG_DISTANCE * np.asarray(dist.direction)
            self.tool_prev = np.array(self.tool)

    def _park_tray(self) -> None:
        """The person takes the tray away: back to its parking pose, at rest."""
        m, d = self.m, self.d
        jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "tray_free")
        qadr, dadr = int(m.jnt_qposadr[jid]), int(m.jnt_dofadr[jid])
        d.qpos[qadr : qadr + 7] = (*PARKED_TRAY, 1.0, 0.0, 0.0, 0.0)
        d.qvel[dadr : dadr + 6] = 0.0

    def _pull(self, i: int) -> FloatArray:
        """The person's pull [N] (world) at step i: a ramped, force-limited spring-damper toward
        a point DRAG_DISTANCE away, so a soft arm follows the hand instead of flying off."""
        dist = self.spec.disturbance
        tau = (i - self.start) * TIMESTEP
        ramp = min(tau / dist.ramp_s, 1.0, max((self.drag_end - i) * TIMESTEP / dist.ramp_s, 0.0))
        tool = np.array(self.tool)
        pull: FloatArray = (
            DRAG_KP * (self.drag_goal - tool) - DRAG_KD * (tool - self.tool_prev) / TIMESTEP
        )
        self.tool_prev = tool
        size = float(np.linalg.norm(pull))
        limit = dist.magnitude * ramp
        if size > limit:
            pull *= limit / size
        return pull

    def _robot_touches(self) -> bool:
        """Whether a robot geom presses on the obstacle with more than CONTACT_ONSET_N."""
        m, d, geom, robot = self.m, self.d, self.obstacle, self.robot_geoms
        for k in range(d.ncon):
            c = d.contact[k]
            g1, g2 = int(c.geom1), int(c.geom2)
            if (g1 == geom and g2 in robot) or (g2 == geom and g1 in robot):
                mujoco.mj_contactForce(m, d, k, self._force6)
                if self._force6[0] > CONTACT_ONSET_N:
                    return True
        return False

    # ------------------------------------------------------------------ placement

    def _place_point(self, k_now: int) -> FloatArray:
        """A point on the path at least `lead_s` ahead of step k_now and PLACE_CLEARANCE from the
        tool (the farthest point of the coming path if none is that far)."""
        lead = round(self.spec.disturbance.lead_s * RATE_HZ)
        tool = np.array(self.tool[:2])
        ahead = self.tracks.pos[min(k_now + lead, self.n) :]
        dist = np.linalg.norm(ahead[:, :2] - tool, axis=1)
        far = np.flatnonzero(dist >= PLACE_CLEARANCE)
        k = int(far[0]) if far.size else int(np.argmax(dist))
        return np.array(ahead[k])

    def _tray_pose(self, k_now: int) -> FloatArray:
        """Free-joint pose (7,) of the tray put down across the path ahead: its near edge on the
        path about `lead_s` ahead of step k_now and TRAY_GAP clear of the tool."""
        hx, hy, hz = TRAY_HALF
        tool = np.array(self.tool[:2])
        lead = round(self.spec.disturbance.lead_s * RATE_HZ)
        best, best_gap = np.zeros(7), -1.0
        for k in range(min(k_now + lead, self.n), self.n, 20):
            p, v = self.tracks.pos[k], self.tracks.vel[k, :2]
            speed = float(np.linalg.norm(v))
            if speed < 0.02:
                continue
            u = v / speed
            c = p[:2] + (hx + 0.01) * u
            rel = tool - c
            gx = abs(float(rel @ u)) - hx
            gy = abs(float(rel[0] * -u[1] + rel[1] * u[0])) - hy
            gap = math.hypot(max(gx, 0.0), max(gy, 0.0))
            if gap > best_gap:
                yaw = math.atan2(float(u[1]), float(u[0]))
                z = self.spec.surface.height(float(c[0]), float(c[1])) + hz + 0.002
                best_gap = gap
                best = np.array([c[0], c[1], z, math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
                if gap >= TRAY_GAP:
                    return best
        if best_gap >= 0.06:
            return best
        # No such pose: beyond the path's farthest point, as seen from the tool.
        p = self._place_point(k_now)
        away = p[:2] - tool
        away /= max(float(np.linalg.norm(away)), 1e-9)
        c = p[:2] + (math.hypot(hx, hy) + TRAY_GAP) * away
        z = self.spec.surface.height(float(c[0]), float(c[1])) + hz + 0.002
        return np.array([c[0], c[1], z, 1.0, 0.0, 0.0, 0.0])

    def _hand_start(self, target: FloatArray) -> FloatArray:
        """Where the forearm starts sliding in from, so that its way to `target` misses the tool."""
        tool = np.array(self.tool[:2])
        best, best_clear = target, -1.0
        for dx, dy in ((1.0, 0.0), (0.0, 1.0), (0.0, -1.0), (0.7, 0.7), (0.7, -0.7)):
            start = target + HAND_TRAVEL * np.array([dx, dy, 0.0])
            seg = start[:2] - target[:2]
            u = float(np.clip((tool - target[:2]) @ seg / (seg @ seg), 0.0, 1.0))
            clear = float(np.linalg.norm(target[:2] + u * seg - tool))
            if clear > best_clear:
                best, best_clear = start, clear
        return best
