"""Scorers in raw units: one member, or a whole mixture by the sum rule in log space.

Members may have different normalisations, so each member's density is computed in raw force
units: log p_raw = log p_norm - sum_d log target_std_d. Normalisation lives in buffers, so the
export stage can trace these modules into one graph. A member conditioned on command channels
(e.g. target_force.z) takes a raw `command` (B, L, C) next to velocity; the model then reads
concat(normalised velocity, normalised command). All members of a mixture share the same command
channels (none, or the same list).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn

from training.density import log_prob, mean_and_std
from training.errors import ArtifactError, TrainingError
from training.model import ForceMDN


def _buffer(values: Sequence[float]) -> Tensor:
    return torch.tensor([float(v) for v in values], dtype=torch.float32)


class MemberScorer(nn.Module):
    """A member with its normalisation; raw velocity (B, L, 6), force (B, L, D) [SI units] and,
    when `command_names` is not empty, command (B, L, C) [raw units, e.g. N]."""

    input_mean: Tensor
    input_std: Tensor
    target_mean: Tensor
    target_std: Tensor
    command_mean: Tensor
    command_std: Tensor
    log_jacobian: Tensor

    def __init__(
        self,
        model: ForceMDN,
        normalization: dict[str, Any],
        command_names: Sequence[str] = (),
    ) -> None:
        super().__init__()
        self.model = model
        self.command_names: tuple[str, ...] = tuple(command_names)
        n_cmd = len(self.command_names)
        cmd_mean = list(normalization.get("command_mean", [])) if n_cmd else []
        cmd_std = list(normalization.get("command_std", [])) if n_cmd else []
        if len(cmd_mean) != n_cmd or len(cmd_std) != n_cmd:
            raise ArtifactError(
                f"normalization has {len(cmd_mean)} command statistics for the "
                f"{n_cmd} command channels {list(self.command_names)}"
            )
        expected = len(normalization["input_mean"]) + n_cmd
        if model.input_dim != expected:
            raise ArtifactError(
                f"model reads {model.input_dim} input channels, but velocity and command "
                f"{list(self.command_names)} give {expected}"
            )
        self.register_buffer("input_mean", _buffer(normalization["input_mean"]))
        self.register_buffer("input_std", _buffer(normalization["input_std"]))
        self.register_buffer("target_mean", _buffer(normalization["target_mean"]))
        self.register_buffer("target_std", _buffer(normalization["target_std"]))
        self.register_buffer("command_mean", _buffer(cmd_mean))
        self.register_buffer("command_std", _buffer(cmd_std))
        self.register_buffer("log_jacobian", torch.log(self.target_std).sum())

    def _params(self, velocity: Tensor, command: Tensor | None) -> Any:
        """Mixture parameters from raw velocity (B, L, 6) and command (B, L, C) or None."""
        x = (velocity - self.input_mean) / self.input_std
        if self.command_names:
            if command is None:
                raise TrainingError(
                    f"the member is conditioned on {list(self.command_names)}: "
                    "pass command (B, L, C) in raw units"
                )
            x = torch.cat([x, (command - self.command_mean) / self.command_std], dim=-1)
        return self.model(x)

    def forward(self, velocity: Tensor, force: Tensor, command: Tensor | None = None) -> Tensor:
        """(B, L) log p(force_t | velocity [, command] window) per step in raw force units.

        command is ignored by a member without command channels.
        """
        params = self._params(velocity, command)
        force_norm = (force - self.target_mean) / self.target_std
        return log_prob(params, force_norm) - self.log_jacobian

    def mean_and_std(
        self, velocity: Tensor, command: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Predicted force mean and marginal std (B, L, D) in raw units [N]."""
        mean, std = mean_and_std(self._params(velocity, command))
        return mean * self.target_std + self.target_mean, std * self.target_std

    def outputs(
        self, velocity: Tensor, force: Tensor, command: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """(log p per step (B, L), mean (B, L, D), std (B, L, D)) from one GRU pass, raw units."""
        params = self._params(velocity, command)
        log_p = log_prob(params, (force - self.target_mean) / self.target_std) - self.log_jacobian
        mean, std = mean_and_std(params)
        return log_p, mean * self.target_std + self.target_mean, std * self.target_std


def check_same_commands(members: Sequence[MemberScorer]) -> tuple[str, ...]:
    """The command channels all members share; ArtifactError naming the first that differs."""
    if not members:
        raise ArtifactError("a mixture needs at least one member")
    first = members[0].command_names
    for i, m in enumerate(members[1:], start=1):
        if m.command_names != first:
            raise ArtifactError(
                f"mixture members must share their command channels: member 0 has "
                f"{list(first)}, member {i} has {list(m.command_names)}"
            )
    return first


class MixtureScorer(nn.Module):
    """The sum rule over members: p(window) = sum_m w_m p_m(window), in log space.

    forward(velocity (B, L, 6), force (B, L, D), command (B, L, C) or None) in raw units returns
    score (B,) = logsumexp_m(log w_m + member_scores), member_scores (B, M) = sum_t log
    p_m(force_t) over the newest `score_steps` steps t of the window (None: all L), and the
    predicted mean and std (B, L, D) of the weight-averaged per-step mixture. command is
    required when the members have command channels (`command_names`).

    Scoring only the newest steps: a new disturbance enters the window at its last step, so a
    score over few steps sees it with the noise of few steps instead of L.
    """

    def __init__(
        self,
        members: Sequence[MemberScorer],
        weights: Sequence[float],
        score_steps: int | None = None,
    ) -> None:
        super().__init__()
        if score_steps is not None and score_steps < 1:
            raise ValueError(f"score_steps must be >= 1, got {score_steps}")
        self.score_steps = score_steps
        self.command_names: tuple[str, ...] = check_same_commands(members)
        self.members = nn.ModuleList(members)
        self._typed_members = tuple(members)
        w = torch.tensor([float(x) for x in weights], dtype=torch.float32)
        self.register_buffer("log_weights", torch.log(w / w.sum()))

    log_weights: Tensor

    def member_list(self) -> list[MemberScorer]:
        """The members, typed."""
        return list(self._typed_members)

    def forward(
        self, velocity: Tensor, force: Tensor, command: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(score (B,), member_scores (B, M), mean (B, L, D), std (B, L, D)), raw units."""
        log_w = self.log_weights
        w = torch.exp(log_w)
        scores: list[Tensor] = []
        mean = torch.zeros_like(force)
        second = torch.zeros_like(force)
        for i, member in enumerate(self.member_list()):
            log_p, m, s = member.outputs(velocity, force, command)
            scores.append(
                log_p.sum(dim=1)
                if self.score_steps is None
                else log_p[:, -self.score_steps :].sum(dim=1)
            )
            mean = mean + w[i] * m
            second = second + w[i] * (s * s + m * m)
        member_scores = torch.stack(scores, dim=-1)
        score = torch.logsumexp(member_scores + log_w, dim=-1)
        std = torch.sqrt(torch.clamp(second - mean * mean, min=1e-12))
        return score, member_scores, mean, std

    def mean_and_std(
        self, velocity: Tensor, command: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Mean and std (B, L, D) of sum_m w_m p_m(force_t) per step, raw units."""
        log_w = self.log_weights
        w = torch.exp(log_w)
        mean = torch.zeros_like(velocity[..., :1])  # broadcasts to (B, L, D)
        second = torch.zeros_like(velocity[..., :1])
        for i, member in enumerate(self.member_list()):
            m, s = member.mean_and_std(velocity, command)
            mean = mean + w[i] * m
            second = second + w[i] * (s * s + m * m)
        return mean, torch.sqrt(torch.clamp(second - mean * mean, min=1e-12))
