"""The whole mixture as one fused module: one GRU per layer and one density for all M members.

`FusedMixtureScorer(mixture)` computes what `training.scorer.MixtureScorer` computes, with the
members side by side instead of one after the other, so the exported graph has one GRU node per
layer and one head and density whatever M is (see `export.builder.fused_weights` for the GRU and
head
layout). What is folded where:
- each member's input normalisation (velocity and command) into its layer-0 GRU rows;
- the force normalisation into the head: means come out centred in raw units, tsd_m * mean,
  and the scale constants carry tsd_m, so the density is computed in raw force units and the
  log-Jacobian needs no term of its own;
- sqrt(2) into the scales, s'' = sqrt(2) * std [N], so 0.5 z^2 + log std = (d / s'')^2 +
  log s'' - log(2) / 2 per channel: no multiply by 0.5 in the graph.
Per step the density works on (L, B, M, K, .) tensors, time-major as the GRU is. Members with
fewer than K components get components of logit PAD_LOGIT (weight exp(-1e30) = 0 exactly in
float32, so logsumexp ignores them), and when any member has a full covariance, diagonal members
get zero off-diagonal entries of U. Scale floor, ceiling and target means are per-member
constants broadcast over the member axis.

Members that cannot share a GRU (different numbers of layers) get one GRU stack per depth,
all feeding the same head and density: the graph then has one GRU node per layer of each depth.
`groups` can also split equally deep members over several GRUs (one per member, say): the
block-diagonal recurrent weights of one GRU cost (sum H_i)^2 per step, M times what the members'
own GRUs cost, which the benchmark weighs against the fewer nodes of one GRU.

`FusedScoreOnly` is the runtime's per-tick graph: score and member_scores only, and with
score_steps S the head, the density and the last GRU layer's backward pass see the newest S
steps only (`export.builder.fused_gru`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, Literal

import torch
from torch import Tensor, nn

from export.builder.fused_gru import FusedGru
from export.builder.fused_weights import GruMember, HeadMember, fuse_heads
from export.errors import ExportError
from training.density import MixtureParams, component_variances
from training.scorer import MemberScorer, MixtureScorer

PAD_LOGIT = -1e30  # logit of a padding component: exp(PAD_LOGIT - max) is exactly 0 in float32
SQRT2 = math.sqrt(2.0)

Fields = tuple[Tensor, Tensor, Tensor, Tensor | None]
GruLayout = Literal["shared", "per_member"]


def gru_groups(members: Sequence[MemberScorer], layout: GruLayout = "shared") -> list[list[int]]:
    """Member indices per GRU: "shared" groups members by GRU depth (in order of first
    appearance), "per_member" gives each member its own GRU."""
    if layout == "per_member":
        return [[i] for i in range(len(members))]
    if layout != "shared":
        raise ExportError(f"GRU layout {layout!r} is not 'shared' or 'per_member'")
    groups: dict[int, list[int]] = {}
    for i, m in enumerate(members):
        groups.setdefault(m.model.config.num_layers, []).append(i)
    return list(groups.values())


def _check_groups(members: Sequence[MemberScorer], groups: Sequence[Sequence[int]]) -> None:
    """ExportError unless `groups` partition the members into groups of equal GRU depth."""
    flat = sorted(i for g in groups for i in g)
    if flat != list(range(len(members))) or any(not g for g in groups):
        raise ExportError(
            f"GRU groups {[list(g) for g in groups]} do not partition members 0..{len(members) - 1}"
        )
    for g in groups:
        depth = members[g[0]].model.config.num_layers
        for i in g:
            if members[i].model.config.num_layers != depth:
                raise ExportError(
                    f"member {i} has {members[i].model.config.num_layers} GRU layers, member "
                    f"{g[0]} of its GRU group has {depth}: members of one GRU must be equally deep"
                )


def _input_stats(member: MemberScorer) -> tuple[Tensor, Tensor]:
    """(mean, std) (6 + C,) of the raw GRU input [velocity, command] of a member."""
    if member.command_names:
        return (
            torch.cat([member.input_mean, member.command_mean]),
            torch.cat([member.input_std, member.command_std]),
        )
    return member.input_mean, member.input_std


class _Fused(nn.Module):
    """GRUs, head and density of a fused mixture; `tail`: the GRUs' backward tail (FusedGru)."""

    target_center: Tensor
    target_shift: Tensor
    scale_gain: Tensor
    scale_offset: Tensor
    sigmoid_mask: Tensor
    off_pick: Tensor
    off_place: Tensor
    off_square: Tensor
    eye: Tensor
    log_weights: Tensor

    def __init__(
        self,
        mixture: MixtureScorer,
        groups: Sequence[Sequence[int]] | None = None,
        tail: int | None = None,
    ) -> None:
        super().__init__()
        members = mixture.member_list()
        groups = gru_groups(members) if groups is None else groups
        _check_groups(members, groups)
        models = [m.model for m in members]
        d = models[0].target_dim
        for i, model in enumerate(models):
            if model.target_dim != d or model.input_dim != models[0].input_dim:
                raise ExportError(
                    f"member {i} reads {model.input_dim} inputs and predicts {model.target_dim} "
                    f"forces, member 0 {models[0].input_dim} and {d}"
                )
        self.command_names = mixture.command_names
        self.score_steps = mixture.score_steps
        self.groups = [list(g) for g in groups]
        self.n_members, self.target_dim = len(members), d
        self.n_components = max(m.config.num_components for m in models)
        full = [m.config.covariance == "full" for m in models]
        self.n_off = d * (d - 1) // 2 if any(full) else 0
        self.log_norm = -0.5 * d * math.log(math.pi)  # per step: -D/2 log(2 pi) + D/2 log 2

        grus: list[FusedGru] = []
        heads: dict[int, HeadMember] = {}
        col = 0
        for g in self.groups:
            gm = [GruMember(models[i].gru, *_input_stats(members[i])) for i in g]
            grus.append(FusedGru(gm, tail))
            total, offset = sum(models[i].config.hidden_size for i in g), 0
            for i in g:
                h = models[i].config.hidden_size
                heads[i] = HeadMember(
                    models[i].head,
                    h,
                    models[i].config.num_components,
                    full[i],
                    col + offset,
                    col + total + offset,
                    members[i].target_std,
                )
                offset += h
            col += 2 * total
        self.grus = nn.ModuleList(grus)
        self._typed_grus = tuple(grus)
        self.gru_hidden = tuple(gru.hidden for gru in grus)
        ordered = [heads[i] for i in range(len(members))]
        self.head = fuse_heads(ordered, col, self.n_components, d, self.n_off, PAD_LOGIT)
        self._register_constants(members)
        self.register_buffer("log_weights", mixture.log_weights.clone())

    def _register_constants(self, members: Sequence[MemberScorer]) -> None:
        """Per-member scale, centring and U-placement constants (buffers)."""
        k, d, p = self.n_components, self.target_dim, self.n_off
        gain, offset, sigmoid = [], [], []
        for m in members:
            cfg, tsd = m.model.config, m.target_std.to(torch.float64)
            floor = cfg.scale_floor
            width = 1.0 if cfg.scale_ceiling is None else cfg.scale_ceiling - floor
            gain.append((SQRT2 * width * tsd).expand(k, d))
            offset.append((SQRT2 * floor * tsd).expand(k, d))
            sigmoid.append(cfg.scale_ceiling is not None)
        self.activation = "sigmoid" if all(sigmoid) else "softplus" if not any(sigmoid) else "mixed"
        centers = torch.stack([m.target_mean for m in members]).unsqueeze(1)  # (M, 1, D)
        self.register_buffer("target_center", centers.clone())
        self.register_buffer("target_shift", (centers - centers[:1]).clone())
        self.register_buffer("scale_gain", torch.stack(gain).float())
        self.register_buffer("scale_offset", torch.stack(offset).float())
        self.register_buffer("sigmoid_mask", torch.tensor(sigmoid).view(-1, 1, 1))
        rows, cols = torch.triu_indices(d, d, offset=1)
        pick, place = torch.zeros(d, max(p, 1)), torch.zeros(max(p, 1), d)
        square = torch.zeros(max(p, 1), d * d)
        for j in range(p):  # z_row += U_row,col d_col: pick d_col, place the product in z_row
            pick[int(cols[j]), j] = 1.0
            place[j, int(rows[j])] = 1.0
            square[j, int(rows[j]) * d + int(cols[j])] = 1.0
        self.register_buffer("off_pick", pick)
        self.register_buffer("off_place", place)
        self.register_buffer("off_square", square)
        self.register_buffer("eye", torch.eye(d))

    def features(self, velocity: Tensor, command: Tensor | None) -> Tensor:
        """(T, B, F) GRU features of raw velocity (B, L, 6) [and command (B, L, C)], time-major;
        T = L, or the newest `tail` steps."""
        x = velocity
        if self.command_names:
            if command is None:
                raise ExportError(
                    f"the mixture is conditioned on {list(self.command_names)}: "
                    "pass command (B, L, C) in raw units"
                )
            x = torch.cat([velocity, command], dim=-1)
        x = x.transpose(0, 1)
        parts = [p for gru in self._typed_grus for p in gru.parts(x)]  # one Concat for all
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)

    def fields(self, features: Tensor) -> Fields:
        """(logit (S, B, M, K, 1), centred mean [N], s'' = sqrt(2) std [N] (S, B, M, K, D),
        off-diagonal U entries (S, B, M, K, P) or None) of features (S, B, F)."""
        m, k, d = self.n_members, self.n_components, self.target_dim
        out = self.head(features).unflatten(-1, (m, k, 1 + 2 * d + self.n_off))
        sizes = [1, d, d] + ([self.n_off] if self.n_off else [])
        parts = torch.split(out, sizes, dim=-1)
        raw = parts[2]
        if self.activation == "softplus":
            act = nn.functional.softplus(raw)
        elif self.activation == "sigmoid":
            act = torch.sigmoid(raw)
        else:
            act = torch.where(self.sigmoid_mask, torch.sigmoid(raw), nn.functional.softplus(raw))
        s2 = act * self.scale_gain + self.scale_offset
        return parts[0], parts[1], s2, parts[3] if self.n_off else None

    def member_scores(self, fields: Fields, force: Tensor) -> Tensor:
        """(B, M) sum of log p_m(force_t) [nat] over the S steps of `fields` and force (B, S, D)."""
        logit, mean_c, s2, off = fields
        if force.shape[1] == 1:  # (B, 1, D) -> (1, B, 1, 1, D) is a Reshape, no Transpose
            force = force.reshape(1, -1, 1, 1, self.target_dim)
        else:
            force = force.transpose(0, 1)[:, :, None, None, :]
        centred = force - self.target_center
        diff = centred - mean_c  # (S, B, M, K, D)
        z = diff / s2  # z / sqrt(2) of the component's standardised force
        if off is not None:
            z = z + torch.matmul(off * torch.matmul(diff, self.off_pick), self.off_place)
        t = (torch.log(s2) + z * z).sum(dim=-1, keepdim=True)
        step = torch.logsumexp(logit - t, dim=-2) - torch.logsumexp(logit, dim=-2)
        return step.sum(dim=(0, 3)) + logit.shape[0] * self.log_norm

    def mean_and_std(self, fields: Fields) -> tuple[Tensor, Tensor]:
        """Mean and std (B, L, D) [N] of the weight-averaged per-step mixture."""
        logit, mean_c, s2, off = fields
        log_q = logit - torch.logsumexp(logit, dim=-2, keepdim=True)
        q = torch.exp(log_q + self.log_weights.view(-1, 1, 1))  # (L, B, M, K, 1)
        if off is None:
            var = 0.5 * s2 * s2
        else:
            d = self.target_dim
            u = (1.0 / s2).unsqueeze(-1) * self.eye
            u = u + torch.unflatten(torch.matmul(off, self.off_square), -1, (d, d))
            var = 0.5 * component_variances(MixtureParams(logit, mean_c, u, -torch.log(s2)))
        rel = mean_c + self.target_shift  # means relative to member 0's target mean
        mean_rel = (q * rel).sum(dim=(2, 3))
        second = (q * (var + rel * rel)).sum(dim=(2, 3))
        std = torch.sqrt(torch.clamp(second - mean_rel * mean_rel, min=1e-12))
        mean = mean_rel + self.target_center[0]
        return mean.transpose(0, 1), std.transpose(0, 1)


