"""Mixtures: the sum rule in raw units across members with different normalisations, sha256."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest
import torch

from training.artifacts import load_member, save_member
from training.config import ModelConfig
from training.density import log_prob
from training.errors import ArtifactError
from training.mixture import (
    data_share_weights,
    entry_for,
    load_mixture,
    with_given_weight,
    write_mixture,
)
from training.model import ForceMDN

torch.set_num_threads(1)


def _member(root: Path, name: str, seed: int, covariance: str, scale: float) -> Path:
    torch.manual_seed(seed)
    config = ModelConfig(hidden_size=8, num_components=2, covariance=covariance)  # type: ignore[arg-type]
    model = ForceMDN(config, 6, 3)
    norm = {
        "input_mean": [0.01 * seed] * 6,
        "input_std": [0.1 * scale] * 6,
        "target_mean": [0.0, 0.0, 10.0 + seed],
        "target_std": [1.0 * scale, 2.0, 3.0 * scale],
    }
    card: dict[str, Any] = {
        "architecture": {
            "type": "bigru-mdn",
            **dataclasses.asdict(config),
            "input_dim": 6,
            "target_dim": 3,
        },
        "L": 20,
        "inputs": [{"name": f"v{i}"} for i in range(6)],
        "targets": [{"name": n} for n in ("force.x", "force.y", "force.z")],
        "normalization": norm,
    }
    return save_member(root / name, model, card)


def _hand_window_log_prob(member_dir: Path, v: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Sum over steps of log p in raw units, computed from the member's own pieces."""
    model, card = load_member(member_dir)
    n = {k: torch.tensor(x) for k, x in card["normalization"].items()}
    params = model((v - n["input_mean"]) / n["input_std"])
    lp = log_prob(params, (f - n["target_mean"]) / n["target_std"])
    return (lp - torch.log(n["target_std"]).sum()).sum(dim=1)


def _mixture(tmp_path: Path) -> tuple[Path, list[Path]]:
    members = [
        _member(tmp_path, "member-000", 1, "diag", 1.0),
        _member(tmp_path, "member-001", 2, "full", 0.5),
    ]
    entries = [
        entry_for(tmp_path, members[0], {"path": "a", "train_windows": 300}),
        entry_for(tmp_path, members[1], {"path": "b", "train_windows": 100}),
    ]
    write_mixture(tmp_path / "mixture.json", data_share_weights(entries), "data_share")
    return tmp_path / "mixture.json", members


def test_two_member_mixture_equals_hand_computed_sum_rule(tmp_path: Path) -> None:
    path, members = _mixture(tmp_path)
    mixture = load_mixture(path)
    assert mixture.weights == pytest.approx([0.75, 0.25])
    torch.manual_seed(0)
    v = torch.randn(4, 20, 6) * 0.1
    f = torch.randn(4, 20, 3) + torch.tensor([0.0, 0.0, 11.0])
    with torch.no_grad():
        score, member_scores, mean, std = mixture.scorer()(v, f)
        hand = torch.stack([_hand_window_log_prob(m, v, f) for m in members], dim=-1)
    torch.testing.assert_close(member_scores, hand, atol=1e-3, rtol=1e-5)
    expected = torch.log(
        0.75 * torch.exp(hand[:, 0].double() - hand.double().max(-1).values)
        + 0.25 * torch.exp(hand[:, 1].double() - hand.double().max(-1).values)
    )
    expected = expected + hand.double().max(-1).values
    torch.testing.assert_close(score.double(), expected, atol=1e-3, rtol=1e-6)
    assert score.shape == (4,) and mean.shape == (4, 20, 3) and std.shape == (4, 20, 3)
    # The mixture mean is the weighted member mean in raw units.
    with torch.no_grad():
        means = [s.mean_and_std(v)[0] for s in mixture.member_scorers()]
    torch.testing.assert_close(mean, 0.75 * means[0] + 0.25 * means[1], atol=1e-4, rtol=1e-5)


