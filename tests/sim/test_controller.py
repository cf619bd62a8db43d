"""The reference controller in the cell: force tracking, gravity compensation, soft mode."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import mujoco
import numpy as np
import pytest
from numpy.typing import NDArray

from export.runtime.detection import Detection, Trigger
from pipeline.episode import EpisodeLog
from pipeline.schema import Mode
from sim_collect.controller import ReferenceController
from sim_collect.ik import solve_ik, tool_rotation
from sim_collect.limit_detector import ForceLimitDetector
from sim_collect.runner import RETOUCH_STEPS, EpisodeSim, run_episode
from sim_collect.scenarios import ScenarioSpec, make_scenario
from sim_collect.scene import build_model
from sim_collect.surfaces import CENTER_X, TOP_Z, Surface


def _tilt_deg(
    ep_cols: dict[str, NDArray[np.float64]], normal: NDArray[np.float64]
) -> NDArray[np.float64]:
    w, x, y, z = (ep_cols[k] for k in ("quat.w", "quat.x", "quat.y", "quat.z"))
    axis = np.stack([2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y)], axis=1)
    return np.degrees(np.arccos(np.clip(-(axis @ normal), -1.0, 1.0)))


def test_tracks_the_sine_target_on_the_flat_table() -> None:
    ep = run_episode("flat", 5, 5.0, target="sine", friction=0.4, period_s=5.0)
    f, target = ep.columns["force.z"], ep.columns["target_force.z"]
    steady = slice(2000, None)
    rmse = float(np.sqrt(np.mean((f[steady] - target[steady]) ** 2)))
    assert rmse < 0.6, rmse
    assert np.ptp(target[steady]) > 3.0  # the sine really moves
    assert _tilt_deg(ep.columns, np.array([0.0, 0.0, 1.0]))[steady].max() < 6.0
    # The friction fit converges to the surface's coefficient.
    assert ep.metadata["stability"]["friction_estimate"] == pytest.approx(0.4, abs=0.1)
    # The tool really wipes: it covers centimetres in x and y.
    assert np.ptp(ep.columns["pos.x"][steady]) > 0.03 and np.ptp(ep.columns["pos.y"][steady]) > 0.03


def test_gravity_compensated_force_is_zero_in_free_space() -> None:
    m = build_model(Surface())
    d = mujoco.MjData(m)
    solve_ik(
        m,
        d,
        np.array([CENTER_X, 0.0, TOP_Z + 0.08]),
        tool_rotation(np.array([0.3, 0.0, -1.0]), np.array([1.0, -1.0, 0.0])),
    )
    mujoco.mj_forward(m, d)
    ctl = ReferenceController(m, d)
    pos = d.site_xpos[ctl.site_id].tolist()
    for _ in range(600):
        mujoco.mj_step1(m, d)
        ctl.step(0.0, 0.0, pos, [0.0, 0.0, 0.0], 1.0)
        mujoco.mj_step2(m, d)
    assert np.abs(ctl.force_tool).max() < 0.3, ctl.force_tool
    assert np.abs(ctl.torque_tool).max() < 0.05, ctl.torque_tool
    # The impedance holds the pose: millimetres.
    assert np.linalg.norm(d.site_xpos[ctl.site_id] - np.array(pos)) < 0.003


class CountingDetector(ForceLimitDetector):
    """The limit detector, also checking what the controller feeds it every sample."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0
        self.last_t = -1
        self.commands: list[float] = []

    def update(
        self,
        t_ns: int,
        velocity_tool: NDArray[np.float64],
        force_tool: NDArray[np.float64],
        command: NDArray[np.float64] | None = None,
        aux: Sequence[float] | None = None,
    ) -> Detection:
        assert velocity_tool.shape == (6,) and force_tool.shape == (3,)
        assert command is not None and command.shape == (1,)
        assert t_ns == self.last_t + 1_000_000 or self.last_t < 0
        self.last_t = t_ns
        self.calls += 1
        self.commands.append(float(command[0]))
        return super().update(t_ns, velocity_tool, force_tool, command)


