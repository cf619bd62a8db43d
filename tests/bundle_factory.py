"""Tiny real mixtures and bundles for the export tests (models made with training's own code)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from pipeline.schema import FORCE_NAMES, VELOCITY_NAMES
from training.artifacts import save_member
from training.config import ModelConfig
from training.mixture import entry_for, write_mixture
from training.model import ForceMDN

if TYPE_CHECKING:
    from export.runtime.contact_loss import ContactLossRule
    from export.runtime.reflex import ReflexRule

NORMALIZATION = {
    "input_mean": [0.05, 0.0, 0.0, 0.0, 0.0, 0.0],
    "input_std": [0.1, 0.1, 0.02, 0.2, 0.2, 0.2],
    "target_mean": [0.0, 0.0, 10.0],
    "target_std": [1.0, 1.0, 3.0],
}
# Statistics of one command channel (target_force.z [N], a 5-15 N sine).
COMMAND_NORMALIZATION = {"command_mean": [10.0], "command_std": [3.5]}


def card_for(
    model: ForceMDN,
    L: int,
    rate_hz: float,
    normalization: dict[str, list[float]],
    commands: Sequence[str] = (),
) -> dict[str, Any]:
    """A model.json card as training writes it (architecture, channels, normalisation, L);
    commands: the command channels the model is conditioned on (none by default)."""
    return {
        "architecture": {
            "type": "bigru_mdn",
            "input_dim": model.input_dim,
            "target_dim": model.target_dim,
            **dataclasses.asdict(model.config),
        },
        "inputs": [{"name": n} for n in VELOCITY_NAMES],
        "targets": [{"name": n} for n in FORCE_NAMES],
        "commands": [{"name": n, "unit": "N", "frame": "tool"} for n in commands],
        "normalization": normalization,
        "L": L,
        "rate_hz": rate_hz,
    }


def make_mixture(
    root: Path,
    *,
    members: int = 1,
    hidden: int = 8,
    components: int = 2,
    L: int = 20,
    rate_hz: float = 100.0,
    seed: int = 0,
    normalization: dict[str, list[float]] | None = None,
    models: list[ForceMDN] | None = None,
    commands: Sequence[str] = (),
    normalizations: Sequence[dict[str, list[float]]] | None = None,
) -> Path:
    """Write mixture.json with `members` members (deterministic random weights); return it.

    commands: command channels every member is conditioned on (input_dim 6 + C); their
    statistics default to COMMAND_NORMALIZATION (one channel's, repeated). normalizations:
    one per member instead of `normalization` for all.
    """
    root.mkdir(parents=True, exist_ok=True)
    norms = [dict(n) for n in normalizations or [normalization or NORMALIZATION] * members]
    for norm in norms:
        if commands and "command_mean" not in norm:
            c = len(commands)
            norm["command_mean"] = COMMAND_NORMALIZATION["command_mean"] * c
            norm["command_std"] = COMMAND_NORMALIZATION["command_std"] * c
    entries = []
    for i, norm in zip(range(members), norms, strict=True):
        if models is not None:
            model = models[i]
        else:
            torch.manual_seed(seed + i)
            config = ModelConfig(hidden_size=hidden, num_components=components)
            model = ForceMDN(config, input_dim=len(VELOCITY_NAMES) + len(commands))
        card = card_for(model, L, rate_hz, norm, commands)
        member_dir = save_member(root / f"member_{i}", model, card)
        entries.append(entry_for(root, member_dir, {"path": "", "train_windows": 100}, 1.0))
    return write_mixture(root / "mixture.json", entries, "given")


class ToyScorer(torch.nn.Module):
    """A known scorer: force ~ N(10 + gain * lin_vel.x, 1) per step and channel (z only).

    score (B,) = sum over the window of -0.5 (force.z - (10 + gain * lin_vel.x))^2; the other
    outputs follow the contract's shapes (one member, mean, std = 1).
    """

    def __init__(self, gain: float = 10.0) -> None:
        super().__init__()
        self.gain = gain

    def forward(self, velocity: torch.Tensor, force: torch.Tensor) -> tuple[torch.Tensor, ...]:
        mean_z = 10.0 + self.gain * velocity[..., 0:1]
        mean = torch.cat([torch.zeros_like(mean_z), torch.zeros_like(mean_z), mean_z], dim=-1)
        score = (-0.5 * (force[..., 2] - mean_z[..., 0]) ** 2).sum(dim=-1)
        return score, score.unsqueeze(-1), mean, torch.ones_like(mean)


def toy_score(velocity: Any, force: Any, gain: float = 10.0) -> float:
    """The ToyScorer score of one window velocity (L, 6), force (L, 3), in numpy."""
    import numpy as np

    mean_z = 10.0 + gain * np.asarray(velocity)[:, 0]
    return float(np.sum(-0.5 * (np.asarray(force)[:, 2] - mean_z) ** 2))


def write_bundle_dir(root: Path, onnx_bytes: bytes, *, L: int, rate_hz: float) -> Path:
    """A bundle folder around an ONNX file's bytes with a bundle.json listing its sha256."""
    from export.runtime.bundle import (
        BUNDLE_FILE,
        FORMAT_VERSION,
        ONNX_FILE,
        atomic_write_json,
        sha256_file,
    )

    root.mkdir(parents=True, exist_ok=True)
    (root / ONNX_FILE).write_bytes(onnx_bytes)
    manifest = {
        "format": "forcewatch-detector-bundle",
        "format_version": FORMAT_VERSION,
        "L": L,
        "rate_hz": rate_hz,
        "inputs": {
            "velocity": {"channels": [{"name": n} for n in VELOCITY_NAMES]},
            "force": {"channels": [{"name": n} for n in FORCE_NAMES]},
        },
        "members": [{"path": "toy", "weight": 1.0}],
        "files": {ONNX_FILE: sha256_file(root / ONNX_FILE)},
    }
    atomic_write_json(root / BUNDLE_FILE, manifest)
    return root


def make_toy_bundle(root: Path, *, L: int = 4, rate_hz: float = 100.0, gain: float = 10.0) -> Path:
    """Export ToyScorer with the real exporter into a bundle folder (no calibration yet)."""
    from export.builder.onnx_export import export_onnx

    tmp = root.parent / f".{root.name}.onnx"
    export_onnx(ToyScorer(gain), tmp, L=L, n_inputs=6, n_targets=3, metadata={"toy": "1"})
    data = tmp.read_bytes()
    tmp.unlink()
    return write_bundle_dir(root, data, L=L, rate_hz=rate_hz)


def failing_onnx_bytes(L: int = 4) -> bytes:
    """A valid ONNX graph that fails at run time: score = Reshape(force, [7]) (wrong size)."""
    import onnx
    from onnx import TensorProto, helper

    vel = helper.make_tensor_value_info("velocity", TensorProto.FLOAT, ["B", L, 6])
    frc = helper.make_tensor_value_info("force", TensorProto.FLOAT, ["B", L, 3])
    shapes: dict[str, list[str | int | None]] = {
        "score": ["B"],
        "member_scores": ["B", 1],
        "mean": ["B", L, 3],
        "std": ["B", L, 6],
    }
    outs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, s) for n, s in shapes.items()]
    shape = helper.make_tensor("shape", TensorProto.INT64, [1], [7])
    nodes = [
        helper.make_node("Reshape", ["force", "shape"], ["score"]),
        helper.make_node("Identity", ["score"], ["member_scores"]),
        helper.make_node("Identity", ["force"], ["mean"]),
        helper.make_node("Identity", ["velocity"], ["std"]),
    ]
    graph = helper.make_graph(nodes, "fails", [vel, frc], outs, initializer=[shape])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    onnx.checker.check_model(model)
    data: bytes = model.SerializeToString()
    return data


