"""Run one episode of a scenario: build the cell, place the arm, control at 1 kHz, log, label.

`run_episode(scenario, seed, duration_s, detector=None, **overrides) -> EpisodeLog` gives 1 kHz
samples with force.*, torque.* (tool frame, filtered, the wrench the tool exerts), lin_vel.*,
ang_vel.* (tool frame), pos.*, quat.* (tool pose in the world), target_force.z,
height_over_path (the tool's height above its reference path, world z [m]: pos.z minus the
reference's z, which follows the nominal surface but not the step's threshold, the drop or an
obstacle), stiffness_scale, mode and abnormal_score (nan without a detector), the scenario's
events and metadata (scenario, seed, surface, gains, versions, stability figures). The scene
holds the tray, the forearm and the table's drop slide when any disturbance of the spec's plan
needs them (a `sequence` may need all three).

With a detector, `detector.update` gets every sample's tool velocity (6,), filtered force (3,)
and, as `command`, the tick's commanded target force.z [N] as a (1,) array (and, as `aux`, the
AUX_SIGNALS its `aux_names` asks for, when it has that attribute); its `abnormal` flag
drives the mode machine of `export.runtime.gain_law` (ADAPTIVE while abnormal, RECOVERY until the
gains are back, then NORMAL); without one the controller stays stiff. ADAPTIVE holds the
movement primitive and RECOVERY runs it at sigma times its pace (`recovery_pace`), except after
an entry whose `Detection.trigger` is the contact-loss rule (`contact_loss_pace`, see
`sim_collect.controller`): then it runs on at full pace until the tool touches a surface again
(filtered F_z above `contact_threshold` for RETOUCH_STEPS samples), or another rule flags.
"""

from __future__ import annotations

import gc
import math
import platform
import struct
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray

import forcewatch
from export.runtime.detection import Detector
from export.runtime.gain_law import GainSchedule
from pipeline.episode import EpisodeLog, Event
from pipeline.schema import FORCE_NAMES, TORQUE_NAMES, VELOCITY_NAMES, Mode
from sim_collect.controller import ReferenceController
from sim_collect.disturbances import DisturbanceDriver
from sim_collect.errors import SimulationError
from sim_collect.ik import solve_ik, tool_rotation
from sim_collect.reference import ReferenceTracks, build_tracks, default_pattern
from sim_collect.scenarios import TABLE_EDGE, ScenarioSpec, make_scenario
from sim_collect.scene import (
    JOINT_LOWER,
    JOINT_UPPER,
    N_JOINTS,
    TIMESTEP,
    SceneOptions,
    build_model,
)
from sim_collect.table_edge import add_excursion

FloatArray = NDArray[np.float64]
RATE_HZ = 1000.0
POS_NAMES = ("pos.x", "pos.y", "pos.z")
QUAT_NAMES = ("quat.w", "quat.x", "quat.y", "quat.z")
# Recorded row: wrench (6), twist (6), pos (3), xmat (9), target, sigma, mode, score,
# height over the path.
_ROW = 29
# Controller signals a detector may ask for as `aux` (besides the command), by name.
AUX_SIGNALS: tuple[str, ...] = ("height_over_path", "torque.x", "torque.y")
# One row into the preallocated log in one call (numpy's per-element boxing costs more).
_PACK_ROW = struct.Struct(f"{_ROW}d").pack_into
_ROW_BYTES = 8 * _ROW
ADAPTIVE = float(Mode.ADAPTIVE)
RECOVERY = float(Mode.RECOVERY)
RETOUCH_STEPS = 20  # samples (20 ms) in contact that end a contact loss's full pace
MAX_JOINT_SPEED = 8.0  # rad/s: beyond this the episode counts as unstable
MAX_TOOL_FORCE = 400.0  # N: a contact explosion
START_HEIGHT = 0.008  # m above the surface where the sponge starts


