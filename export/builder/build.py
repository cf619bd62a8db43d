"""Build a detector bundle from mixture.json: ONNX + TorchScript + parity + bundle.json.

Every file holds the fused mixture (`export.builder.fused`): one GRU per layer and one density for
all
members. Parity compares each file with the per-member PyTorch `MixtureScorer`, so it checks
the fusion and the export together.

The bundle is assembled in a temporary sibling folder and renamed into place, so an interrupted
export never leaves a bundle that looks complete; an existing bundle (and its calibration, which
no longer fits the new graph) is replaced.
"""

from __future__ import annotations

import json
import platform
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import onnxruntime
import torch
from numpy.typing import NDArray

import forcewatch
from export.builder.fused import FusedMixtureScorer, FusedScoreOnly, GruLayout, describe, gru_groups
from export.builder.onnx_export import export_onnx, extract_score_graph
from export.builder.parity import check_parity
from export.builder.scorer import ScorerSpec, load_scorer
from export.builder.torchscript_export import export_torchscript
from export.errors import ExportError
from export.runtime.bundle import (
    BUNDLE_FILE,
    FORMAT_VERSION,
    ONNX_FILE,
    SCORE_ONNX_FILE,
    SCORE_OUTPUT_NAMES,
    TORCHSCRIPT_FILE,
    atomic_write_json,
    sha256_file,
)
from forcewatch.base.files import replace_dir, staging_dir
from pipeline.errors import DatasetError
from pipeline.window_dataset import WindowDataset

MAX_PARITY_WINDOWS = 50_000  # the whole val split of `make all` (a few thousand windows)
VALIDATION_SPLITS = ("val", "test", "train")


def validation_windows(
    data_dir: Path, limit: int = MAX_PARITY_WINDOWS, command_names: Sequence[str] = ()
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32] | None, str]:
    """Up to `limit` windows (evenly spaced) of the dataset's val split (else test, train):
    (velocity (W, L, 6), force (W, L, D), command (W, L, C) or None when command_names is
    empty, description). DatasetError when the dataset lacks the command channels."""
    ds = WindowDataset.open(data_dir)
    if command_names and ds.command_names != tuple(command_names):
        raise DatasetError(
            f"{data_dir}: the mixture is conditioned on command {list(command_names)}, "
            f"the dataset has command {list(ds.command_names)}"
        )
    for name in VALIDATION_SPLITS:
        if name in ds.split_names:
            split = ds.split(name)
            if len(split) >= 8:
                idx = np.unique(
                    np.linspace(0, len(split) - 1, min(limit, len(split))).astype(np.int64)
                )
                v, f = split.batch(idx)
                c = split.command_batch(idx) if command_names else None
                whole = "all" if idx.size == len(split) else f"{idx.size} evenly spaced of"
                return v, f, c, f"{data_dir}:{name} ({whole} {len(split)} windows)"
    raise DatasetError(f"{data_dir}: no split with at least 8 windows for the parity check")


def _dataset_of(spec: ScorerSpec, data_dir: Path | None) -> Path | None:
    if data_dir is not None:
        return data_dir
    path = spec.members[0]["data"].get("path")
    return Path(str(path)) if path and (Path(str(path)) / "info.json").is_file() else None


