"""Plot episodes from their MCAP files: normal force vs target, stiffness scale and mode.

The files are read with mcap's non-seeking reader (the seeking reader of mcap 1.6.0 raises
KeyError on some valid files) and the ROS2 messages decoded with mcap_ros2's decoder.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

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
    """Read the plotted channels of one episode MCAP (SimError if a topic is missing)."""
    from mcap.reader import NonSeekingReader
    from mcap_ros2.decoder import DecoderFactory

    if not path.is_file():
        raise SimError(f"{path}: no such episode file")
    factory = DecoderFactory()
    t_w: list[int] = []
    forces: list[tuple[float, float, float]] = []
    t_s: list[int] = []
    state: list[tuple[float, float, float]] = []
    events: list[tuple[str, float, float]] = []
    decoders: dict[int, Any] = {}
    with path.open("rb") as f:
        reader = NonSeekingReader(f)
        for schema, channel, message in reader.iter_messages(
            topics=[WRENCH_TOPIC, STATE_TOPIC, EVENTS_TOPIC]
        ):
            if channel.topic == WRENCH_TOPIC:
                dec = decoders.get(channel.id)
                if dec is None:
                    dec = factory.decoder_for(channel.message_encoding, schema)
                    if dec is None:
                        raise SimError(
                            f"{path}: cannot decode {WRENCH_TOPIC} ({channel.message_encoding})"
                        )
                    decoders[channel.id] = dec
                msg = dec(message.data)
                t_w.append(message.log_time)
                fw = msg.wrench.force
                forces.append((fw.x, fw.y, fw.z))
            elif channel.topic == STATE_TOPIC:
                st = json.loads(message.data)
                t_s.append(int(st["t_ns"]))
                state.append(
                    (
                        float(st.get("target_force", np.nan)),
                        float(st.get("stiffness_scale", 1.0)),
                        float(st.get("mode", 0)),
                    )
                )
            else:
                ev = json.loads(message.data)
                events.append((str(ev["kind"]), ev["start_ns"] / 1e9, ev["end_ns"] / 1e9))
    with path.open("rb") as f:
        metadata: dict[str, str] = {}
        for record in NonSeekingReader(f).iter_metadata():
            if record.name == "episode":
                metadata = dict(record.metadata)
    if not t_w:
        raise SimError(f"{path}: topic {WRENCH_TOPIC} has no messages")
    if not t_s:
        raise SimError(f"{path}: topic {STATE_TOPIC} has no messages")
    st_arr = np.asarray(state, dtype=np.float64)
    return EpisodeSeries(
        name=path.stem,
        t_wrench=np.asarray(t_w, dtype=np.float64) / 1e9,
        force=np.asarray(forces, dtype=np.float64),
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
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp{os.getpid()}.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(out)
    return out
