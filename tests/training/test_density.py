"""Mixture densities of training.density against torch.distributions, and the model's shapes."""

from __future__ import annotations

import math

import pytest
import torch
from torch.distributions import MixtureSameFamily

from training.config import ModelConfig
from training.density import MixtureParams, component_variances, log_prob, mean_and_std, window_nll
from training.model import ForceMDN

torch.set_num_threads(1)


def _reference(params: MixtureParams, force: torch.Tensor) -> MixtureSameFamily:
    """torch.distributions mixture with the same parameters (precision = U^T U)."""
    prec = params.precision_factor.transpose(-1, -2) @ params.precision_factor
    comp = torch.distributions.MultivariateNormal(params.means, precision_matrix=prec)
    mix = torch.distributions.Categorical(logits=params.log_weights)
    return torch.distributions.MixtureSameFamily(mix, comp)


def _ref_log_prob(ref: MixtureSameFamily, force: torch.Tensor) -> torch.Tensor:
    out: torch.Tensor = ref.log_prob(force)  # type: ignore[no-untyped-call]
    return out


@pytest.mark.parametrize("covariance", ["diag", "full"])
@pytest.mark.parametrize("target_dim", [3, 6])
def test_log_prob_matches_torch_distributions(covariance: str, target_dim: int) -> None:
    torch.manual_seed(1)
    config = ModelConfig(hidden_size=8, num_components=3, covariance=covariance)  # type: ignore[arg-type]
    model = ForceMDN(config, input_dim=6, target_dim=target_dim)
    with torch.no_grad():  # larger off-diagonals than the init gives, to exercise U fully
        model.head.weight.mul_(3.0)
    velocity = torch.randn(5, 20, 6)
    force = torch.randn(5, 20, target_dim) * 2.0
    params = model(velocity)
    assert params.log_weights.shape == (5, 20, 3)
    assert params.means.shape == (5, 20, 3, target_dim)
    assert params.precision_factor.shape == (5, 20, 3, target_dim, target_dim)
    u = params.precision_factor
    assert torch.all(torch.tril(u, diagonal=-1) == 0)
    off_diag = torch.triu(u, diagonal=1).abs().sum()
    assert (off_diag > 0) if covariance == "full" else (off_diag == 0)
    ref = _reference(params, force)
    torch.testing.assert_close(
        log_prob(params, force), _ref_log_prob(ref, force), atol=1e-4, rtol=0
    )
    mean, std = mean_and_std(params)
    torch.testing.assert_close(mean, ref.mean, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(std, ref.variance.sqrt(), atol=1e-4, rtol=1e-4)


def test_diagonal_matches_normal_mixture_and_loss_has_constant() -> None:
    torch.manual_seed(2)
    model = ForceMDN(ModelConfig(hidden_size=8, num_components=2, covariance="diag"), 6, 3)
    params = model(torch.randn(4, 20, 6))
    force = torch.randn(4, 20, 3)
    sigma = torch.exp(-params.log_diag_precision)
    comp = torch.distributions.Independent(torch.distributions.Normal(params.means, sigma), 1)
    ref = torch.distributions.MixtureSameFamily(
        torch.distributions.Categorical(logits=params.log_weights), comp
    )
    torch.testing.assert_close(
        log_prob(params, force), _ref_log_prob(ref, force), atol=1e-4, rtol=0
    )
    torch.testing.assert_close(component_variances(params), sigma**2, atol=1e-5, rtol=1e-4)
    # Loss = -sum over steps, mean over batch; a unit Gaussian at its mean gives D/2 log 2pi.
    expected = -_ref_log_prob(ref, force).sum(dim=1).mean()
    torch.testing.assert_close(window_nll(params, force), expected, atol=1e-3, rtol=1e-5)
    one = params._replace(
        log_weights=torch.zeros(1, 1, 1),
        means=torch.zeros(1, 1, 1, 3),
        precision_factor=torch.eye(3).expand(1, 1, 1, 3, 3),
        log_diag_precision=torch.zeros(1, 1, 1, 3),
    )
    unit = float(window_nll(one, torch.zeros(1, 1, 3)))
    assert unit == pytest.approx(1.5 * math.log(2 * math.pi))


def test_scale_floor_bounds_component_std() -> None:
    model = ForceMDN(ModelConfig(hidden_size=4, num_components=2, scale_floor=0.05), 6, 3)
    with torch.no_grad():
        model.head.bias.fill_(-1e4)  # softplus -> 0: std sits at the floor
    params = model(torch.randn(2, 20, 6))
    sigma = torch.exp(-params.log_diag_precision)
    torch.testing.assert_close(sigma, torch.full_like(sigma, 0.05))
    assert torch.isfinite(log_prob(params, torch.randn(2, 20, 3))).all()


def test_scale_ceiling_bounds_component_std_from_both_sides() -> None:
    cfg = ModelConfig(hidden_size=4, num_components=2, scale_floor=0.05, scale_ceiling=0.4)
    model = ForceMDN(cfg, 6, 3)
    for bias in (1e4, -1e4):
        with torch.no_grad():
            model.head.bias.fill_(bias)
        params = model(100.0 * torch.randn(2, 20, 6))  # far outside any training input
        sigma = torch.exp(-params.log_diag_precision)
        target = 0.4 if bias > 0 else 0.05
        torch.testing.assert_close(sigma, torch.full_like(sigma, target))
    # In between, the std moves smoothly with the head output.
    with torch.no_grad():
        model.head.bias.zero_()
        model.head.weight.zero_()
    sigma = torch.exp(-model(torch.randn(1, 20, 6)).log_diag_precision)
    torch.testing.assert_close(sigma, torch.full_like(sigma, 0.05 + 0.35 * 0.5))


def test_model_traces_for_export_at_other_batch_sizes() -> None:
    """No data-dependent control flow: a trace at batch 2 gives the same values at batch 8."""
    torch.manual_seed(3)
    model = ForceMDN(ModelConfig(hidden_size=8, num_components=2, covariance="full"), 6, 3).eval()

    class Score(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = model

        def forward(self, v: torch.Tensor, f: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            p = self.model(v)
            return log_prob(p, f), mean_and_std(p)[1]

    score = Score().eval()
    with torch.no_grad():
        example = (torch.randn(2, 20, 6), torch.randn(2, 20, 3))
        traced = torch.jit.trace(score, example)  # type: ignore[no-untyped-call]
    v, f = torch.randn(8, 20, 6), torch.randn(8, 20, 3)
    with torch.no_grad():
        pairs = list(zip(traced(v, f), score(v, f), strict=True))
    for got, want in pairs:
        torch.testing.assert_close(got, want)