def bundle_manifest(
    spec: ScorerSpec,
    mixture_path: Path,
    facts: dict[str, Any],
    parity: dict[str, Any],
    files: dict[str, str],
    score_steps: int | None = None,
) -> dict[str, Any]:
    """The bundle.json object (DESIGN.md contract 5); `inputs.command` only with a command."""
    L, C, D, M = spec.L, len(spec.input_names), len(spec.target_names), len(spec.members)
    inputs: dict[str, Any] = {
        "velocity": {
            "shape": ["B", L, C],
            "dtype": "float32",
            "frame": "tool",
            "channels": spec.channels(spec.input_names),
        },
        "force": {
            "shape": ["B", L, D],
            "dtype": "float32",
            "frame": "tool",
            "channels": spec.channels(spec.target_names),
        },
    }
    if spec.command_names:
        inputs["command"] = {
            "shape": ["B", L, len(spec.command_names)],
            "dtype": "float32",
            "frame": "tool",
            "description": "conditioning input known ahead of the force (raw units)",
            "channels": spec.channels(spec.command_names),
        }
    return {
        "format": "forcewatch-detector-bundle",
        "format_version": FORMAT_VERSION,
        "L": L,
        "rate_hz": spec.rate_hz,
        "inputs": inputs,
        "outputs": {
            "score": {
                "shape": ["B"],
                "unit": "nat",
                "description": "log p(force window | velocity window), raw units, "
                "sum rule over members",
                "steps": spec.L if score_steps is None else score_steps,
                "rule": "sum over the newest `steps` steps of the window of log p(force_t)",
            },
            "member_scores": {
                "shape": ["B", M],
                "unit": "nat",
                "description": "log p_m of the force window per member",
            },
            "mean": {"shape": ["B", L, D], "unit": "N", "description": "predicted force mean"},
            "std": {"shape": ["B", L, D], "unit": "N", "description": "predicted force std"},
        },
        "members": list(spec.members),
        "mixture": {"path": str(mixture_path), "sha256": sha256_file(mixture_path)},
        "export": facts,
        "parity": parity,
        "versions": {
            "forcewatch": forcewatch.__version__,
            "torch": torch.__version__,
            "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__,
            "python": platform.python_version(),
        },
        "runtime_graph": SCORE_ONNX_FILE,
        "files": files,
    }


EXPORT_STEPS: tuple[str, ...] = (
    "load mixture and validation windows",
    f"export {ONNX_FILE}",
    f"export {SCORE_ONNX_FILE}",
    f"export {TORCHSCRIPT_FILE}",
    "parity checks",
    f"write {BUNDLE_FILE}",
)
"""The stages of export_bundle, in order, as passed to its `on_step`."""