def calibrate_by_hand(
    bundle: Path,
    *,
    reference: float,
    threshold: float,
    cap_factor: float = 2.0,
    stale_periods: int = 5,
    reflex_threshold: float | None = None,
    contact_loss: ContactLossRule | None = None,
    reflex: ReflexRule | None = None,
) -> None:
    """Write a hand-set calibration.json (optionally with a force-rate reflex [N/s], or a whole
    reflex rule, and a contact-loss rule)."""
    import json

    from export.runtime.bundle import CALIBRATION_FILE, register_file
    from export.runtime.reflex import ReflexRule
    from export.runtime.threshold import Calibration, IntegrationRule

    rate = float(json.loads((bundle / "bundle.json").read_text())["rate_hz"])
    cal = Calibration(
        IntegrationRule(reference, 1.0 / rate, cap_factor * threshold),
        threshold,
        stale_periods,
        alpha=4.0,
        beta=0.4,
        k_max=1.0,
        method={"name": "hand-set for a test"},
        reflex=reflex if reflex_threshold is None else ReflexRule(reflex_threshold),
        contact_loss=contact_loss,
    )
    cal.save(bundle / CALIBRATION_FILE)
    register_file(bundle, CALIBRATION_FILE)


class BandScorer(torch.nn.Module):
    """A hand-set Gaussian band: force_d ~ N(center_d, scale_d) at every step, velocity ignored.

    score (B,) = sum over the window and channels of -0.5 ((force - center) / scale)^2; a crude
    but deterministic stand-in for a trained model in closed-loop tests.
    """

    def __init__(
        self,
        center: tuple[float, float, float] = (0.0, 0.0, 10.0),
        scale: tuple[float, float, float] = (4.0, 4.0, 6.0),
    ) -> None:
        super().__init__()
        self.register_buffer("center", torch.tensor(center))
        self.register_buffer("scale", torch.tensor(scale))

    def forward(self, velocity: torch.Tensor, force: torch.Tensor) -> tuple[torch.Tensor, ...]:
        center: torch.Tensor = self.center  # type: ignore[assignment]
        scale: torch.Tensor = self.scale  # type: ignore[assignment]
        z = (force - center) / scale
        score = (-0.5 * z * z).sum(dim=(1, 2)) + 0.0 * velocity.sum(dim=(1, 2))
        mean = torch.zeros_like(force) + center
        return score, score.unsqueeze(-1), mean, torch.zeros_like(force) + scale


