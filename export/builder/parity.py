"""Parity of the exported files against PyTorch: scores on batches 1, 2, 8 and decisions.

ONNX Runtime and TorchScript must give the PyTorch score within atol + rtol |score| (nats) on
batches 1, 2 and 8 and on every window of a validation set, and the same above/below-threshold
decision on every validation window (at the 1 % and 50 % quantiles of PyTorch's scores, which
put many windows near the threshold) except numerical ties: windows whose PyTorch score is within
that tolerance of the threshold are counted and reported, as float rounding alone may put them on
either side. rtol (a few float32 ulps) is there for scores of hundreds of nats, whose float32
resolution alone is about 1e-5 |score|/100. A graph with a `command` input is fed the same
command windows as the PyTorch scorer.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

from export.builder.torchscript_export import load_torchscript
from export.errors import ExportError
from export.runtime.detector import open_session

BATCHES = (1, 2, 8)
ATOL = 1e-4  # nat
RTOL = 2e-6  # of |score|: 17 to 34 float32 ulps
DECISION_QUANTILES = (0.01, 0.5)


def _torch_scores(
    module: nn.Module | torch.jit.ScriptModule,
    velocity: NDArray[np.float32],
    force: NDArray[np.float32],
    command: NDArray[np.float32] | None = None,
    batch: int = 512,
) -> NDArray[np.float64]:
    out = []
    with torch.no_grad():
        for i in range(0, velocity.shape[0], batch):
            args = [
                torch.from_numpy(np.ascontiguousarray(a[i : i + batch]))
                for a in (velocity, force, command)
                if a is not None
            ]
            res = module(*args)
            out.append(res[0].double().numpy())
    return np.concatenate(out) if out else np.zeros(0)


def _ort_scores(
    session: Any,
    velocity: NDArray[np.float32],
    force: NDArray[np.float32],
    command: NDArray[np.float32] | None = None,
    batch: int = 512,
) -> NDArray[np.float64]:
    out = []
    for i in range(0, velocity.shape[0], batch):
        feed = {
            "velocity": np.ascontiguousarray(velocity[i : i + batch]),
            "force": np.ascontiguousarray(force[i : i + batch]),
        }
        if command is not None:
            feed["command"] = np.ascontiguousarray(command[i : i + batch])
        res = session.run(["score"], feed)
        out.append(np.asarray(res[0], dtype=np.float64))
    return np.concatenate(out) if out else np.zeros(0)


Scorer = Callable[
    [NDArray[np.float32], NDArray[np.float32], NDArray[np.float32] | None], NDArray[np.float64]
]


def scorers_of(onnx_paths: Sequence[Path], torchscript_path: Path) -> dict[str, Scorer]:
    """Score functions (W, L, 6), (W, L, D), command (W, L, C) or None -> (W,) of each exported
    file, keyed by file name."""
    out: dict[str, Scorer] = {}
    for path in onnx_paths:
        out[path.name] = functools.partial(_ort_scores, open_session(path))
    script = load_torchscript(torchscript_path)
    out[torchscript_path.name] = functools.partial(_torch_scores, script)
    return out


def check_parity(
    scorer: nn.Module,
    onnx_paths: Sequence[Path],
    torchscript_path: Path,
    velocity: NDArray[np.float32],
    force: NDArray[np.float32],
    command: NDArray[np.float32] | None = None,
    *,
    atol: float = ATOL,
    rtol: float = RTOL,
) -> dict[str, Any]:
    """Compare each exported file with `scorer` on windows velocity (W, L, 6), force (W, L, D)
    and, for a graph with a `command` input, command (W, L, C) [raw units].

    Needs W >= 8. Returns the figures for bundle.json; raises ExportError on any violation.
    """
    velocity = np.ascontiguousarray(velocity, dtype=np.float32)
    force = np.ascontiguousarray(force, dtype=np.float32)
    if command is not None:
        command = np.ascontiguousarray(command, dtype=np.float32)
        if command.shape[:2] != velocity.shape[:2]:
            raise ExportError(
                f"parity: command windows {command.shape} do not match velocity {velocity.shape}"
            )
    if velocity.shape[0] < max(BATCHES):
        raise ExportError(f"parity needs at least {max(BATCHES)} windows, got {velocity.shape[0]}")
    scorer.eval()
    ref_all = _torch_scores(scorer, velocity, force, command)
    tol_all = atol + rtol * np.abs(ref_all)
    report: dict[str, Any] = {
        "atol": atol,
        "rtol": rtol,
        "validation_windows": int(ref_all.shape[0]),
        "files": {},
    }
    for name, fn in scorers_of(onnx_paths, torchscript_path).items():
        entry: dict[str, Any] = {"batches": {}}
        for b in BATCHES:
            got = fn(velocity[:b], force[:b], None if command is None else command[:b])
            if got.shape != (b,):
                raise ExportError(f"{name}: batch {b} gave a score of shape {got.shape}")
            err = np.abs(got - ref_all[:b])
            diff = float(err.max())
            entry["batches"][str(b)] = {"max_abs_diff": diff}
            if not np.all(err <= tol_all[:b]):
                worst = int(np.argmax(err - tol_all[:b]))
                raise ExportError(
                    f"{name}: score parity failed on batch {b} ({err[worst]:.3g} nats > "
                    f"{tol_all[worst]:.3g} = atol {atol} + rtol {rtol} |score|)"
                )
        got_all = fn(velocity, force, command)
        err_all = np.abs(got_all - ref_all)
        entry["validation_max_abs_diff"] = float(err_all.max())
        entry["validation_max_rel_diff"] = float(np.max(err_all / np.maximum(np.abs(ref_all), 1.0)))
        if not np.all(err_all <= tol_all):
            bad = int(np.sum(err_all > tol_all))
            raise ExportError(
                f"{name}: score parity failed on {bad} of {ref_all.shape[0]} validation windows "
                f"(max {err_all.max():.3g} nats; tolerance atol {atol} + rtol {rtol} |score|)"
            )
        entry["decisions"] = []
        for q in DECISION_QUANTILES:
            thr = float(np.quantile(ref_all, q))
            # Windows within the tolerance of the threshold are numerical ties: their decision
            # may flip with float rounding, so they are counted, not required to agree.
            clear = np.abs(ref_all - thr) > tol_all
            flips = (got_all < thr) != (ref_all < thr)
            mismatches = int(np.sum(flips & clear))
            entry["decisions"].append(
                {
                    "quantile": q,
                    "threshold": thr,
                    "mismatches": mismatches,
                    "ties_within_atol": int(np.sum(~clear)),
                    "tie_flips": int(np.sum(flips & ~clear)),
                }
            )
            if mismatches:
                raise ExportError(
                    f"{name}: decisions at threshold {thr:.3f} differ from "
                    f"PyTorch on {mismatches} of {ref_all.shape[0]} windows"
                )
        report["files"][name] = entry
    return report