def test_detector_drives_soft_mode_and_recovery_when_dragged() -> None:
    detector = CountingDetector()
    ep = run_episode("dragging", 3, 7.0, detector=detector, event_start_s=2.0)
    assert detector.calls == len(ep)
    # The command is the tick's commanded target force, as logged.
    np.testing.assert_array_equal(detector.commands, ep.columns["target_force.z"])
    mode, k = ep.columns["mode"], ep.columns["stiffness_scale"]
    t = ep.t_ns / 1e9
    (event,) = ep.events
    adaptive = np.flatnonzero(mode == Mode.ADAPTIVE)
    assert adaptive.size and t[adaptive[0]] >= event.start_ns / 1e9
    # Stiffness reaches 2 % of k_max within 300 ms of entering ADAPTIVE.
    entry = adaptive[0]
    soft = np.flatnonzero(k[entry:] <= 0.02)
    assert soft.size and soft[0] <= 300
    assert (mode == Mode.RECOVERY).any()
    assert np.all(np.isfinite(ep.columns["abnormal_score"]))
    # Without a detector the same episode stays stiff.
    stiff = run_episode("dragging", 3, 3.0, event_start_s=2.0)
    assert set(stiff.columns["stiffness_scale"]) == {1.0}
    assert set(stiff.columns["mode"]) == {float(Mode.NORMAL)}
    assert np.all(np.isnan(stiff.columns["abnormal_score"]))


def test_soft_arm_yields_to_the_pull() -> None:
    stiff = run_episode("dragging", 4, 4.5, event_start_s=2.0)
    soft = run_episode("dragging", 4, 4.5, event_start_s=2.0, detector=ForceLimitDetector())

    def travel(ep) -> float:
        p = np.stack([ep.columns[c] for c in ("pos.x", "pos.y", "pos.z")], axis=1)
        return float(np.linalg.norm(p[4400] - p[2000]))

    assert travel(soft) > travel(stiff) + 0.03
    assert math.isfinite(travel(soft))


def test_a_blocked_stiff_arm_is_kept_off_its_joint_limits() -> None:
    """Open loop (stiff NORMAL, no detector): the forearm blocks the arm on a 17-degree slope
    and the pattern drives a joint toward its limit; the NORMAL-mode guard (0.05 rad zone)
    holds it off, where without the guard the episode failed as unstable at 9.3 s."""
    from sim_collect.runner import EpisodeSim
    from sim_collect.scenarios import make_scenario

    sim = EpisodeSim(make_scenario("blocking", 4_100_166, 12.0))
    ep = sim.run(None)
    assert sim.controller.guarded_steps > 0
    assert [e.kind for e in ep.events] == ["blocking"]
    assert set(np.unique(ep.columns["mode"])) == {float(Mode.NORMAL)}


def test_a_pull_on_the_stiff_arm_does_not_drive_the_elbow_past_its_limit() -> None:
    """Open loop: a person pulls the stiff arm toward the base on a slope (dragging seed
    9 500 061 of the stability sweep); the normal zone's 10 N*m at the limit lost (the elbow went
    0.5 mrad past it at 4.5 s), the hard stage within 0.02 rad holds it off."""
    from sim_collect.controller import ControllerConfig
    from sim_collect.errors import SimulationError

    with pytest.raises(SimulationError, match=r"joint-limit margin -0\.000"):
        run_episode(
            "dragging",
            9_500_061,
            4.6,
            event_start_s=2.5,
            controller=ControllerConfig(hard_limit_kp=0.0),
        )
    ep = run_episode("dragging", 9_500_061, 6.0, event_start_s=2.5)
    stability = ep.metadata["stability"]
    assert 0.005 < stability["min_joint_limit_margin_rad"] < 0.02
    assert stability["limit_guard_steps"] > 0
    assert [e.kind for e in ep.events] == ["dragging"]


