"""The compiled controller step (`sim_collect.control_step`) computes what its source says."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.schema import Mode
from sim_collect import control_step
from sim_collect.controller import ControllerConfig, control_parameters
from sim_collect.limit_detector import ForceLimitDetector
from sim_collect.runner import EpisodeSim
from sim_collect.scenarios import make_scenario

# Closed loop with the limit detector: NORMAL, ADAPTIVE (set-point yield, speed brake) and
# RECOVERY (set-point return, growing gains) all run.
_EPISODES = (("blocking", 3), ("dragging", 2))

_SCRIPT = """
import sys
import numpy as np
sys.path.insert(0, {root!r})
from tests.sim.test_control_step import closed_loop_logs
np.save({out!r}, closed_loop_logs())
"""


def closed_loop_logs() -> NDArray[np.float64]:
    """(steps, columns) the logs of `_EPISODES` (4 s each), one after the other; the mode is
    column 0, the others follow in name order."""
    logs = []
    for name, seed in _EPISODES:
        ep = EpisodeSim(make_scenario(name, seed, 4.0)).run(ForceLimitDetector())
        names = ["mode", *sorted(set(ep.columns) - {"mode"})]
        logs.append(np.stack([ep.columns[c] for c in names], axis=1))
    return np.concatenate(logs)


def test_compiled_step_equals_the_same_code_run_as_python(tmp_path: Path) -> None:
    """numba infers the types of every variable; a float taken for an int (or a branch typed
    apart) would change the law silently. The same episodes with NUMBA_DISABLE_JIT=1 (the
    source run by the interpreter, in a child process: the flag is read at import) must give
    the compiled run's log bit for bit."""
    compiled = closed_loop_logs()
    out = tmp_path / "python.npy"
    root = str(Path(__file__).resolve().parents[2])
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    subprocess.run(
        [sys.executable, "-c", _SCRIPT.format(root=root, out=str(out))],
        check=True,
        env=env,
        timeout=300,
    )
    interpreted = np.load(out)
    assert interpreted.shape == compiled.shape
    modes = set(np.unique(compiled[:, 0]).tolist())
    assert modes == {float(m) for m in Mode}, modes  # NORMAL, ADAPTIVE and RECOVERY all ran
    assert np.array_equal(interpreted, compiled, equal_nan=True)


def _indices(prefix: str) -> list[tuple[str, int]]:
    return [
        (name, value)
        for name, value in vars(control_step).items()
        if name.startswith(prefix) and name != f"{prefix}SIZE" and isinstance(value, int)
    ]


def test_every_parameter_is_set_and_indices_do_not_overlap() -> None:
    """Each P_* index is one parameter, all P_SIZE are set from the config (a forgotten one
    would silently be read as NaN, here caught); S_* fields tile the state without overlap."""
    p_names = _indices("P_")
    assert sorted(v for _, v in p_names) == list(range(control_step.P_SIZE))
    p = control_parameters(ControllerConfig(), weight_z=-1.0, tool_com_z=0.02, ft_to_tool=0.05)
    assert p.shape == (control_step.P_SIZE,) and np.isfinite(p).all()
    widths = {"S_WRENCH": 6, "S_OFFSET": 3, "S_R_INT": 3, "S_T_INT": 2, "S_N_HAT": 3}
    widths |= {"S_QUAT_D": 4, "S_DEV": 3, "S_Q_SP": 4, "S_Z_START": 3}
    cells = [v + k for name, v in _indices("S_") for k in range(widths.get(name, 1))]
    assert sorted(cells) == list(range(control_step.S_SIZE))
