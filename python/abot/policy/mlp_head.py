"""The behaviour-cloning floor: a plain MLP from the state and the condition tokens straight to
the chunk, trained with a masked mean-squared error (no noise, no time, one forward pass).

The condition tokens are read by a few learned queries in one attention layer (the only way to
give an MLP a variable number of tokens without averaging away the one that matters, e.g. the
privileged-state token among the instruction's words); the pooled queries and the state go
through ``depth`` GELU layers of ``width``.
"""

from __future__ import annotations

import torch
from torch import nn

from abot_core.codec import UNIFIED_DIM


class MLPHead(nn.Module):
    """(state (B, S), cond (B, L, C), cond_mask (B, L)) → chunk (B, H, A)."""

    def __init__(
        self,
        cond_dim: int,
        horizon: int,
        state_dim: int = UNIFIED_DIM,
        action_dim: int = UNIFIED_DIM,
        width: int = 512,
        depth: int = 3,
        queries: int = 4,
        heads: int = 4,
    ) -> None:
        super().__init__()
        if cond_dim % heads:
            raise ValueError(f"cond_dim {cond_dim} is not a multiple of heads {heads}")
        self.horizon, self.action_dim = horizon, action_dim
        self.norm = nn.LayerNorm(cond_dim, eps=1e-6)
        self.queries = nn.Parameter(torch.randn(queries, cond_dim) * 0.02)
        self.pool = nn.MultiheadAttention(cond_dim, heads, batch_first=True)
        layers: list[nn.Module] = []
        d = queries * cond_dim + state_dim
        for _ in range(depth):
            layers += [nn.Linear(d, width), nn.GELU()]
            d = width
        self.net = nn.Sequential(*layers, nn.Linear(d, horizon * action_dim))

    def forward(
        self, state: torch.Tensor, cond: torch.Tensor, cond_mask: torch.Tensor | None
    ) -> torch.Tensor:
        kv = self.norm(cond)
        q = self.queries[None].expand(len(cond), -1, -1)
        pad = None if cond_mask is None else ~cond_mask.bool()
        pooled, _ = self.pool(q, kv, kv, key_padding_mask=pad, need_weights=False)
        x = torch.cat([pooled.flatten(1), state], dim=1)
        return self.net(x).view(len(x), self.horizon, self.action_dim)

    def loss(
        self,
        actions: torch.Tensor,
        mask: torch.Tensor,
        state: torch.Tensor,
        cond: torch.Tensor,
        cond_mask: torch.Tensor | None,
    ) -> torch.Tensor:
        """Mean squared error over the entries ``mask`` (B, H, A) marks."""
        m = mask.to(actions.dtype)
        err = self(state, cond, cond_mask) - actions
        return (err.square() * m).sum() / m.sum().clamp_min(1.0)