class WindowDetector:
    """Abnormal from on_s to off_s [s]: drives ADAPTIVE, then RECOVERY, on a fixed schedule.
    Its flags carry `trigger` ("" = not told), "learned" from switch_s [s] on when given."""

    aux_names: tuple[str, ...] = ()

    def __init__(
        self, on_s: float, off_s: float, trigger: Trigger = "", switch_s: float | None = None
    ) -> None:
        self.on_ns, self.off_ns = round(on_s * 1e9), round(off_s * 1e9)
        self.trigger = trigger
        self.switch_ns = None if switch_s is None else round(switch_s * 1e9)

    def reset(self) -> None:
        """Nothing to forget."""

    def update(
        self,
        t_ns: int,
        velocity_tool: NDArray[np.float64],
        force_tool: NDArray[np.float64],
        command: NDArray[np.float64] | None = None,
        aux: Sequence[float] | None = None,
    ) -> Detection:
        abnormal = self.on_ns <= t_ns < self.off_ns
        if not abnormal:
            return Detection(0.0, 0.0, False)
        switched = self.switch_ns is not None and t_ns >= self.switch_ns
        return Detection(0.0, 1.0, True, "learned" if switched else self.trigger)


def test_recovery_runs_the_primitive_at_sigma_times_its_pace() -> None:
    spec = make_scenario("flat", 5, 7.0)
    unpaced = replace(spec, controller=replace(spec.controller, recovery_pace=False))
    assert spec.controller.recovery_pace
    paced = EpisodeSim(spec).run(WindowDetector(2.0, 2.3))
    full = EpisodeSim(unpaced).run(WindowDetector(2.0, 2.3))
    open_loop = EpisodeSim(spec).run()
    mode, sigma = paced.columns["mode"], paced.columns["stiffness_scale"]
    a = int(np.flatnonzero(mode == Mode.ADAPTIVE)[0])
    r = int(np.flatnonzero(mode == Mode.RECOVERY)[0])
    back = r + int(np.flatnonzero(mode[r:] == Mode.NORMAL)[0])
    for name in ("force.z", "pos.x", "target_force.z"):  # the same up to RECOVERY
        np.testing.assert_array_equal(paced.columns[name][:r], full.columns[name][:r])
    # In RECOVERY the pattern step is int(a + the sum of sigma so far): the commanded target
    # is the open-loop track's at that step (ADAPTIVE held it at a).
    phase = np.cumsum(np.concatenate([[float(a)], sigma[r : back - 1]]))
    steps = phase.astype(np.int64)
    np.testing.assert_array_equal(
        paced.columns["target_force.z"][r:back], open_loop.columns["target_force.z"][steps]
    )
    # Unpaced, the step runs on at one per sample from a.
    np.testing.assert_array_equal(
        full.columns["target_force.z"][r : r + 500],
        open_loop.columns["target_force.z"][a : a + 500],
    )

    # Early in RECOVERY the paced tool moves slower than the unpaced one.
    def speed(ep: Any) -> float:
        v = np.stack([ep.columns[f"lin_vel.{c}"] for c in "xyz"], axis=1)
        return float(np.linalg.norm(v[r : r + 500], axis=1).mean())

    assert speed(paced) < 0.6 * speed(full)
    # Open loop never leaves NORMAL: the pace changes nothing there.
    open_unpaced = EpisodeSim(unpaced).run()
    for name in ("force.x", "force.z", "pos.y"):
        np.testing.assert_array_equal(open_loop.columns[name], open_unpaced.columns[name])


def _held_from(ep: Any, open_target: NDArray[np.float64]) -> int:
    """First sample whose commanded target is no longer the open-loop track's (the pattern step
    fell behind the sample index); checks that the step then holds until RECOVERY."""
    target = ep.columns["target_force.z"]
    j = int(np.flatnonzero(target != open_target)[0])
    rec = int(np.flatnonzero(ep.columns["mode"] == Mode.RECOVERY)[0])
    assert np.all(target[j - 1 : rec] == target[j - 1]), "held until RECOVERY"
    return j


