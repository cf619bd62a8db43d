"""The GRU of one member group in the fused graph: block weights, one GRU node per layer."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from export.builder.fused_weights import GruMember, fuse_grus, split_directions


class FusedGru(nn.Module):
    """Time-major GRU of a member group: raw x (L, B, I) -> features (T, B, 2 Hs), [fwd, bwd].

    tail None: every layer is bidirectional over all L steps (T = L). tail S: the last layer's
    backward pass runs over the newest S steps only (T = S), which is all that a score of the
    newest S steps reads, as a backward state at step t depends on steps t..L-1 only; with S = 1
    it is one GRU step. The last layer is then two GRU nodes, a forward and a backward one.
    """

    def __init__(self, members: Sequence[GruMember], tail: int | None = None) -> None:
        super().__init__()
        layers = fuse_grus(members)
        self.tail = tail
        self.hidden = layers[0].hidden_size
        if tail is None:
            self.layers = nn.ModuleList(layers)
            self.last = nn.ModuleList()
        else:
            self.layers = nn.ModuleList(layers[:-1])
            self.last = nn.ModuleList(split_directions(layers[-1]))

    def parts(self, x: Tensor) -> list[Tensor]:
        """Features of x (L, B, I) in raw units (normalisation is in the weights): [(T, B, 2 Hs)],
        or [forward (S, B, Hs), backward (S, B, Hs)] with a tail, to concatenate."""
        for layer in self.layers:
            x = layer(x)[0]
        if self.tail is None:
            return [x]
        s = self.tail
        forward, backward = self.last[0], self.last[1]
        if s == 1:  # the final states Y_h (1, B, Hs): no Transpose/Reshape/Slice of Y
            return [forward(x)[1], backward(x[-1:])[1]]
        bwd = backward(torch.flip(x[-s:], (0,)))[0]
        return [forward(x)[0][-s:], torch.flip(bwd, (0,))]

    def forward(self, x: Tensor) -> Tensor:
        """(T, B, 2 Hs) features of x (L, B, I), [forward, backward] units."""
        parts = self.parts(x)
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=-1)
