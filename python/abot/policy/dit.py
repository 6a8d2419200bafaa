"""The DiT action expert.

Tokens are ``[state token, n learned future tokens, H action tokens]``; the action tokens get a
learned position embedding. Each block modulates its inputs with AdaLN from the denoising time
and the state (zero-initialised gates, so a fresh block is the identity), then attends —
cross-attention to the condition tokens in even blocks, self-attention over the sequence in odd
ones — and applies a GELU-tanh MLP. The action tokens are projected back to the 14 unified dims.

The condition tokens are layer-normalised once before the blocks read them: providers differ
in scale by an order of magnitude (learned word embeddings ≈ 11 at initialisation, a state MLP
≈ 2, a VLM's hidden states far more), and unnormalised the largest dominates every attention
logit. The state enters the AdaLN conditioning as well as the sequence, so that every block,
not only the self-attention ones, is modulated by it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.utils.checkpoint import checkpoint

from abot.policy.config import SIZES
from abot_core.codec import UNIFIED_DIM


@dataclass(frozen=True)
class DiTConfig:
    """Sizes of the action expert."""

    width: int = 256
    depth: int = 6
    heads: int = 4
    horizon: int = 16
    action_dim: int = UNIFIED_DIM
    state_dim: int = UNIFIED_DIM
    cond_dim: int = 256
    future_tokens: int = 4
    mlp_ratio: float = 4.0
    dropout: float = 0.0

    def __post_init__(self) -> None:
        if self.width % self.heads:
            raise ValueError(
                f"DiTConfig: width {self.width} is not a multiple of heads {self.heads}"
            )
        for name in ("width", "depth", "heads", "horizon", "action_dim", "state_dim", "cond_dim"):
            if getattr(self, name) < 1:
                raise ValueError(f"DiTConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.future_tokens < 0 or not 0.0 <= self.dropout < 1.0:
            raise ValueError(
                f"DiTConfig: future_tokens must be >= 0 and dropout in [0, 1), got "
                f"{self.future_tokens} and {self.dropout}"
            )


# Named sizes: "tiny" for tests, "small" for the CPU demo (sized to train in minutes on 2 cores:
# width 256 / depth 6 took 1.6 s per batch of 64 here), "base" the report's ≈ 0.16 B expert.
CONFIGS: dict[str, DiTConfig] = {
    "tiny": DiTConfig(width=64, depth=2, heads=4, cond_dim=64, future_tokens=2),
    "small": DiTConfig(width=128, depth=4, heads=4, cond_dim=128, future_tokens=4),
    "base": DiTConfig(width=768, depth=16, heads=12, cond_dim=768, future_tokens=32),
}
assert tuple(CONFIGS) == SIZES


def timestep_embedding(tau: torch.Tensor, dim: int, scale: float = 1000.0) -> torch.Tensor:
    """Sinusoidal embedding (B, dim) of continuous times tau (B,) in [0, 1]."""
    half = dim // 2
    freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, device=tau.device) / half)
    args = scale * tau.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    return nn.functional.pad(emb, (0, dim % 2))


class Block(nn.Module):
    """AdaLN-modulated attention (cross or self) and MLP."""

    def __init__(self, cfg: DiTConfig, cross: bool) -> None:
        super().__init__()
        w = cfg.width
        self.cross = cross
        self.norm1 = nn.LayerNorm(w, elementwise_affine=False, eps=1e-6)
        self.norm2 = nn.LayerNorm(w, elementwise_affine=False, eps=1e-6)
        self.attn = nn.MultiheadAttention(
            w,
            cfg.heads,
            dropout=cfg.dropout,
            batch_first=True,
            kdim=cfg.cond_dim if cross else w,
            vdim=cfg.cond_dim if cross else w,
        )
        hidden = int(w * cfg.mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(w, hidden),
            nn.GELU(approximate="tanh"),
            nn.Dropout(cfg.dropout),
            nn.Linear(hidden, w),
        )
        ada = nn.Linear(w, 6 * w)
        self.ada = nn.Sequential(nn.SiLU(), ada)
        nn.init.zeros_(ada.weight)
        nn.init.zeros_(ada.bias)

    def forward(
        self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, cond_pad: torch.Tensor | None
    ) -> torch.Tensor:
        # x (B·k, S, W); t (B·k, W); cond (B, L, C); cond_pad (B, L) True where padded
        s1, g1, b1, s2, g2, b2 = self.ada(t)[:, None].chunk(6, dim=-1)
        h = self.norm1(x) * (1 + s1) + b1
        if self.cross:
            # Each query attends on its own, so the k draws of a sample can share one pass
            # over its condition as one longer query sequence: the keys and values of the
            # condition, the step's largest matmuls, are then computed once, not k times.
            b, s, w = h.shape
            q = h.reshape(len(cond), -1, w)
            out, _ = self.attn(q, cond, cond, key_padding_mask=cond_pad, need_weights=False)
            out = out.reshape(b, s, w)
        else:
            out, _ = self.attn(h, h, h, need_weights=False)
        x = x + g1 * out
        h = self.norm2(x) * (1 + s2) + b2
        return x + g2 * self.mlp(h)


class ActionExpert(nn.Module):
    """Predicts a (B, H, action_dim) output from a noisy chunk, the time, the state and the
    condition tokens; what the output means (clean chunk or velocity) is the flow head's."""

    def __init__(self, cfg: DiTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w = cfg.width
        self.state_in = nn.Linear(cfg.state_dim, w)
        self.action_in = nn.Linear(cfg.action_dim, w)
        self.future = nn.Parameter(torch.randn(cfg.future_tokens, w) * 0.02)
        self.pos = nn.Parameter(torch.randn(cfg.horizon, w) * 0.02)
        self.time = nn.Sequential(nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w))
        self.state_ada = nn.Linear(cfg.state_dim, w)
        self.cond_norm = nn.LayerNorm(cfg.cond_dim, eps=1e-6)
        self.blocks = nn.ModuleList(Block(cfg, cross=i % 2 == 0) for i in range(cfg.depth))
        self.norm = nn.LayerNorm(w, elementwise_affine=False, eps=1e-6)
        ada_out = nn.Linear(w, 2 * w)
        self.ada_out = nn.Sequential(nn.SiLU(), ada_out)
        self.out = nn.Linear(w, cfg.action_dim)
        for layer in (ada_out, self.out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)
        # Recompute each block's activations in the backward pass instead of keeping them.
        self.grad_checkpointing = False

    def forward(
        self,
        noisy: torch.Tensor,
        tau: torch.Tensor,
        state: torch.Tensor,
        cond: torch.Tensor,
        cond_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """noisy (B, H, A), tau (B,), state (B, S), cond (B', L, C), cond_mask (B', L) True where
        a token is real; returns (B, H, A). B' may divide B: then each condition row serves
        B / B' consecutive rows of noisy (the flow head's draws of one sample)."""
        b, h, _ = noisy.shape
        if h != self.cfg.horizon:
            raise ValueError(f"noisy: horizon {h}, the expert was built for {self.cfg.horizon}")
        if len(cond) == 0 or b % len(cond):
            raise ValueError(f"cond: {len(cond)} rows, expected a divisor of noisy's {b}")
        t = self.time(timestep_embedding(tau, self.cfg.width)) + self.state_ada(state)
        cond = self.cond_norm(cond)
        tokens = torch.cat(
            [
                self.state_in(state)[:, None],
                self.future[None].expand(b, -1, -1),
                self.action_in(noisy) + self.pos[None],
            ],
            dim=1,
        )  # (B, 1 + F + H, W)
        pad = None if cond_mask is None else ~cond_mask.bool()
        for block in self.blocks:
            if self.grad_checkpointing and torch.is_grad_enabled():
                tokens = checkpoint(block, tokens, t, cond, pad, use_reentrant=False)
            else:
                tokens = block(tokens, t, cond, pad)
        shift, scale = self.ada_out(t)[:, None].chunk(2, dim=-1)
        x = self.norm(tokens[:, -h:]) * (1 + scale) + shift
        return self.out(x)
