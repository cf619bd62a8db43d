"""TorchScript file of the same scorer (deprecated upstream, still asked for by users)."""

from __future__ import annotations

import io
import warnings
from pathlib import Path

import torch
from torch import nn

from export.bundle import atomic_write_bytes
from export.onnx_export import EXAMPLE_BATCH


def export_torchscript(
    scorer: nn.Module, path: Path, *, L: int, n_inputs: int, n_targets: int
) -> None:
    """Trace `scorer` with a batch of 2 and write the TorchScript archive atomically."""
    scorer.eval()
    gen = torch.Generator().manual_seed(1)
    example = (
        torch.randn(EXAMPLE_BATCH, L, n_inputs, generator=gen),
        torch.randn(EXAMPLE_BATCH, L, n_targets, generator=gen),
    )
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
