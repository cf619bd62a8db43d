"""Did a closed-loop episode get stuck? The mode record against the ground-truth events.

After an abnormal event ends, a controller that works goes ADAPTIVE -> RECOVERY -> NORMAL within
about 1 / beta seconds (the RECOVERY ramp from zero gains back to k_max). An episode is *stuck*
when, more than `grace_s` after the last abnormal event ended, the controller is still (or again)
out of NORMAL: its final mode is not NORMAL, or it left NORMAL later than event end + grace.
Episodes that end less than `grace_s` after their event cannot be judged and are never stuck.
An episode without abnormal events is stuck when the controller left NORMAL at all (compliant
without a disturbance: normal work the mixture does not know yet, such as a friction change).
The event's end is its physical end (`released_ns`) when the simulator recorded one.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from pipeline.episode import EpisodeLog
from pipeline.schema import Mode, is_abnormal_event

GRACE_MARGIN_S = 1.0  # s added to the RECOVERY ramp time 1 / beta
DEFAULT_BETA = 0.4  # 1/s, export.runtime.gain_law.GainLaw's default


def beta_of(episode: EpisodeLog) -> float:
    """The RECOVERY rate beta [1/s] the episode's controller ran with (metadata "gains")."""
    gains = episode.metadata.get("gains")
    law = gains.get("gain_law") if isinstance(gains, dict) else None
    beta = law.get("beta") if isinstance(law, dict) else None
    return float(beta) if isinstance(beta, int | float) and beta > 0 else DEFAULT_BETA


def default_grace_s(episode: EpisodeLog) -> float:
    """Time allowed after the event for RECOVERY to finish: 1 / beta + GRACE_MARGIN_S [s]."""
    return 1.0 / beta_of(episode) + GRACE_MARGIN_S


def judge_stuck(episode: EpisodeLog, grace_s: float | None = None) -> dict[str, Any]:
    """Stuck verdict and its numbers (times in s from the episode start).

    Keys: stuck, judgeable, reason, grace_s, event_end_s, final_mode, last_non_normal_s,
    non_normal_after_grace_s (time spent out of NORMAL after event end + grace), settle_s
    (last time out of NORMAL minus event end; None when never out of NORMAL after the event).
    """
    grace = default_grace_s(episode) if grace_s is None else float(grace_s)
    t0 = int(episode.t_ns[0])
    t_s = (episode.t_ns - t0) / 1e9
    duration = float(t_s[-1])
    mode = episode.columns["mode"].astype(np.int64)
    final_mode = Mode(int(mode[-1])).name
    out_of_normal = mode != Mode.NORMAL
    last_non_normal = float(t_s[np.flatnonzero(out_of_normal)[-1]]) if out_of_normal.any() else None
    events = [e for e in episode.events if is_abnormal_event(e.kind)]
    verdict: dict[str, Any] = {
        "stuck": False,
        "judgeable": False,
        "grace_s": grace,
        "event_end_s": None,
        "final_mode": final_mode,
        "last_non_normal_s": last_non_normal,
        "non_normal_after_grace_s": None,
        "settle_s": None,
    }
    if not events:
        # Compliant without a disturbance: the model did not know this normal work (a changed
        # task parameter, e.g. friction): the data for another member.
        verdict["judgeable"] = True
        entered = np.flatnonzero(out_of_normal)
        if entered.size:
            verdict["stuck"] = True
            verdict["non_normal_after_grace_s"] = float(entered.size) * _dt(t_s)
            verdict["reason"] = (
                f"out of NORMAL at {float(t_s[entered[0]]):.2f} s without an abnormal event "
                f"({verdict['non_normal_after_grace_s']:.2f} s in all)"
            )
        else:
            verdict["reason"] = "no abnormal event, NORMAL throughout"
        return verdict
    # The disturbance's physical end (released_ns) when the simulator recorded it.
    end = max((max(e.end_ns, e.released_ns or 0) - t0) / 1e9 for e in events)
    verdict["event_end_s"] = end
    after = t_s > end
    if (out_of_normal & after).any():
        verdict["settle_s"] = float(t_s[np.flatnonzero(out_of_normal & after)[-1]]) - end
    if duration - end < grace:
        verdict["reason"] = (
            f"episode ends {duration - end:.2f} s after the event, less than the grace "
            f"{grace:.2f} s"
        )
        return verdict
    late = t_s > end + grace
    stuck_time = float(np.count_nonzero(out_of_normal & late)) * _dt(t_s)
    verdict["judgeable"] = True
    verdict["non_normal_after_grace_s"] = stuck_time
    if final_mode != Mode.NORMAL.name:
        verdict["stuck"] = True
        verdict["reason"] = (
            f"final mode {final_mode}, {duration - end:.2f} s after the event ended "
            f"(grace {grace:.2f} s)"
        )
    elif stuck_time > 0.0:
        verdict["stuck"] = True
        verdict["reason"] = (
            f"out of NORMAL {stuck_time:.2f} s later than {grace:.2f} s after the event ended"
        )
    else:
        verdict["reason"] = f"NORMAL from {grace:.2f} s after the event ended to the end"
    return verdict


def _dt(t_s: NDArray[np.float64]) -> float:
    """The median sample period [s] of stamps t_s (N,)."""
    return float(np.median(np.diff(t_s))) if t_s.size > 1 else 0.0
