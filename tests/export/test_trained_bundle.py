"""Smoke test of the whole chain on a really trained model: a tiny Bi-GRU MDN member trained
for 2 epochs on synthetic windows, exported to a bundle, calibrated on normal episodes and run
sample by sample through DetectorRuntime on a held-out episode with a gross disturbance.

The model is weak (a few hundred optimiser steps), so the checks are the ones any working
chain passes and a broken one (untrained weights, unnormalised inputs, a mis-wired graph, a
runtime feeding the wrong history) fails: finite scores, quiet on normal data, a 100-sigma
force step flagged within a few ticks.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from export.builder.build import export_bundle
from export.calibration.calibrate import CalibrationSettings, choose_calibration, score_episode
from export.runtime.detector import DetectorRuntime
from pipeline.schema import FORCE_NAMES, VELOCITY_NAMES
from training.config import config_from_dict
from training.synthetic import NOISE_STD, synthetic_episode, write_synthetic_dataset
from training.train_run import train_new_mixture

torch.set_num_threads(1)
RATE = 100.0
TINY: dict[str, dict[str, Any]] = {
    "model": {"hidden_size": 8, "num_components": 2},
    "data": {"batch_size": 64},
    "optim": {"lr": 0.02},
    "trainer": {"max_epochs": 2, "progress_bar": "none", "torch_threads": 1, "patience": 2},
}
ONSET = 500  # sample (10 ms each) of the disturbance in the held-out episode
STEP_N = 30.0  # force.z step [N]: 100 times the noise std of the synthetic force.z


@pytest.fixture(scope="module")
def trained_bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("trained")
    data = write_synthetic_dataset(root / "ds", 2000, 400, episode_samples=1000)
    report = train_new_mixture(config_from_dict(TINY), data, root / "models")
    assert report is not None
    export_bundle(root / "models" / "mixture.json", root / "bundle", data_dir=data)
    return root / "bundle"


def test_trained_member_runs_in_the_runtime_and_flags_a_force_step(trained_bundle: Path) -> None:
    period_ns = round(1e9 / RATE)
    # Calibration on held-out normal episodes, scored by the runtime like `forcewatch calibrate`.
    probe = DetectorRuntime(trained_bundle, require_calibration=False)
    normal = [
        score_episode(probe, synthetic_episode(800, 700 + s, RATE), f"normal_{s}") for s in range(4)
    ]
    for ep in normal:
        assert ep.score.size > 0 and not ep.fault.any()
        assert np.all(np.isfinite(ep.score))
    cal = choose_calibration(normal, RATE, CalibrationSettings(margin=0.5))
    rt = DetectorRuntime(trained_bundle, calibration=cal)

    held = synthetic_episode(800, 900, RATE)
    force = held.stack(list(FORCE_NAMES))
    vel = held.stack(list(VELOCITY_NAMES))
    force[ONSET : ONSET + 20, 2] += STEP_N  # 200 ms
    flags, scores = [], []
    for i in range(force.shape[0]):
        det = rt.update(i * period_ns, vel[i], force[i])
        flags.append(det.abnormal)
        scores.append(det.score)
    assert rt.faults == 0 and rt.ticks > 0
    L = rt.L
    # Scores exist (and are finite) once the first window is full.
    assert all(math.isfinite(s) for s in scores[L:])
    assert not any(flags[:ONSET])  # quiet on the normal part
    assert not any(flags[ONSET + 100 :])  # and quiet again 0.8 s after the step ended
    onset = flags.index(True) if True in flags else None
    assert onset is not None and ONSET <= onset <= ONSET + 5, onset
    # The step scores far below anything normal: the model learned the force's spread.
    normal_min = min(float(e.score.min()) for e in normal)
    stepped = min(scores[ONSET + 1 : ONSET + 20])
    per_step_nat = (STEP_N / float(NOISE_STD[2])) ** 2 / 2  # nat of one step at the true std
    assert stepped < normal_min - 0.01 * per_step_nat, (stepped, normal_min)
