"""Gaussian-mixture densities over force written with plain tensor ops, so they export to ONNX.

Each component k has mean mu_k (D,) and an upper-triangular precision factor U_k (D, D) with
Sigma_k^-1 = U_k^T U_k, so log det Sigma_k^-1 = 2 sum_i log U_k,ii. A diagonal covariance is the
special case of a diagonal U_k (U_k,ii = 1 / sigma_k,i). No torch.distributions, no in-place ops
on graph tensors and no data-dependent Python control flow: loops run over the static D only.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

LOG_2PI = math.log(2.0 * math.pi)


class MixtureParams(NamedTuple):
    """Per-step Gaussian mixture over D force channels (normalised units).

    log_weights: (B, L, K) log mixture weights (log_softmax of the head).
    means: (B, L, K, D) component means.
    precision_factor: (B, L, K, D, D) upper-triangular U with Sigma^-1 = U^T U.
    log_diag_precision: (B, L, K, D) log of diag(U), kept so log det needs no log of a diagonal.
    """

    log_weights: Tensor
    means: Tensor
    precision_factor: Tensor
    log_diag_precision: Tensor


def component_log_prob(params: MixtureParams, force: Tensor) -> Tensor:
    """(B, L, K) log N(force | mu_k, Sigma_k) for force (B, L, D), constant D/2 log 2pi included."""
    diff = force.unsqueeze(-2) - params.means  # (B, L, K, D)
    z = torch.matmul(params.precision_factor, diff.unsqueeze(-1)).squeeze(-1)  # (B, L, K, D)
    d = force.shape[-1]
    maha = (z * z).sum(dim=-1)
    return params.log_diag_precision.sum(dim=-1) - 0.5 * maha - 0.5 * d * LOG_2PI


def log_prob(params: MixtureParams, force: Tensor) -> Tensor:
    """(B, L) log p(force_t | velocity window) of the mixture at every step; force (B, L, D)."""
    return torch.logsumexp(params.log_weights + component_log_prob(params, force), dim=-1)


def window_nll(params: MixtureParams, force: Tensor) -> Tensor:
    """Loss of eq. (10): -log p summed over the window's L steps, averaged over the batch."""
    return -log_prob(params, force).sum(dim=-1).mean()


def component_variances(params: MixtureParams) -> Tensor:
    """(B, L, K, D) marginal variances diag(Sigma_k) from U by back-substitution (static D loop).

    Sigma = V V^T with V = U^-1 upper-triangular, so Sigma_ii = sum_j V_ij^2.
    """
    u = params.precision_factor
    d = u.shape[-1]
    inv_diag = torch.exp(-params.log_diag_precision)  # (B, L, K, D) = 1 / U_ii
    # rows[i][j] holds V_ij for j >= i, built from the last row upwards.
    rows: list[list[Tensor]] = [[] for _ in range(d)]
    zero = torch.zeros_like(inv_diag[..., 0])
    for i in range(d - 1, -1, -1):
        row: list[Tensor] = []
        for j in range(d):
            if j < i:
                row.append(zero)
            elif j == i:
                row.append(inv_diag[..., i])
            else:
                acc = zero
                for k in range(i + 1, j + 1):
                    acc = acc + u[..., i, k] * rows[k][j]
                row.append(-inv_diag[..., i] * acc)
        rows[i] = row
    variances = [sum((rows[i][j] * rows[i][j] for j in range(i, d)), zero) for i in range(d)]
    return torch.stack(variances, dim=-1)


def mean_and_std(params: MixtureParams) -> tuple[Tensor, Tensor]:
    """Mixture mean (B, L, D) and marginal std (B, L, D) per channel (normalised units)."""
    w = torch.exp(params.log_weights).unsqueeze(-1)  # (B, L, K, 1)
    mean = (w * params.means).sum(dim=-2)
    second = (w * (component_variances(params) + params.means * params.means)).sum(dim=-2)
    var = torch.clamp(second - mean * mean, min=1e-12)
    return mean, torch.sqrt(var)
