"""Weight surgery for the fused mixture graph: members' GRUs and heads as block matrices.

Members of one GRU group share one bidirectional GRU per layer whose hidden units are the
members' hidden units side by side (member i at offset o_i, width H_i, total Hs = sum H_i). In
nn.GRU's layout every weight has 3 gate blocks (r, z, n) of Hs rows each; member i's rows of
gate g are g*Hs + o_i ... g*Hs + o_i + H_i. The recurrent weights are block-diagonal, and as
b_hn sits inside r * (W_hn h + b_hn) it stays in bias_hh, member by member, so the fused cell
computes every member's cell exactly (the zero blocks add exact zeros).

Layer 0 reads the raw input x = [velocity, command]: member i's normalisation
(x - mu_i) / sd_i is folded into its rows, W' = W / sd_i and b_ih' = b_ih - W (mu_i / sd_i).
A layer l > 0 reads [forward (Hs), backward (Hs)] of layer l - 1, so member i's columns are its
own forward units (o_i...) and its own backward units (Hs + o_i...).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

GATES = 3  # nn.GRU's r, z, n blocks


@dataclass(frozen=True)
class GruMember:
    """One member's GRU and its layer-0 input normalisation, mean and std (I,)."""

    gru: nn.GRU
    input_mean: Tensor
    input_std: Tensor


def _param(gru: nn.GRU, name: str, rows: int) -> Tensor:
    """A GRU weight or bias in float64; zeros for a bias of a GRU built with bias=False."""
    value = getattr(gru, name, None)
    if not isinstance(value, Tensor):
        return torch.zeros(rows, dtype=torch.float64)
    return value.detach().to(torch.float64)


def fuse_grus(members: Sequence[GruMember]) -> list[nn.GRU]:
    """One single-layer bidirectional, time-major nn.GRU per layer computing every member.

    Hidden size sum H_i; all members must have the same input size and number of layers
    (checked by the caller). Chained, the layers compute what each member's nn.GRU does.
    """
    first = members[0].gru
    hidden = [m.gru.hidden_size for m in members]
    offsets = [sum(hidden[:i]) for i in range(len(hidden))]
    total = sum(hidden)
    layers = []
    for layer in range(first.num_layers):
        n_in = first.input_size if layer == 0 else 2 * total
        fused = nn.GRU(input_size=n_in, hidden_size=total, bidirectional=True)
        for sfx in ("", "_reverse"):
            w_ih = torch.zeros(GATES * total, n_in, dtype=torch.float64)
            w_hh = torch.zeros(GATES * total, total, dtype=torch.float64)
            b_ih = torch.zeros(GATES * total, dtype=torch.float64)
            b_hh = torch.zeros(GATES * total, dtype=torch.float64)
            for m, h, o in zip(members, hidden, offsets, strict=True):
                wi = _param(m.gru, f"weight_ih_l{layer}{sfx}", 0)
                wh = _param(m.gru, f"weight_hh_l{layer}{sfx}", 0)
                bi = _param(m.gru, f"bias_ih_l{layer}{sfx}", GATES * h)
                bh = _param(m.gru, f"bias_hh_l{layer}{sfx}", GATES * h)
                if layer == 0:  # fold (x - mu) / sd into the input rows
                    scale = 1.0 / m.input_std.to(torch.float64)
                    bi = bi - wi @ (m.input_mean.to(torch.float64) * scale)
                    wi = wi * scale
                for g in range(GATES):
                    dst = slice(g * total + o, g * total + o + h)
                    src = slice(g * h, (g + 1) * h)
                    if layer == 0:
                        w_ih[dst] = wi[src]
                    else:
                        w_ih[dst, o : o + h] = wi[src, :h]
                        w_ih[dst, total + o : total + o + h] = wi[src, h:]
                    w_hh[dst, o : o + h] = wh[src]
                    b_ih[dst] = bi[src]
                    b_hh[dst] = bh[src]
            with torch.no_grad():
                getattr(fused, f"weight_ih_l0{sfx}").copy_(w_ih)
                getattr(fused, f"weight_hh_l0{sfx}").copy_(w_hh)
                getattr(fused, f"bias_ih_l0{sfx}").copy_(b_ih)
                getattr(fused, f"bias_hh_l0{sfx}").copy_(b_hh)
        layers.append(fused.eval())
    return layers