def make_band_bundle(root: Path, *, L: int = 20, rate_hz: float = 100.0) -> Path:
    """Export BandScorer with the real exporter into a bundle folder (no calibration yet)."""
    from export.builder.onnx_export import export_onnx

    tmp = root.parent / f".{root.name}.onnx"
    export_onnx(BandScorer(), tmp, L=L, n_inputs=6, n_targets=3, metadata={"band": "1"})
    data = tmp.read_bytes()
    tmp.unlink()
    return write_bundle_dir(root, data, L=L, rate_hz=rate_hz)


class OracleScorer(torch.nn.Module):
    """The synthetic generator's true conditional density: force ~ N(true_force(v), std^2).

    Mirrors `tests.synthetic.generator.true_force` (force.z = 10 - 200 lin_vel.z, tangential
    force = -0.3 force.z tanh(v / 0.02)), so scores drop exactly where anomalies were injected.
    """

    def __init__(self, std: float = 0.3) -> None:
        super().__init__()
        self.std = std

    def forward(self, velocity: torch.Tensor, force: torch.Tensor) -> tuple[torch.Tensor, ...]:
        fz = 10.0 - 200.0 * velocity[..., 2]
        fx = -0.3 * fz * torch.tanh(velocity[..., 0] / 0.02)
        fy = -0.3 * fz * torch.tanh(velocity[..., 1] / 0.02)
        mean = torch.stack([fx, fy, fz], dim=-1)
        z = (force - mean) / self.std
        const = float(-torch.log(torch.tensor(self.std)) - 0.5 * torch.log(torch.tensor(6.2832)))
        score = (-0.5 * z * z + const).sum(dim=(1, 2))
        return score, score.unsqueeze(-1), mean, torch.zeros_like(mean) + self.std


def make_module_bundle(
    root: Path, module: torch.nn.Module, *, L: int = 20, rate_hz: float = 100.0
) -> Path:
    """Export any scorer module with the contract's interface into a bundle folder."""
    from export.builder.onnx_export import export_onnx

    tmp = root.parent / f".{root.name}.onnx"
    export_onnx(module.eval(), tmp, L=L, n_inputs=6, n_targets=3, metadata={"test": "1"})
    data = tmp.read_bytes()
    tmp.unlink()
    return write_bundle_dir(root, data, L=L, rate_hz=rate_hz)


class NanAboveScorer(torch.nn.Module):
    """ToyScorer's score (gain 0), but NaN for a window whose force.z exceeds `limit` [N].

    A stand-in for a model that breaks down on inputs outside its training range: the runtime
    must treat the non-finite score as a fault, never as a number.
    """

    def __init__(self, limit: float = 40.0) -> None:
        super().__init__()
        self.limit = limit

    def forward(self, velocity: torch.Tensor, force: torch.Tensor) -> tuple[torch.Tensor, ...]:
        fz = force[..., 2]
        score = (-0.5 * (fz - 10.0) ** 2).sum(dim=-1) + 0.0 * velocity.sum(dim=(1, 2))
        score = torch.where(fz.amax(dim=-1) > self.limit, torch.full_like(score, math.nan), score)
        mean = torch.zeros_like(force) + torch.tensor([0.0, 0.0, 10.0])
        return score, score.unsqueeze(-1), mean, torch.ones_like(force)
