"""Bi-GRU mixture density network: normalised velocity (and command) windows in, per-step force
mixtures out."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from training.config import ModelConfig
from training.density import MixtureParams


class ForceMDN(nn.Module):
    """Bidirectional GRU over (B, L, input_dim) inputs with a K-component MDN head per step.

    The inputs are the normalised velocity (6 channels), followed by the normalised command
    channels (C, e.g. target_force.z) when the model is conditioned on them: input_dim = 6 + C.

    The head predicts, per step and component, a weight logit, a mean (D,), D positive scales
    s_i = softplus(.) + scale_floor (so U_ii = 1 / s_i and no component std falls below the
    floor) and, for full covariance, the D(D-1)/2 free entries above the diagonal of U.
    """

    eye: Tensor
    off_place: Tensor

    def __init__(self, config: ModelConfig, input_dim: int = 6, target_dim: int = 3) -> None:
        super().__init__()
        self.config = config
        self.input_dim = input_dim
        self.target_dim = target_dim
        k, d = config.num_components, target_dim
        self.n_off = d * (d - 1) // 2 if config.covariance == "full" else 0
        self.gru = nn.GRU(
            input_size=input_dim,
            hidden_size=config.hidden_size,
            num_layers=config.num_layers,
            batch_first=True,
            bidirectional=True,
            dropout=config.dropout if config.num_layers > 1 else 0.0,
        )
        self.head = nn.Linear(2 * config.hidden_size, k * (1 + 2 * d + self.n_off))
        # Constant maps from the head's flat outputs to (D, D) upper-triangular matrices.
        rows, cols = torch.triu_indices(d, d, offset=1)
        place = torch.zeros(max(self.n_off, 1), d * d)
        for p in range(self.n_off):
            place[p, int(rows[p]) * d + int(cols[p])] = 1.0
        self.register_buffer("off_place", place, persistent=False)
        self.register_buffer("eye", torch.eye(d), persistent=False)

    def forward(self, velocity: Tensor) -> MixtureParams:
        """Mixture parameters for every step of inputs (B, L, input_dim), normalised units."""
        features, _ = self.gru(velocity)  # (B, L, 2H)
        out = self.head(features)
        k, d = self.config.num_components, self.target_dim
        logits = out[..., :k]
        means = out[..., k : k + k * d].unflatten(-1, (k, d))
        raw_scale = out[..., k + k * d : k + 2 * k * d].unflatten(-1, (k, d))
        floor, ceiling = self.config.scale_floor, self.config.scale_ceiling
        if ceiling is None:
            scale = nn.functional.softplus(raw_scale) + floor
        else:  # smooth and bounded: floor < s < ceiling
            scale = floor + (ceiling - floor) * torch.sigmoid(raw_scale)
        log_diag = -torch.log(scale)
        u = (1.0 / scale).unsqueeze(-1) * self.eye  # (B, L, K, D, D) diagonal part
        if self.n_off > 0:
            off = out[..., k + 2 * k * d :].unflatten(-1, (k, self.n_off))
            u = u + torch.unflatten(torch.matmul(off, self.off_place), -1, (d, d))
        return MixtureParams(
            log_weights=torch.log_softmax(logits, dim=-1),
            means=means,
            precision_factor=u,
            log_diag_precision=log_diag,
        )
