"""The detector runtime: ONNX Runtime and numpy only (never torch), fed 1 kHz controller samples.

`DetectorRuntime(bundle_dir)` implements `export.runtime.detection.Detector`. It verifies every
bundle file's sha256, opens the bundle's score graph (detector_score.onnx: `score` and
`member_scores` only) with one intra-op and one inter-op thread, sequential execution and
no spinning, and warms the session up. Samples are averaged over each dataset period centred on
the grid k * P (a simple anti-alias filter before decimation, aligned with the pipeline's
zero-phase resampling); when a period is complete (the first sample of the next one arrives) its
average enters the last-L history, the window is scored once and the abnormal score advances by
the integration rule of `export.runtime.threshold`. Between model ticks `update` returns the last
result.
With a `reflex` in calibration.json, a model-free force-rate reflex (`export.runtime.reflex`) runs
on
every sample and its flag is OR'ed with the learned one (`reflex_on` tells which fired), from
the moment the first window is full, like the learned flag. With a `contact_loss` rule
(`export.runtime.contact_loss`) the same holds for it: it reads F_z and, when the rule names one,
the
commanded target force on every sample, and `contact_loss_on` tells when it fired; a rule
with a gate (e.g. `height_over_path`) reads that channel too, from the command when the graph
takes it, else from `aux` (A,), the samples of `aux_names` that the rules alone read.
A bundle whose graph has a `command` input (bundle.json `inputs.command`) needs the controller's
command (C,) with every sample, averaged like velocity and force; without it the sample faults.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from numpy.typing import NDArray

from export.errors import BundleError
from export.runtime.bundle import BundleInfo, load_bundle
from export.runtime.contact_loss import ContactLoss
from export.runtime.detection import Detection, Trigger
from export.runtime.reflex import ForceRateReflex
from export.runtime.threshold import AbnormalIntegrator, Calibration

CONE_FORCES = ("force.x", "force.y", "force.z")  # the friction cone's channels, in this order
CONE_VELOCITY = ("lin_vel.x", "lin_vel.y")  # its motion part's, the velocity's first two
CONE_TORQUES = ("torque.x", "torque.y")  # its centre-of-pressure part's, fed as aux

WARMUP_RUNS = 3


def session_options() -> ort.SessionOptions:
    """Low-latency options: 1 intra/inter-op thread, sequential, no spinning, full optimisation."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    # Bundles come with constants folded (export.builder.graph_passes), so every level runs the same
    # nodes per call; an ORT-optimised copy saved at export shortened a session start by 0.8 of
    # 3.8 ms only, not worth an ORT-version-bound file in the bundle.
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.add_session_config_entry("session.inter_op.allow_spinning", "0")
    return opts


def open_session(path: Path) -> ort.InferenceSession:
    """InferenceSession on the CPU provider; BundleError naming the file when it cannot load."""
    try:
        return ort.InferenceSession(
            str(path), sess_options=session_options(), providers=["CPUExecutionProvider"]
        )
    except Exception as exc:  # ORT raises its own Fail/InvalidGraph/... types
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise BundleError(f"{path}: ONNX Runtime cannot load the detector ({first})") from exc