def export_bundle(
    mixture_path: Path | str,
    out_dir: Path | str,
    *,
    data_dir: Path | str | None = None,
    score_steps: int | None = None,
    gru: GruLayout = "per_member",
    on_step: Callable[[int, str], None] | None = None,
) -> dict[str, Any]:
    """Export mixture.json to a bundle folder at `out_dir`; return bundle.json's content.

    Parity runs on the validation windows of `data_dir` (default: the first member's training
    dataset when it is on disk); without a dataset it runs on windows drawn from the first
    member's normalisation statistics and says so in bundle.json. Members conditioned on
    command channels give the graph a third input, `command` [B, L, C]. score_steps: the
    graph's score sums the log-density of the newest score_steps steps only (None: all L).
    gru: "per_member" (one GRU per member; head and density stay fused) or "shared" (members
    of equal depth share one block-diagonal GRU per layer). per_member is the default by
    measurement (tests/bench/bench_detector.py): a shared GRU costs (sum H)^2 per step, so with
    48-unit members and newest-1 scoring 2 members ran at 1.37x the bare graph shared and 1.26x
    per member, 4 members at 3.2x shared and 2.0x per member.
    on_step(i, name) is called as stage i of EXPORT_STEPS begins (for progress display).
    """

    def step(i: int) -> None:
        if on_step is not None:
            on_step(i, EXPORT_STEPS[i])

    step(0)
    mix_path = Path(mixture_path)
    out = Path(out_dir)
    scorer, spec, mixture = load_scorer(mix_path, score_steps)
    L, C, D = spec.L, len(spec.input_names), len(spec.target_names)
    if score_steps is not None and not 1 <= score_steps <= L:
        raise ExportError(f"{mix_path}: score_steps {score_steps} is not in 1..L = 1..{L}")
    K = len(spec.command_names)
    ds_path = _dataset_of(spec, Path(data_dir) if data_dir is not None else None)
    val_c: NDArray[np.float32] | None
    if ds_path is not None:
        val_v, val_f, val_c, source = validation_windows(ds_path, command_names=spec.command_names)
    else:
        norm = mixture.cards[0]["normalization"]
        rng = np.random.default_rng(0)

        def draw(key: str, n: int) -> NDArray[np.float32]:
            mean, std = np.asarray(norm[f"{key}_mean"]), np.asarray(norm[f"{key}_std"])
            return (mean + std * rng.standard_normal((256, L, n))).astype(np.float32)

        val_v, val_f = draw("input", C), draw("target", D)
        val_c = draw("command", K) if K else None
        source = "synthetic windows from the first member's normalisation (no dataset found)"
    metadata = {
        "forcewatch.version": forcewatch.__version__,
        "forcewatch.L": str(L),
        "forcewatch.rate_hz": repr(spec.rate_hz),
        "forcewatch.input_channels": json.dumps(spec.channels(spec.input_names)),
        "forcewatch.target_channels": json.dumps(spec.channels(spec.target_names)),
        "forcewatch.units": json.dumps(
            {"velocity": "m/s, rad/s", "force": "N", "score": "nat", "mean": "N", "std": "N"}
            | (
                {"command": ", ".join(c["unit"] for c in spec.channels(spec.command_names))}
                if K
                else {}
            )
        ),
        "forcewatch.members": json.dumps(
            [
                {"path": m["path"], "weight": m["weight"], "weights_sha256": m["weights_sha256"]}
                for m in spec.members
            ]
        ),
    }
    groups = gru_groups(scorer.member_list(), gru)
    fused = FusedMixtureScorer(scorer, groups).eval()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = staging_dir(out)
    try:
        if K:
            metadata["forcewatch.command_channels"] = json.dumps(spec.channels(spec.command_names))
        step(1)
        facts = export_onnx(
            fused, tmp / ONNX_FILE, L=L, n_inputs=C, n_targets=D, metadata=metadata, n_commands=K
        )
        facts["fused"] = describe(fused)
        step(2)
        if score_steps is None:  # FusedScoreOnly would be this graph minus mean and std
            score_facts = extract_score_graph(
                tmp / ONNX_FILE, tmp / SCORE_ONNX_FILE, SCORE_OUTPUT_NAMES
            )
        else:  # its own graph: the last backward GRU pass, head and density on the newest steps
            score_facts = export_onnx(
                FusedScoreOnly(scorer, groups).eval(),
                tmp / SCORE_ONNX_FILE,
                L=L,
                n_inputs=C,
                n_targets=D,
                metadata=metadata,
                output_names=SCORE_OUTPUT_NAMES,
                n_commands=K,
            )
        facts["score_graph"] = {"file": SCORE_ONNX_FILE, **score_facts}
        step(3)
        export_torchscript(
            fused, tmp / TORCHSCRIPT_FILE, L=L, n_inputs=C, n_targets=D, n_commands=K
        )
        step(4)
        parity = check_parity(
            scorer,
            [tmp / ONNX_FILE, tmp / SCORE_ONNX_FILE],
            tmp / TORCHSCRIPT_FILE,
            val_v,
            val_f,
            val_c,
        )
        parity["validation_source"] = source
        parity["reference"] = "per-member PyTorch MixtureScorer (float32), not the fused module"
        files = {
            name: sha256_file(tmp / name) for name in (ONNX_FILE, SCORE_ONNX_FILE, TORCHSCRIPT_FILE)
        }
        step(5)
        manifest = bundle_manifest(spec, mix_path, facts, parity, files, score_steps)
        atomic_write_json(tmp / BUNDLE_FILE, manifest)
        replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if not (out / BUNDLE_FILE).is_file():
        raise ExportError(f"{out}: bundle.json missing after export")
    return manifest
