"""The FAST token head for stage-1 pre-training: a small causal transformer over FAST tokens
(from :mod:`abot_core.fast`) that cross-attends to the policy's condition tokens. Trained with
cross-entropy; decoded greedily. Turning tokens back into actions goes through the tokenizer's
relaxed decode, whose validity flags the caller counts (a failed decode is reported, never
replaced by a zero action)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from abot_core.codec import UNIFIED_DIM

PAD = -1


class FastHead(nn.Module):
    """Args: cond_dim (condition width), vocab (FAST ids 0..vocab-1), max_len (longest token
    sequence, EOS excluded), width, depth, heads."""

    def __init__(
        self,
        cond_dim: int,
        vocab: int,
        max_len: int,
        width: int = 128,
        depth: int = 2,
        heads: int = 4,
    ) -> None:
        super().__init__()
        self.vocab, self.max_len = vocab, max_len
        self.bos, self.eos = vocab, vocab + 1
        self.embed = nn.Embedding(vocab + 2, width)
        self.pos = nn.Parameter(torch.randn(max_len + 1, width) * 0.02)
        self.cond = nn.Linear(cond_dim, width)
        layer = nn.TransformerDecoderLayer(
            width,
            heads,
            4 * width,
            dropout=0.0,
            activation="gelu",
            batch_first=True,
            norm_first=True,
        )
        self.decoder = nn.TransformerDecoder(layer, depth)
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, vocab + 2)

    def _logits(
        self, seq: torch.Tensor, cond: torch.Tensor, cond_mask: torch.Tensor
    ) -> torch.Tensor:
        n = seq.shape[1]
        causal = torch.triu(torch.full((n, n), float("-inf"), device=seq.device), 1)
        x = self.embed(seq) + self.pos[:n]
        x = self.decoder(
            x, self.cond(cond), tgt_mask=causal, memory_key_padding_mask=~cond_mask.bool()
        )
        return self.out(self.norm(x))

    def targets(
        self, tokens: Sequence[Sequence[int]], device: torch.device | str = "cpu"
    ) -> torch.Tensor:
        """(B, max_len + 1) targets: each sequence (cut to max_len) then EOS, padded with -1."""
        out = torch.full((len(tokens), self.max_len + 1), PAD, dtype=torch.long)
        for i, t in enumerate(tokens):
            t = list(t)[: self.max_len] + [self.eos]
            out[i, : len(t)] = torch.tensor(t, dtype=torch.long)
        return out.to(device)

    def loss(
        self, targets: torch.Tensor, cond: torch.Tensor, cond_mask: torch.Tensor
    ) -> torch.Tensor:
        """Mean next-token cross-entropy; ``targets`` from :meth:`targets`."""
        bos = torch.full((len(targets), 1), self.bos, dtype=torch.long, device=targets.device)
        inputs = torch.cat([bos, targets[:, :-1].clamp_min(0)], dim=1)
        logits = self._logits(inputs, cond, cond_mask)
        return nn.functional.cross_entropy(
            logits.flatten(0, 1), targets.flatten(), ignore_index=PAD
        )

    @torch.no_grad()
    def generate(self, cond: torch.Tensor, cond_mask: torch.Tensor) -> list[list[int]]:
        """Greedy sequences (EOS removed); a sequence that never emits EOS stops at max_len.
        BOS/EOS predicted in the middle are kept as out-of-vocabulary ids for decode to flag."""
        b = len(cond)
        seq = torch.full((b, 1), self.bos, dtype=torch.long, device=cond.device)
        done = torch.zeros(b, dtype=torch.bool, device=cond.device)
        for _ in range(self.max_len):
            nxt = self._logits(seq, cond, cond_mask)[:, -1].argmax(-1)
            nxt = torch.where(done, torch.full_like(nxt, self.eos), nxt)
            seq = torch.cat([seq, nxt[:, None]], dim=1)
            done |= nxt == self.eos
            if bool(done.all()):
                break
        out = []
        for row in seq[:, 1:].tolist():
            out.append(row[: row.index(self.eos)] if self.eos in row else row)
        return out


def decode_tokens(
    tokenizer: object, tokens: Sequence[Sequence[int]], horizon: int, dim: int = UNIFIED_DIM
) -> tuple[np.ndarray, np.ndarray]:
    """Actions (B, H, dim) and validity (B,) from the tokenizer's relaxed decode; invalid chunks
    are returned as decoded (padded/truncated) and must be counted, not trusted."""
    return tokenizer.decode([list(t) for t in tokens], horizon, dim, strict=False)  # type: ignore[attr-defined]