class EpisodeSim:
    """The simulation of one scenario spec; `run()` returns the episode."""

    def __init__(self, spec: ScenarioSpec) -> None:
        self.spec = spec
        kinds = {d.kind for d in spec.disturbances}
        self.model = build_model(
            spec.surface, SceneOptions(tray="collision" in kinds, hand="blocking" in kinds)
        )
        self.data = mujoco.MjData(self.model)
        self.n_steps = round(spec.duration_s * RATE_HZ)
        self.pattern = default_pattern(spec.pattern)
        for dist in spec.disturbances:
            if dist.kind == TABLE_EDGE:  # the path's run past the table edge
                add_excursion(
                    self.pattern,
                    dist.direction[1],
                    dist.magnitude,
                    dist.start_s,
                    spec.settle_s,
                    dist.duration_s,
                    dist.ramp_s,
                )
        self.tracks: ReferenceTracks = build_tracks(
            spec.surface, self.pattern, spec.target, spec.anchor, self.n_steps + 1, spec.settle_s
        )
        self.rng = np.random.default_rng(spec.seed)
        m, d = self.model, self.data
        p0 = self.tracks.pos[0]
        n0 = np.array(spec.surface.normal(float(p0[0]), float(p0[1])))
        rot0 = tool_rotation(-n0, np.array([math.sqrt(0.5), -math.sqrt(0.5), 0.0]))
        solve_ik(m, d, p0 + START_HEIGHT * n0, rot0)
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        self.controller = ReferenceController(m, d, spec.controller)
        self.controller.q_posture = d.qpos[:N_JOINTS].copy()
        self.schedule = GainSchedule(spec.controller.gain_law)
        self.disturbances = DisturbanceDriver(spec, m, d, self.tracks, self.controller.site_id)

    # ------------------------------------------------------------------ run

    def run(self, detector: Detector | None = None) -> EpisodeLog:
        """Simulate the episode and return its log (raises SimulationError if unstable)."""
        spec, m, d = self.spec, self.model, self.data
        ctl, sched, tracks = self.controller, self.schedule, self.tracks
        n = self.n_steps
        rec = np.zeros((n, _ROW))
        rec_mv = rec.data  # writable buffer for _PACK_ROW
        noise = (
            self.rng.normal(size=(n, 6)) * np.repeat(np.asarray(spec.sensor_noise), 3)
        ).tolist()
        state, row = ctl.state, ctl.row
        sigma = sched.sigma
        qpos, qvel = d.qpos[:N_JOINTS], d.qvel[:N_JOINTS]
        aux_names = tuple(getattr(detector, "aux_names", ()))
        unknown = [a for a in aux_names if a not in AUX_SIGNALS]
        if unknown:
            raise SimulationError(
                f"scenario {spec.name}: the detector asks for {unknown}, which the controller "
                f"does not publish (have: {', '.join(AUX_SIGNALS)})"
            )
        aux_index = [AUX_SIGNALS.index(a) for a in aux_names]
        if detector is not None:
            detector.reset()
        surf = spec.surface
        drive_w = 2.0 * math.pi / surf.drive_period
        driver = self.disturbances
        k = 0  # pattern step: held while ADAPTIVE
        phase = 0.0  # pattern phase [steps]: advances at sigma in RECOVERY when paced
        paced = spec.controller.recovery_pace
        loss_pace = spec.controller.contact_loss_pace
        # The primitive runs on through this ADAPTIVE spell and its RECOVERY (a contact loss)
        # until the tool has touched a surface again for RETOUCH_STEPS samples.
        keep_pace = False
        touching = 0
        f_touch = spec.controller.contact_threshold
        abnormal: bool | None = None
        trigger = ""
        score = math.nan
        max_force = 0.0
        min_margin = math.inf
        pos_list = tracks.pos.tolist()
        vel_list = tracks.vel.tolist()
        force_list = tracks.force.tolist()
        rate_list = tracks.force_rate.tolist()
        moving = surf.drive_axis == "y"
        idle, begin = driver.idle, driver.start
        watch_from = driver.start if driver.records else n + 1
        mode_code = float(sched.mode)
        step1, step2, control = mujoco.mj_step1, mujoco.mj_step2, ctl.step
        # No cyclic garbage comes from the loop (floats, tuples, lists that die young), but the
        # allocations trigger the collector every few steps, a few % of the run: pause it.
        gc_was_enabled = gc.isenabled()
        gc.disable()
        try:
            for i in range(n):
                t = i * TIMESTEP
                if not idle or i == begin:
                    driver.before_step(i, k)
                step1(m, d)
                if detector is not None:
                    # The rest test only matters in ADAPTIVE, whose steps keep adaptive_speed fresh.
                    sigma = sched.update(t, abnormal, ctl.adaptive_speed)
                    code = float(sched.mode)
                    if code == ADAPTIVE and mode_code != ADAPTIVE:
                        # Lost the surface, nothing pushes: holding the path would keep the
                        # tool where the surface went missing (past a table's edge).
                        keep_pace = loss_pace and trigger == "contact_loss"
                        touching = 0
                    elif abnormal and trigger != "contact_loss":
                        keep_pace = False  # something else flags: hold and pace as usual
                    mode_code = code
                ref_pos = pos_list[k]
                ref_vel = vel_list[k]
                if keep_pace:
                    touching = touching + 1 if state[2] > f_touch else 0
                    keep_pace = touching < RETOUCH_STEPS
                pace = paced and mode_code == RECOVERY and not keep_pace
                if pace:  # the primitive runs at sigma times its pace (not the surface's drive)
                    ref_vel = [sigma * ref_vel[0], sigma * ref_vel[1], sigma * ref_vel[2]]
                if moving:
                    ref_pos = [
                        ref_pos[0],
                        ref_pos[1] + surf.drive_amplitude * math.sin(drive_w * t),
                        ref_pos[2],
                    ]
                    ref_vel = [
                        ref_vel[0],
                        ref_vel[1] + surf.drive_amplitude * drive_w * math.cos(drive_w * t),
                        ref_vel[2],
                    ]
                target = force_list[k]
                rate = sigma * rate_list[k] if pace else rate_list[k]
                adaptive = mode_code == ADAPTIVE
                control(target, rate, ref_pos, ref_vel, sigma, noise[i], adaptive, keep_pace)
                step2(m, d)
                if pace:
                    phase += sigma
                    k = min(int(phase), n)
                elif not adaptive or keep_pace:
                    k += 1
                    phase = float(k)
                sample = row.tolist()
                height = sample[14] - ref_pos[2]
                if detector is not None:
                    det = detector.update(
                        i * 1_000_000,
                        ctl.velocity_tool,
                        ctl.force_tool,
                        np.array([target]),
                        [(height, sample[3], sample[4])[j] for j in aux_index]
                        if aux_index
                        else None,
                    )
                    abnormal = bool(det.abnormal)
                    trigger = det.trigger
                    score = float(det.abnormal_score)
                _PACK_ROW(rec_mv, i * _ROW_BYTES, *sample, target, sigma, mode_code, score, height)
                if i >= watch_from:
                    driver.after_step(i, target, sample[2])
                if i % 100 == 0:
                    fmax = float(np.abs(state[:3]).max())
                    max_force = max(max_force, fmax)
                    margin = float(min((qpos - JOINT_LOWER).min(), (JOINT_UPPER - qpos).min()))
                    min_margin = min(min_margin, margin)
                    if (
                        not math.isfinite(fmax)
                        or fmax > MAX_TOOL_FORCE
                        or float(np.abs(qvel).max()) > MAX_JOINT_SPEED
                        or margin < 0.005
                    ):
                        raise SimulationError(
                            f"scenario {spec.name} seed {spec.seed}: unstable at t={t:.3f} s "
                            f"(max |force| {fmax:.1f} N, max joint speed "
                            f"{float(np.abs(qvel).max()):.2f} rad/s, joint-limit margin "
                            f"{margin:.4f} rad)"
                        )
        finally:
            if gc_was_enabled:
                gc.enable()
        return self._episode(rec, driver.events(), max_force, min_margin)

    def _episode(
        self, rec: FloatArray, events: list[Event], max_force: float, min_margin: float
    ) -> EpisodeLog:
        n = self.n_steps
        cols: dict[str, FloatArray] = {}
        for j, name in enumerate(FORCE_NAMES + TORQUE_NAMES + VELOCITY_NAMES):
            cols[name] = rec[:, j].copy()
        for j, name in enumerate(POS_NAMES):
            cols[name] = rec[:, 12 + j].copy()
        quat = mats_to_quats(rec[:, 15:24].reshape(n, 3, 3))
        for j, name in enumerate(QUAT_NAMES):
            cols[name] = quat[:, j].copy()
        cols["target_force.z"] = rec[:, 24].copy()
        cols["stiffness_scale"] = rec[:, 25].copy()
        cols["mode"] = rec[:, 26].copy()
        cols["abnormal_score"] = rec[:, 27].copy()
        cols["height_over_path"] = rec[:, 28].copy()
        t_ns = np.arange(n, dtype=np.int64) * 1_000_000
        spec = self.spec
        metadata: dict[str, Any] = {
            "scenario": spec.name,
            "seed": spec.seed,
            "surface": spec.surface.kind,
            "duration_s": spec.duration_s,
            "rate_hz": RATE_HZ,
            "frames": {"force": "tool", "torque": "tool", "velocity": "tool", "pose": "world"},
            "force_convention": "wrench the tool exerts on the surface; pressing gives force.z > 0",
            "spec": spec.to_json(),
            "gains": spec.controller.to_json(),
            "events": [e.to_json() for e in events],
            "stability": {
                "max_abs_force_n": max_force,
                "min_joint_limit_margin_rad": min_margin,
                "friction_estimate": self.controller.mu,
                "max_tool_speed_mps": float(np.sqrt((rec[:, 6:9] ** 2).sum(axis=1)).max()),
                "braked_steps": self.controller.braked_steps,
                "limit_guard_steps": self.controller.guarded_steps,
            },
            "versions": {
                "forcewatch": forcewatch.__version__,
                "mujoco": mujoco.__version__,
                "numpy": np.__version__,
                "python": platform.python_version(),
            },
        }
        return EpisodeLog(t_ns=t_ns, columns=cols, events=events, metadata=metadata)