def test_a_contact_loss_entry_runs_the_primitive_on_until_the_tool_touches() -> None:
    """ADAPTIVE entered on the contact-loss rule alone holds the pattern step only once the
    tool is in contact again; any other trigger holds it from the entry."""
    spec = make_scenario("flat", 5, 4.0)
    open_target = EpisodeSim(spec).run().columns["target_force.z"]
    # The tool never left the table here: RETOUCH_STEPS samples in contact end the full pace.
    loss = EpisodeSim(spec).run(WindowDetector(2.0, 2.3, "contact_loss"))
    a = int(np.flatnonzero(loss.columns["mode"] == Mode.ADAPTIVE)[0])
    assert a + RETOUCH_STEPS - 1 <= _held_from(loss, open_target) <= a + RETOUCH_STEPS + 1
    for ep in (
        EpisodeSim(spec).run(WindowDetector(2.0, 2.3, "learned")),
        EpisodeSim(spec).run(WindowDetector(2.0, 2.3, "reflex")),
        EpisodeSim(spec).run(WindowDetector(2.0, 2.3)),
        EpisodeSim(replace(spec, controller=replace(spec.controller, contact_loss_pace=False))).run(
            WindowDetector(2.0, 2.3, "contact_loss")
        ),
    ):
        assert a <= _held_from(ep, open_target) <= a + 2


class LossFlag:
    """A contact-loss flag of 0.25 s (the rule's usual on-time) from the first sample after
    2 s whose F_z is under 1 N; "learned" from learned_after_s [s] into it when given."""

    aux_names: tuple[str, ...] = ()

    def __init__(self, learned_after_s: float | None = None) -> None:
        self.learned_ns = None if learned_after_s is None else round(learned_after_s * 1e9)

    def reset(self) -> None:
        """Not fired yet."""
        self.on_ns: int | None = None

    def update(
        self,
        t_ns: int,
        velocity_tool: NDArray[np.float64],
        force_tool: NDArray[np.float64],
        command: NDArray[np.float64] | None = None,
        aux: Sequence[float] | None = None,
    ) -> Detection:
        if self.on_ns is None and t_ns > 2_000_000_000 and force_tool[2] < 1.0:
            self.on_ns = t_ns
        since = math.inf if self.on_ns is None else t_ns - self.on_ns
        if not since < 250_000_000:
            return Detection(0.0, 0.0, False)
        learned = self.learned_ns is not None and since >= self.learned_ns
        return Detection(0.0, 1.0, True, "learned" if learned else "contact_loss")


def test_past_a_table_edge_the_primitive_runs_on_and_brings_the_tool_back_sooner() -> None:
    """Wiping over the edge: the contact-loss flag no longer keeps the tool out there (seed 2
    with a sine target: back on the top 2.6 s after the loss on pace, 3.8 s with the path held
    and paced)."""
    # A sine target, so that the commanded force tells the pattern step.
    spec = make_scenario("table_edge", 2, 9.0, target="sine")
    open_target = EpisodeSim(spec).run().columns["target_force.z"]

    def run(pace: bool, flag: LossFlag) -> EpisodeLog:
        s = replace(spec, controller=replace(spec.controller, contact_loss_pace=pace))
        return EpisodeSim(s).run(flag)

    def back_after_s(ep: EpisodeLog) -> float:
        (event,) = ep.events
        assert event.released_ns is not None, "contact back on the top"
        return (event.released_ns - event.start_ns) / 1e9

    on_pace = run(True, LossFlag())
    mode = on_pace.columns["mode"]
    a = int(np.flatnonzero(mode == Mode.ADAPTIVE)[0])
    r = int(np.flatnonzero(mode == Mode.RECOVERY)[0])
    # Off the table the step runs on through ADAPTIVE and into RECOVERY.
    assert _held_from(on_pace, open_target) > r + 200 > a + 400
    held = run(False, LossFlag())
    assert back_after_s(on_pace) < back_after_s(held) - 1.0
    # The learned score flagging 100 ms into the spell holds the step from then on.
    mixed = run(True, LossFlag(learned_after_s=0.1))
    assert a + 99 <= _held_from(mixed, open_target) <= a + 103


