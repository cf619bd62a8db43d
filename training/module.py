"""LightningModule: trains ForceMDN by the window NLL of eq. (10) and logs train/val NLL."""

from __future__ import annotations

from typing import Any

import lightning.pytorch as pl
import torch
from torch import Tensor

from training.config import ModelConfig
from training.density import window_nll
from training.errors import TrainingError
from training.model import ForceMDN


def check_finite_batch(
    velocity: Tensor, force: Tensor, stage: str, batch_idx: int, epoch: int
) -> None:
    """Raise TrainingError naming the batch if velocity or force holds NaN or inf."""
    for what, t in (("velocity", velocity), ("force", force)):
        if not bool(torch.isfinite(t).all()):
            rows = (~torch.isfinite(t)).flatten(1).any(dim=1).nonzero().flatten()
            raise TrainingError(
                f"{stage} batch {batch_idx} of epoch {epoch}: non-finite {what} "
                f"in window {int(rows[0])} of the batch; refusing to train on it"
            )


class ForceMDNModule(pl.LightningModule):
    """Holds the model and its optimiser; hyperparameters are plain values (weights_only loads)."""

    def __init__(
        self,
        model: dict[str, Any],
        input_dim: int,
        target_dim: int,
        lr: float,
        weight_decay: float = 0.0,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.model = ForceMDN(ModelConfig(**model), input_dim, target_dim)
        self.lr = lr
        self.weight_decay = weight_decay

    def forward(self, velocity: Tensor) -> Any:
        """Mixture parameters for normalised input windows (B, L, 6 + C): velocity, command."""
        return self.model(velocity)

    def training_step(self, batch: tuple[Tensor, Tensor], batch_idx: int) -> Tensor:
        """Window NLL of one batch (normalised units)."""
        velocity, force = batch
        check_finite_batch(velocity, force, "training", batch_idx, self.current_epoch)
        loss = window_nll(self.model(velocity), force)
        self.log("train_nll", loss, prog_bar=True, batch_size=velocity.shape[0])
        return loss

    def validation_step(self, batch: tuple[Tensor, Tensor], batch_idx: int) -> None:
        """Accumulate the validation window NLL (epoch mean, synced across processes)."""
        velocity, force = batch
        check_finite_batch(velocity, force, "validation", batch_idx, self.current_epoch)
        loss = window_nll(self.model(velocity), force)
        self.log(
            "val_nll",
            loss,
            prog_bar=True,
            on_epoch=True,
            sync_dist=True,
            batch_size=velocity.shape[0],
        )

    def configure_optimizers(self) -> torch.optim.Optimizer:
        """Adam on all parameters."""
        return torch.optim.Adam(self.parameters(), lr=self.lr, weight_decay=self.weight_decay)