def test_given_weights_keep_ratios() -> None:
    from training.mixture import MemberEntry

    entries = [MemberEntry(f"m{i}", "x", "y", w, {}) for i, w in enumerate((0.6, 0.2, 0.0))]
    new = with_given_weight(entries, 0.2)
    assert [e.weight for e in new] == pytest.approx([0.6, 0.2, 0.2])
    with pytest.raises(ArtifactError, match=r"member weight must be in \(0, 1\), got 1.5"):
        with_given_weight(entries, 1.5)


def test_load_mixture_verifies_sha256(tmp_path: Path) -> None:
    path, members = _mixture(tmp_path)
    weights = members[1] / "model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(
        ArtifactError,
        match=r"member-001/model.safetensors: sha256 does not match "
        r"mixture.json \(member changed\)",
    ):
        load_mixture(path)


def test_member_errors(tmp_path: Path) -> None:
    with pytest.raises(ArtifactError, match=r"not a model member \(model.json missing\)"):
        load_member(tmp_path)
    member = _member(tmp_path, "m", 1, "diag", 1.0)
    with pytest.raises(ArtifactError, match=r"member folder already exists"):
        _member(tmp_path, "m", 1, "diag", 1.0)
    card = json.loads((member / "model.json").read_text())
    card["architecture"]["hidden_size"] = 9
    (member / "model.json").write_text(json.dumps(card))
    with pytest.raises(ArtifactError, match=r"weights do not fit the architecture"):
        load_member(member)
    (tmp_path / "mixture.json").write_text(
        json.dumps(
            {
                "format": "forcewatch-mixture",
                "format_version": 1,
                "weighting": "data_share",
                "members": [],
            }
        )
    )
    with pytest.raises(ArtifactError, match=r"'members' must be a non-empty list"):
        load_mixture(tmp_path / "mixture.json")


def test_raw_unit_scores_match_torch_distributions_in_raw_units(tmp_path: Path) -> None:
    """Member and mixture scores against MixtureSameFamily built directly in SI units.

    Independent of `log_prob` and of the Jacobian term: the raw-unit Gaussian has mean
    target_mean + std * mu and precision S^-1 U^T U S^-1 (S = diag(target_std)).
    """
    path, _ = _mixture(tmp_path)
    mixture = load_mixture(path)
    torch.manual_seed(1)
    v = torch.randn(3, 20, 6, dtype=torch.float64) * 0.1
    f = torch.randn(3, 20, 3, dtype=torch.float64) * 2 + torch.tensor([0.0, 0.0, 11.0])
    raw_scores = []
    for model, card in zip(mixture.models, mixture.cards, strict=True):
        n = {k: torch.tensor(x, dtype=torch.float64) for k, x in card["normalization"].items()}
        with torch.no_grad():
            p = model.double()((v - n["input_mean"]) / n["input_std"])
        s_inv = torch.diag(1.0 / n["target_std"])
        u = p.precision_factor
        precision = s_inv @ u.transpose(-1, -2) @ u @ s_inv
        dist = torch.distributions.MixtureSameFamily(
            torch.distributions.Categorical(logits=p.log_weights),
            torch.distributions.MultivariateNormal(
                n["target_mean"] + p.means * n["target_std"], precision_matrix=precision
            ),
        )
        raw_scores.append(dist.log_prob(f).sum(dim=1))  # type: ignore[no-untyped-call]
        model.float()
    expected = torch.stack(raw_scores, dim=-1)
    with torch.no_grad():
        score, member_scores, _, _ = mixture.scorer()(v.float(), f.float())
    torch.testing.assert_close(member_scores.double(), expected, atol=2e-3, rtol=1e-5)
    weights = torch.tensor(mixture.weights, dtype=torch.float64)
    sum_rule = torch.logsumexp(expected + weights.log(), dim=-1)
    torch.testing.assert_close(score.double(), sum_rule, atol=2e-3, rtol=1e-5)
