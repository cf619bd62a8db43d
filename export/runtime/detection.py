"""The detector interface the reference controller consumes (velocity, force and the commanded
target force in, flag out).

`export.runtime.detector` implements it with an ONNX bundle; the controller with `detector=None`
keeps
high stiffness, which is how training data are collected.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray

# What made a sample abnormal ("" when it is not): the integrated learned score, the
# force-rate reflex, the contact-loss rule, or a fault (bad input, stale data, a failing graph).
Trigger = Literal["", "learned", "reflex", "contact_loss", "fault"]


@dataclass(frozen=True)
class Detection:
    """One detector output.

    score: log p(force window | velocity window) of the latest window (nan before the first).
    abnormal_score: the integrated shortfall of the score (see export.runtime.detector); 0 when
    normal.
    abnormal: True when the controller must go soft (also on NaN input, errors, stale data).
    trigger: which part made it abnormal (`Trigger`; "" when normal or not told). The
    controller keeps its movement primitive running when the contact-loss rule alone put it
    into ADAPTIVE (`ControllerConfig.contact_loss_pace`): nothing pushes on the tool then.
    """

    score: float
    abnormal_score: float
    abnormal: bool
    trigger: Trigger = ""


class Detector(Protocol):
    """Fed every controller sample (1 kHz); decimates to its own rate internally."""

    def reset(self) -> None:
        """Forget the history (start of an episode)."""

    def update(
        self,
        t_ns: int,
        velocity_tool: NDArray[np.float64],
        force_tool: NDArray[np.float64],
        command: NDArray[np.float64] | None = None,
        aux: Sequence[float] | None = None,
    ) -> Detection:
        """Take one sample: velocity_tool (6,) [m/s, rad/s], force_tool (D,) [N], tool frame;
        command (C,): what the controller commands for this tick (its target force.z [N], as a
        (1,) array), for detectors conditioned on it; None when unknown; aux (A,): the
        controller signals a detector names in an `aux_names` attribute (e.g.
        height_over_path [m]), None when it names none."""
        ...
