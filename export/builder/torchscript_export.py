"""TorchScript file of the same scorer (deprecated upstream, still asked for by users)."""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import torch
from torch import nn

from export.builder.onnx_export import example_inputs
from export.runtime.bundle import atomic_write_bytes


def export_torchscript(
    scorer: nn.Module, path: Path, *, L: int, n_inputs: int, n_targets: int, n_commands: int = 0
) -> None:
    """Trace `scorer` with a batch of 2 and write the TorchScript archive atomically.

    n_commands: C > 0 traces it with a third input, command (B, L, C).
    """
    scorer.eval()
    gen = torch.Generator().manual_seed(1)
    example = example_inputs(gen, L, n_inputs, n_targets, n_commands)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(  # type: ignore[no-untyped-call]
            scorer, example, check_trace=False
        )
        buf = io.BytesIO()
        torch.jit.save(traced, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_torchscript(path: Path) -> torch.jit.ScriptModule:
    """Load a TorchScript scorer on the CPU."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        module: torch.jit.ScriptModule = torch.jit.load(  # type: ignore[no-untyped-call]
            str(path), map_location="cpu"
        )
    module.eval()
    return module
