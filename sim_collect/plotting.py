"""Plot episodes from their MCAP files: normal force vs target, stiffness scale and mode.

The files are read with mcap's non-seeking reader (the seeking reader of mcap 1.6.0 raises
KeyError on some valid files) and the ROS2 messages decoded with mcap_ros2's decoder.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from forcewatch.base.files import AtomicFile
from pipeline.schema import Mode
from sim_collect.errors import SimError

WRENCH_TOPIC = "/ft_sensor/wrench"
STATE_TOPIC = "/controller/state"
EVENTS_TOPIC = "/scenario/events"


@dataclass
class EpisodeSeries:
    """What the plot shows of one episode.

    t_wrench (N,) [s], force (N, 3) [N] tool frame; t_state (M,) [s], target (M,) [N],
    stiffness (M,) [1], mode (M,) Mode codes; events as (kind, start_s, end_s).
    """

    name: str
    t_wrench: NDArray[np.float64]
    force: NDArray[np.float64]
    t_state: NDArray[np.float64]
    target: NDArray[np.float64]
    stiffness: NDArray[np.float64]
    mode: NDArray[np.float64]
    events: list[tuple[str, float, float]] = field(default_factory=list)
    metadata: dict[str, str] = field(default_factory=dict)


def read_series(path: Path) -> EpisodeSeries:
    """Read the plotted channels of one episode MCAP with the pipeline's reader.

    Bad files (missing, empty, truncated, lacking a topic) raise the reader's one-line
    ReaderError; a topic without messages raises SimError.
    """
    from pipeline.readers import open_log

    reader = open_log(path)
    t_parts: list[NDArray[np.int64]] = []
    f_parts: list[NDArray[np.float64]] = []
    fields = ["wrench.force.x", "wrench.force.y", "wrench.force.z"]
    for chunk in reader.read_fields(WRENCH_TOPIC, fields, stamp="log"):
        t_parts.append(chunk.t_ns)
        f_parts.append(chunk.values)
    t_s: list[int] = []
    state: list[tuple[float, float, float]] = []
    for _, st in reader.read_json(STATE_TOPIC):
        t_s.append(int(str(st["t_ns"])))
        state.append(
            (
                float(str(st.get("target_force", "nan"))),
                float(str(st.get("stiffness_scale", 1.0))),
                float(str(st.get("mode", 0))),
            )
        )
    events: list[tuple[str, float, float]] = []
    if EVENTS_TOPIC in reader.topics():
        for _, ev in reader.read_json(EVENTS_TOPIC):
            start, end = int(str(ev["start_ns"])), int(str(ev["end_ns"]))
            events.append((str(ev["kind"]), start / 1e9, end / 1e9))
    metadata = dict(reader.metadata().get("episode", {}))
    if not t_parts or sum(len(t) for t in t_parts) == 0:
        raise SimError(f"{path}: topic {WRENCH_TOPIC} has no messages")
    if not t_s:
        raise SimError(f"{path}: topic {STATE_TOPIC} has no messages")
    t_w = np.concatenate(t_parts)
    forces = np.concatenate(f_parts)
    st_arr = np.asarray(state, dtype=np.float64)
    return EpisodeSeries(
        name=path.stem,
        t_wrench=t_w.astype(np.float64) / 1e9,
        force=forces,
        t_state=np.asarray(t_s, dtype=np.float64) / 1e9,
        target=st_arr[:, 0],
        stiffness=st_arr[:, 1],
        mode=st_arr[:, 2],
        events=events,
        metadata=metadata,
    )


def plot_episodes(series: list[EpisodeSeries], out: Path) -> Path:
    """One column per episode: force.z and |force.xy| vs target (events shaded), stiffness
    scale, mode. Written as PNG (temporary name, then rename)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(series)
    fig, axes = plt.subplots(
        3,
        n,
        figsize=(6.0 * n, 7.0),
        sharex="col",
        squeeze=False,
        gridspec_kw={"height_ratios": [3, 1, 1]},
    )
    for j, s in enumerate(series):
        ax_f, ax_k, ax_m = axes[0, j], axes[1, j], axes[2, j]
        ax_f.plot(s.t_wrench, s.force[:, 2], lw=0.8, label="force.z (tool)")
        lateral = np.hypot(s.force[:, 0], s.force[:, 1])
        ax_f.plot(s.t_wrench, lateral, lw=0.6, color="tab:orange", alpha=0.7, label="|force.xy|")
        ax_f.plot(s.t_state, s.target, lw=1.0, ls="--", color="k", label="target")
        for kind, t0, t1 in s.events:
            for ax in (ax_f, ax_k, ax_m):
                ax.axvspan(t0, t1, color="tab:red", alpha=0.15)
            ax_f.text(t0, ax_f.get_ylim()[1], kind, va="top", fontsize=8, color="tab:red")
        title = s.name
        surface = s.metadata.get("surface")
        if surface:
            title += f" (surface {surface})"
        ax_f.set_title(title)
        ax_f.set_ylabel("normal force [N]")
        ax_f.legend(loc="lower right", fontsize=8)
        ax_k.plot(s.t_state, s.stiffness, color="tab:green", lw=1.0)
        ax_k.set_ylim(-0.05, 1.1)
        ax_k.set_ylabel("stiffness K/K_max")
        ax_m.step(s.t_state, s.mode, where="post", color="tab:purple", lw=1.0)
        ax_m.set_yticks([int(m) for m in Mode], [m.name for m in Mode], fontsize=7)
        ax_m.set_ylabel("mode")
        ax_m.set_xlabel("time [s]")
    fig.tight_layout()
    try:
        with AtomicFile(out, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)
    return out