class AuxRecorder(WindowDetector):
    """Never abnormal; records the `aux` samples the runner feeds for its aux_names."""

    aux_names = ("torque.x", "height_over_path", "torque.y")

    def __init__(self) -> None:
        super().__init__(0.0, 0.0)
        self.aux: list[list[float]] = []

    def update(
        self,
        t_ns: int,
        velocity_tool: NDArray[np.float64],
        force_tool: NDArray[np.float64],
        command: NDArray[np.float64] | None = None,
        aux: Sequence[float] | None = None,
    ) -> Detection:
        assert aux is not None
        self.aux.append(list(aux))
        return Detection(0.0, 0.0, False)


def test_runner_feeds_the_named_aux_signals_as_logged() -> None:
    """aux carries the named controller signals in the detector's order, each sample the value
    the episode logs (the friction cone's CoP part reads torque.x/y there)."""
    rec = AuxRecorder()
    ep = EpisodeSim(make_scenario("flat", 6, 1.0)).run(rec)
    aux = np.array(rec.aux)
    assert aux.shape == (len(ep), 3)
    for j, name in enumerate(AuxRecorder.aux_names):
        np.testing.assert_array_equal(aux[:, j], ep.columns[name])
    assert np.abs(aux[:, 0]).max() > 0.0  # a real moment, not zeros


def test_a_side_touch_in_a_contact_loss_spell_backs_up_to_the_path() -> None:
    """Past the table's edge the tool sinks beside the table; when the path brings it back the
    sponge meets the chamfer from the side (|F_xy| > F_n). From that touch the force offset
    returns to the path (at most max_force_velocity) instead of searching deeper, for up to
    side_retract_s or until a surface-like touch. The same run without the rule is identical
    up to that touch and keeps its offset. Over a dropped table no touch is sideways, so
    nothing changes and the tool still follows the table down."""

    def run(spec: ScenarioSpec, ratio: float) -> tuple[EpisodeLog, list[float]]:
        s = replace(spec, controller=replace(spec.controller, side_touch_ratio=ratio))
        sim = EpisodeSim(s)
        ctl, step = sim.controller, sim.controller.step
        offsets: list[float] = []

        def recorded(*args: Any) -> None:
            step(*args)
            offsets.append(math.dist(ctl.force_offset, (0.0, 0.0, 0.0)))

        ctl.step = recorded  # type: ignore[method-assign,assignment]
        return sim.run(LossFlag()), offsets

    edge = make_scenario("table_edge", 2, 9.0, target="sine")
    (on, off_on), (off, off_off) = run(edge, 1.0), run(edge, math.inf)
    (event,) = on.events
    c = on.columns
    fxy = np.hypot(c["force.x"], c["force.y"])
    side = (c["force.z"] > 2.0) & (fxy > c["force.z"]) & (on.t_ns > event.start_ns)
    k = int(np.flatnonzero(side)[0])  # the first side touch of the spell
    np.testing.assert_array_equal(on.columns["pos.z"][:k], off.columns["pos.z"][:k])
    assert off_on[k + 100] < off_on[k] - 0.005  # backing up: 5 mm and more in 100 ms
    assert off_off[k + 100] > off_off[k] - 0.001  # without the rule: no return
    drop = make_scenario("contact_loss", 2, 9.0)
    (a, _), (b, _) = run(drop, 1.0), run(drop, math.inf)
    assert [e.kind for e in a.events] == ["contact_loss"]
    np.testing.assert_array_equal(a.columns["pos.z"], b.columns["pos.z"])