class FusedMixtureScorer(_Fused):
    """MixtureScorer's forward as one fused graph (see the module docstring).

    forward(velocity (B, L, 6), force (B, L, D), command (B, L, C) or None) in raw units returns
    score (B,), member_scores (B, M) over the newest `score_steps` steps (None: all L), mean and
    std (B, L, D) [N]. groups: member indices per GRU (default: one GRU per depth).
    """

    def __init__(
        self, mixture: MixtureScorer, groups: Sequence[Sequence[int]] | None = None
    ) -> None:
        super().__init__(mixture, groups)

    def forward(
        self, velocity: Tensor, force: Tensor, command: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(score (B,), member_scores (B, M), mean (B, L, D), std (B, L, D)), raw units."""
        features = self.features(velocity, command)
        fields = self.fields(features)
        if self.score_steps is None:
            scored = fields
        else:  # the head of the scored steps only, so the score graph computes no more
            scored = self.fields(features[-self.score_steps :])
            force = force[:, -self.score_steps :]
        member_scores = self.member_scores(scored, force)
        score = torch.logsumexp(member_scores + self.log_weights, dim=-1)
        mean, std = self.mean_and_std(fields)
        return score, member_scores, mean, std


class FusedScoreOnly(_Fused):
    """The per-tick graph: (score (B,), member_scores (B, M)) of the same inputs, no mean/std.

    With score_steps S the last GRU layer's backward pass, the head and the density run over
    the newest S steps only.
    """

    def __init__(
        self, mixture: MixtureScorer, groups: Sequence[Sequence[int]] | None = None
    ) -> None:
        super().__init__(mixture, groups, mixture.score_steps)

    def forward(
        self, velocity: Tensor, force: Tensor, command: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """(score (B,), member_scores (B, M)) [nat] for raw inputs as FusedMixtureScorer's."""
        fields = self.fields(self.features(velocity, command))
        if self.score_steps is not None:
            force = force[:, -self.score_steps :]
        member_scores = self.member_scores(fields, force)
        return torch.logsumexp(member_scores + self.log_weights, dim=-1), member_scores


def describe(fused: _Fused) -> dict[str, Any]:
    """What bundle.json records about a fused graph: GRU groups and the padded member axis."""
    return {
        "gru_groups": [list(g) for g in fused.groups],
        "gru_hidden": list(fused.gru_hidden),
        "members": fused.n_members,
        "components": fused.n_components,
        "off_diagonal": fused.n_off,
        "scale": fused.activation,
    }