def mats_to_quats(R: FloatArray) -> FloatArray:
    """Rotation matrices (N, 3, 3) to unit quaternions (N, 4) as (w, x, y, z) with w >= 0.

    Shepperd's method, vectorised: each row uses the largest of 1 + trace and the diagonal
    terms, so the square root never sees a small argument.
    """
    m00, m11, m22 = R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]
    cand = np.stack(
        [
            1.0 + m00 + m11 + m22,
            1.0 + m00 - m11 - m22,
            1.0 - m00 + m11 - m22,
            1.0 - m00 - m11 + m22,
        ],
        axis=1,
    )
    pick = np.argmax(cand, axis=1)
    s = 2.0 * np.sqrt(np.maximum(cand[np.arange(len(R)), pick], 1e-300))
    d21, d02, d10 = R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]
    s01, s02, s12 = R[:, 0, 1] + R[:, 1, 0], R[:, 0, 2] + R[:, 2, 0], R[:, 1, 2] + R[:, 2, 1]
    q = np.empty((len(R), 4))
    rows = [
        (0.25 * s, d21 / s, d02 / s, d10 / s),
        (d21 / s, 0.25 * s, s01 / s, s02 / s),
        (d02 / s, s01 / s, 0.25 * s, s12 / s),
        (d10 / s, s02 / s, s12 / s, 0.25 * s),
    ]
    for case, comps in enumerate(rows):
        sel = pick == case
        for j in range(4):
            q[sel, j] = comps[j][sel]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.where(q[:, :1] < 0.0, -1.0, 1.0)
    return q


def run_episode(
    scenario: str, seed: int, duration_s: float, detector: Detector | None = None, **overrides: Any
) -> EpisodeLog:
    """Simulate `scenario` with `seed` for `duration_s` seconds at 1 kHz (see module docstring)."""
    spec = make_scenario(scenario, seed, duration_s, **overrides)
    return EpisodeSim(spec).run(detector)