def split_directions(gru: nn.GRU) -> tuple[nn.GRU, nn.GRU]:
    """(forward, backward) single-direction GRUs of a single-layer bidirectional GRU; the
    backward one runs forward in time over a time-reversed input."""
    out = []
    for sfx in ("", "_reverse"):
        uni = nn.GRU(input_size=gru.input_size, hidden_size=gru.hidden_size)
        with torch.no_grad():
            for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
                getattr(uni, f"{name}_l0").copy_(getattr(gru, f"{name}_l0{sfx}"))
        out.append(uni.eval())
    return out[0], out[1]


@dataclass(frozen=True)
class HeadMember:
    """One member's MDN head and where its features and outputs go in the fused graph.

    head: Linear(2 H, K (1 + 2 D + P_i)), the layout of training.model.ForceMDN.
    forward_cols / backward_cols: first column of its forward / backward units in the fused
    feature vector; target_std (D,) folds the force normalisation into the head.
    """

    head: nn.Linear
    hidden: int
    components: int
    full: bool
    forward_cols: int
    backward_cols: int
    target_std: Tensor


def fuse_heads(
    members: Sequence[HeadMember],
    n_features: int,
    max_components: int,
    target_dim: int,
    n_off: int,
    pad_logit: float,
) -> nn.Linear:
    """One Linear(n_features, M K F) whose output reshapes to (M, K, F) per step, F = 1 + 2D + P.

    Fields per (member, component): [logit, centred mean (D) in raw units (tsd * mean),
    raw scale (D), off-diagonal U entries (P) divided by sqrt(2) * tsd of their column].
    Components a member lacks get logit `pad_logit` and zeros elsewhere; the off-diagonal
    entries of a diagonal member are zeros, which makes its U diagonal.
    """
    d, k_max = target_dim, max_components
    fields = 1 + 2 * d + n_off
    _, cols = torch.triu_indices(d, d, offset=1)
    out = len(members) * k_max * fields
    weight = torch.zeros(out, n_features, dtype=torch.float64)
    bias = torch.zeros(out, dtype=torch.float64)
    for i, m in enumerate(members):
        w = m.head.weight.detach().to(torch.float64)
        b = m.head.bias.detach().to(torch.float64)
        tsd = m.target_std.to(torch.float64)
        k, h = m.components, m.hidden
        # Source rows of each field, (K, n) each, in ForceMDN's flat layout.
        src_logit = torch.arange(k).unsqueeze(-1)
        src_mean = k + torch.arange(k * d).view(k, d)
        src_scale = k + k * d + torch.arange(k * d).view(k, d)
        gain = [torch.ones(1), tsd, torch.ones(d)]
        sources = [src_logit, src_mean, src_scale]
        if n_off and m.full:
            sources.append(k + 2 * k * d + torch.arange(k * n_off).view(k, n_off))
            gain.append(1.0 / (2.0**0.5 * tsd[cols]))
        for comp in range(k_max):
            base = (i * k_max + comp) * fields
            if comp >= k:
                bias[base] = pad_logit
                continue
            field = 0
            for src, g in zip(sources, gain, strict=True):
                for j, r in enumerate(src[comp].tolist()):
                    dst = base + field + j
                    weight[dst, m.forward_cols : m.forward_cols + h] = w[r, :h] * g[j]
                    weight[dst, m.backward_cols : m.backward_cols + h] = w[r, h:] * g[j]
                    bias[dst] = b[r] * g[j]
                field += src.shape[1]
    fused = nn.Linear(n_features, out)
    with torch.no_grad():
        fused.weight.copy_(weight)
        fused.bias.copy_(bias)
    return fused.eval()