def decimate(
    t_ns: NDArray[np.int64], samples: NDArray[np.float64], period_ns: int
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Average samples (N, C) over dataset periods; return (grid stamps (K,), means (K, C)).

    The batch twin of the runtime's streaming filter: bin k holds the samples in
    [k*P - P/2, k*P + P/2) and stands for grid time k*P, like the pipeline's zero-phase
    resampling onto k * period. Empty bins are skipped, and the last (possibly incomplete) bin
    is dropped as the runtime only scores a period once the next one has started.
    """
    bins = (t_ns + period_ns // 2) // period_ns
    edges = np.flatnonzero(np.diff(bins)) + 1
    starts = np.concatenate([[0], edges])
    sums = np.add.reduceat(samples, starts, axis=0)
    counts = np.diff(np.concatenate([starts, [bins.shape[0]]]))
    means = sums / counts[:, None]
    stamps = bins[starts] * period_ns
    return stamps[:-1].astype(np.int64), means[:-1]


def _floats(x: NDArray[np.float64] | Sequence[float]) -> list[float]:
    """A sample (N,) (any shape that flattens to N values) as Python floats."""
    values: list[float] = np.asarray(x, dtype=np.float64).reshape(-1).tolist()
    return values


class DetectorRuntime:
    """Streaming detector over an exported bundle (see the module docstring).

    calibration: overrides the bundle's calibration.json; when None the bundle must be
    calibrated unless `require_calibration` is False (then A stays 0 and only the score and the
    fail-safe flags are meaningful, which is what `calibrate` needs).
    """

    def __init__(
        self,
        bundle_dir: Path | str,
        *,
        calibration: Calibration | None = None,
        require_calibration: bool = True,
    ) -> None:
        self.bundle: BundleInfo = load_bundle(bundle_dir)
        if calibration is None:
            if self.bundle.is_calibrated:
                calibration = Calibration.load(self.bundle.calibration_path)
            elif require_calibration:
                raise BundleError(
                    f"{self.bundle.root}: bundle is not calibrated "
                    "(run `forcewatch calibrate` first)"
                )
            else:
                calibration = Calibration.uncalibrated(self.bundle.rate_hz)
        self.calibration = calibration
        self.L = self.bundle.L
        self.n_inputs = len(self.bundle.input_names)
        self.n_targets = len(self.bundle.target_names)
        self.n_commands = len(self.bundle.command_names)
        self.period_ns = round(1e9 / self.bundle.rate_hz)
        self._half_ns = self.period_ns // 2
        self.session = open_session(self.bundle.runtime_onnx_path)
        graph_inputs = tuple(i.name for i in self.session.get_inputs())
        if graph_inputs != self.bundle.graph_inputs:
            raise BundleError(
                f"{self.bundle.runtime_onnx_path}: graph inputs {list(graph_inputs)} are not "
                f"{list(self.bundle.graph_inputs)} named in bundle.json"
            )
        self._full_session: ort.InferenceSession | None = None
        self._integrator = AbnormalIntegrator(calibration.rule)
        self.reflex = None if calibration.reflex is None else ForceRateReflex(calibration.reflex)
        rule = calibration.reflex
        cone = rule is not None and rule.cone_threshold is not None
        rearm_s = rule.cone_rearm_s if rule is not None else None
        self._cone_rearm_ns = None if rearm_s is None else round(rearm_s * 1e9)
        if cone and tuple(self.bundle.target_names) != CONE_FORCES:
            raise BundleError(
                f"{self.bundle.root}: the reflex's friction cone reads {list(CONE_FORCES)}, "
                f"the bundle's force is {list(self.bundle.target_names)}"
            )
        self._cone_motion = cone and rule is not None and rule.cone_motion_threshold is not None
        if self._cone_motion and tuple(self.bundle.input_names[:2]) != CONE_VELOCITY:
            raise BundleError(
                f"{self.bundle.root}: the friction cone's motion part reads "
                f"{list(CONE_VELOCITY)} first, the bundle's velocity is "
                f"{list(self.bundle.input_names)}"
            )
        self.contact_loss: ContactLoss | None = None
        self._fz_index, self._cz_index = 0, -1
        self.command_names: tuple[str, ...] = self.bundle.command_names
        # Channels the rules read that the graph does not: fed as `aux` with every sample.
        self.aux_names: tuple[str, ...] = ()
        self._gate_index, self._gate_in_aux = -1, False
        if calibration.contact_loss is not None:
            self.contact_loss = ContactLoss(calibration.contact_loss)
            self._fz_index, self._cz_index = self._contact_channels()
            gate = calibration.contact_loss.gate
            if gate is not None and gate in self.command_names:
                self._gate_index = self.command_names.index(gate)
            elif gate is not None:
                self.aux_names = (gate,)
                self._gate_index, self._gate_in_aux = 0, True
        # The friction cone's centre-of-pressure part reads the torque at the tool point.
        self._cop_index = -1
        if cone and rule is not None and rule.cone_cop_threshold is not None:
            self._cop_index = len(self.aux_names)
            self.aux_names = (*self.aux_names, *CONE_TORQUES)
        self._vel = np.zeros((1, self.L, self.n_inputs), dtype=np.float32)
        self._force = np.zeros((1, self.L, self.n_targets), dtype=np.float32)
        self._cmd = np.zeros((1, self.L, self.n_commands), dtype=np.float32)
        self._feed = {"velocity": self._vel, "force": self._force}
        if self.n_commands:
            self._feed["command"] = self._cmd
        self._warm_up()
        self.reset()

    def _contact_channels(self) -> tuple[int, int]:
        """(force index, command index or -1) the contact-loss rule reads; BundleError if the
        bundle lacks a channel the rule names."""
        rule = self.calibration.contact_loss
        assert rule is not None
        targets, commands = list(self.bundle.target_names), list(self.bundle.command_names)
        if rule.force not in targets:
            raise BundleError(
                f"{self.bundle.root}: contact_loss reads {rule.force!r}, not a force of {targets}"
            )
        if rule.command is None:
            return targets.index(rule.force), -1
        if rule.command not in commands:
            raise BundleError(
                f"{self.bundle.root}: contact_loss reads command {rule.command!r}, not a "
                f"command input of the bundle ({commands})"
            )
        return targets.index(rule.force), commands.index(rule.command)

    def _warm_up(self) -> None:
        for _ in range(WARMUP_RUNS):
            try:
                self.session.run(["score"], self._feed)
            except Exception:  # a graph that fails at run time is caught on every tick too
                break

    def reset(self) -> None:
        """Forget the history and set A to 0 (start of an episode)."""
        self._integrator.reset()
        if self.reflex is not None:
            self.reflex.reset()
        if self.contact_loss is not None:
            self.contact_loss.reset()
        self.reflex_on = False
        self.contact_loss_on = False
        self._flag_ns: int | None = None  # stamp of the last sample flagged abnormal
        self._bin: int | None = None
        self._clear_sums()
        self._filled = 0
        self._last_t_ns: int | None = None
        self._refill_abnormal = False
        self.ticks = 0
        self.faults = 0
        self.last_fault = ""
        self.last_tick_ns: int | None = None  # stamp of the sample whose arrival scored
        self.last_window_ns: int | None = None  # grid time of the window's last period
        self._last = Detection(score=math.nan, abnormal_score=0.0, abnormal=False)

    def _clear_sums(self) -> None:
        """Start a new period's sums of velocity (6), force (D) and command (C) samples."""
        self._v_sum = [0.0] * self.n_inputs
        self._f_sum = [0.0] * self.n_targets
        self._c_sum = [0.0] * self.n_commands
        self._count = 0

    def _fault(self, reason: str) -> Detection:
        self.faults += 1
        self.last_fault = reason
        return Detection(math.nan, self._integrator.value, True, "fault")

    def update(
        self,
        t_ns: int,
        velocity_tool: NDArray[np.float64],
        force_tool: NDArray[np.float64],
        command: NDArray[np.float64] | None = None,
        aux: NDArray[np.float64] | Sequence[float] | None = None,
    ) -> Detection:
        """Take one sample: velocity_tool (6,) [m/s, rad/s], force_tool (D,) [N], tool frame;
        command (C,) in raw units (e.g. target_force.z [N]) when the bundle has a command input
        (missing, wrongly shaped or non-finite: a fault); ignored by a velocity-only bundle;
        aux (A,): the samples of `aux_names` (missing or non-finite when some are named: a
        fault)."""
        # Per sample in Python floats: numpy's per-call overhead on 3- and 6-vectors was most
        # of the runtime's cost per 1 kHz sample (about 45 us). The sums are the same float64
        # additions in the same order as before.
        v = _floats(velocity_tool)
        f = _floats(force_tool)
        if len(v) != self.n_inputs or len(f) != self.n_targets:
            return self._fault(
                f"sample shape ({len(v)}, {len(f)}) is not ({self.n_inputs}, {self.n_targets})"
            )
        if not (all(map(math.isfinite, v)) and all(map(math.isfinite, f))):
            return self._fault("non-finite input sample")
        c: list[float] = []
        if self.n_commands:
            if command is None:
                names = list(self.bundle.command_names)
                return self._fault(f"no command sample; the bundle needs {names}")
            c = _floats(command)
            if len(c) != self.n_commands:
                return self._fault(f"command shape ({len(c)},) is not ({self.n_commands},)")
            if not all(map(math.isfinite, c)):
                return self._fault("non-finite command sample")
        gate: float | None = None
        a: list[float] = []
        if self.aux_names:
            if aux is None:
                return self._fault(f"no aux sample; the rules need {list(self.aux_names)}")
            a = _floats(aux)
            if len(a) != len(self.aux_names) or not all(map(math.isfinite, a)):
                return self._fault(f"aux sample {a} is not {len(self.aux_names)} finite values")
        if self._gate_in_aux:
            gate = a[self._gate_index]
        elif self._gate_index >= 0:
            gate = c[self._gate_index]
        t = int(t_ns)
        if self._last_t_ns is not None:
            if t <= self._last_t_ns:
                return self._fault(f"non-increasing stamp {t} ns after {self._last_t_ns} ns")
            if t - self._last_t_ns > self.calibration.stale_periods * self.period_ns:
                # Stale data: the window would join samples across a gap, so start afresh and
                # stay abnormal until L new periods have refilled it.
                self._filled = 0
                self._bin = None
                self._clear_sums()
                self._refill_abnormal = True
                if self.reflex is not None:
                    self.reflex.reset()
                if self.contact_loss is not None:
                    self.contact_loss.reset()
                self.faults += 1
                self.last_fault = f"no sample for {(t - self._last_t_ns) / 1e6:.1f} ms"
        self._last_t_ns = t
        b = (t + self._half_ns) // self.period_ns
        if self._bin is not None and b != self._bin:
            n = self._count
            self._push(
                np.array(self._v_sum) / n,
                np.array(self._f_sum) / n,
                np.array(self._c_sum) / n,
                self._bin * self.period_ns,
                t,
            )
            self._clear_sums()
        self._bin = b
        vs, fs, cs = self._v_sum, self._f_sum, self._c_sum
        for i, x in enumerate(v):
            vs[i] += x
        for i, x in enumerate(f):
            fs[i] += x
        for i, x in enumerate(c):
            cs[i] += x
        self._count += 1
        if self.reflex is not None:
            # Armed with the learned part: only once the window is full (the first L periods
            # hold the approach and touch-down, which neither part is judged on). The friction
            # cone judges stiff wiping only: not until cone_rearm_s after the last flag.
            rearm = self._cone_rearm_ns
            stiff = rearm is None or self._flag_ns is None or t - self._flag_ns > rearm
            m = a[self._cop_index :] if self._cop_index >= 0 else None
            on = self.reflex.update(f, stiff, v if self._cone_motion else None, m)
            self.reflex_on = on and self._filled >= self.L
        if self.contact_loss is not None:
            cz = c[self._cz_index] if self._cz_index >= 0 else None
            fired = self.contact_loss.update(f[self._fz_index], cz, gate)
            self.contact_loss_on = fired and self._filled >= self.L
        det = self._last
        if self._refill_abnormal:
            det = Detection(math.nan, self._integrator.value, True, "fault")
        elif (self.reflex_on or self.contact_loss_on) and not det.abnormal:
            # A force spike says something pushes; the contact-loss rule alone says nothing does.
            trigger: Trigger = "reflex" if self.reflex_on else "contact_loss"
            det = Detection(det.score, det.abnormal_score, True, trigger)
        if det.abnormal:
            self._flag_ns = t
        return det

    def _push(
        self,
        v_mean: NDArray[np.float64],
        f_mean: NDArray[np.float64],
        c_mean: NDArray[np.float64],
        grid_ns: int,
        now_ns: int,
    ) -> None:
        """Append one period's averages (velocity (6,), force (D,), command (C,), grid time
        grid_ns) and score the window when full."""
        self._vel[0, :-1] = self._vel[0, 1:]
        self._force[0, :-1] = self._force[0, 1:]
        self._vel[0, -1] = v_mean
        self._force[0, -1] = f_mean
        if self.n_commands:
            self._cmd[0, :-1] = self._cmd[0, 1:]
            self._cmd[0, -1] = c_mean
        self._filled = min(self._filled + 1, self.L)
        if self._filled < self.L:
            return
        self._refill_abnormal = False
        self.ticks += 1
        self.last_tick_ns = now_ns
        self.last_window_ns = grid_ns
        try:
            score = float(self.session.run(["score"], self._feed)[0][0])
        except Exception as exc:  # any runtime failure is abnormal, never a crash
            self._last = self._fault(f"ONNX Runtime error: {str(exc).strip()[:200]}")
            return
        if not math.isfinite(score):
            self._last = self._fault("non-finite score")
            return
        a = self._integrator.step(score)
        abnormal = a >= self.calibration.threshold
        self._last = Detection(score, a, abnormal, "learned" if abnormal else "")

    def score_windows(
        self,
        velocity: NDArray[Any],
        force: NDArray[Any],
        command: NDArray[Any] | None = None,
        batch: int = 512,
    ) -> dict[str, NDArray[np.float32]]:
        """All outputs for windows velocity (W, L, 6), force (W, L, D) and, for a bundle with a
        command input, command (W, L, C), in raw units, batched (BundleError if it is missing)."""
        if self.n_commands:
            expected = (velocity.shape[0], self.L, self.n_commands)
            if command is None or tuple(command.shape) != expected:
                got = None if command is None else tuple(command.shape)
                raise BundleError(
                    f"{self.bundle.root}: the bundle needs command windows {expected} "
                    f"({list(self.bundle.command_names)}), got {got}"
                )
        if self._full_session is None:
            self._full_session = open_session(self.bundle.onnx_path)
        session = self._full_session
        names = [o.name for o in session.get_outputs()]
        outs: dict[str, list[NDArray[np.float32]]] = {n: [] for n in names}
        if velocity.shape[0] == 0:
            return {n: np.zeros((0,), np.float32) for n in names}
        for i in range(0, velocity.shape[0], batch):
            feed = {
                "velocity": np.ascontiguousarray(velocity[i : i + batch], dtype=np.float32),
                "force": np.ascontiguousarray(force[i : i + batch], dtype=np.float32),
            }
            if self.n_commands and command is not None:
                feed["command"] = np.ascontiguousarray(command[i : i + batch], dtype=np.float32)
            res = session.run(names, feed)
            for n, r in zip(names, res, strict=True):
                outs[n].append(np.asarray(r))
        return {n: np.concatenate(v) for n, v in outs.items()}
