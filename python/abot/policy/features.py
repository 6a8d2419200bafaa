"""Condition tokens for the action expert, behind one interface.

A :class:`FeatureProvider` turns a batch (the loader's keys: ``observation.images.<cam>``
(B, 3, H, W) uint8, ``camera_mask`` (B, C), ``instruction`` list[str], ``observation.state``
(B, 14)) into condition tokens (B, L, dim) and a mask (B, L), True where a token is real.

- :class:`EmbeddedFeatures` — the CPU default, nothing to download: a small CNN trained from
  scratch per camera (an 8×8 grid of tokens each), a learned embedding of the instruction's
  words, and optionally one token of the low-dimensional state.
- :class:`abot.policy.vlm.VLMFeatures` — a Hugging Face Qwen3-VL read from a local folder.
- :class:`Fused3D` — any provider plus a pluggable 3D encoder, fused by single-layer
  cross-attention (provider tokens as queries), concatenation or a Q-Former.
"""

from __future__ import annotations

import abc
import re
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from abot.keys import IMAGE_PREFIX, NATIVE_STATE, STATE
from abot_core.codec import UNIFIED_DIM

_WORD = re.compile(r"[a-z0-9]+")
# Native states mix metres, radians, quaternion parts and 0-1 grippers; 1 cm (or 0.01 of a
# unit) is well below what any of them needs resolved and bounds the standardised input.
NATIVE_STD_FLOOR = 0.01


def words(text: str) -> list[str]:
    """Lower-case alphanumeric words of an instruction."""
    return _WORD.findall(text.lower())


class FeatureProvider(nn.Module, abc.ABC):
    """Condition tokens of a batch; subclasses set ``dim`` and implement ``forward``."""

    dim: int

    @abc.abstractmethod
    def forward(self, batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, L, dim) tokens and the (B, L) mask, True where a token is real."""


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator | None) -> torch.Tensor:
    """Shifts each image by up to ``pad`` pixels (edge padding, then a random crop), the usual
    augmentation for behaviour cloning from small images. Off by default: with fixed cameras
    it cost 7-10 points on the MetaWorld demo (docs/results.md)."""
    b, _, h, w = images.shape
    x = nn.functional.pad(images, (pad, pad, pad, pad), mode="replicate")
    dx = torch.randint(0, 2 * pad + 1, (b,), generator=generator, device="cpu")
    dy = torch.randint(0, 2 * pad + 1, (b,), generator=generator, device="cpu")
    rows = (dy[:, None] + torch.arange(h)[None]).to(images.device)  # (B, H)
    cols = (dx[:, None] + torch.arange(w)[None]).to(images.device)
    idx_b = torch.arange(b, device=images.device)[:, None, None]
    return x.permute(0, 2, 3, 1)[idx_b, rows[:, :, None], cols[:, None, :]].permute(0, 3, 1, 2)


class ImageEncoder(nn.Module):
    """(B, 3, H, W) uint8 → (B, 64, dim): four convolutions, three of stride 2, pooled to an
    8×8 grid."""

    def __init__(self, dim: int, channels: int = 32) -> None:
        super().__init__()
        c = channels
        layers: list[nn.Module] = []
        for cin, cout in ((3, c), (c, 2 * c), (2 * c, 4 * c), (4 * c, 4 * c)):
            layers += [
                nn.Conv2d(cin, cout, 3, stride=2 if cin != 4 * c else 1, padding=1),
                nn.GroupNorm(8, cout),
                nn.GELU(),
            ]
        self.net = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(8), nn.Conv2d(4 * c, dim, 1))
        self.pos = nn.Parameter(torch.randn(64, dim) * 0.02)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        # Channels-last runs the CPU convolutions about a tenth faster (docs/benchmarks.md).
        x = (images.float() / 255.0 - 0.5).contiguous(memory_format=torch.channels_last)
        x = self.net(x)  # (B, dim, 8, 8)
        return x.flatten(2).transpose(1, 2) + self.pos


class EmbeddedFeatures(FeatureProvider):
    """The embedded CPU default.

    Args:
        cameras: camera names to encode (each gets its own CNN and a camera embedding).
        vocabulary: the instruction words known to the embedding (others map to one unknown
            id); build it with :func:`vocabulary` from the training tasks.
        dim: token width.
        max_words: instruction tokens kept.
        state_token: also one token of the (normalised) low-dimensional state.
        native_state: width of the source's own state vector (``observation.native_state``)
            to add as one more token, through a small MLP (0 off): the privileged-state
            variant, e.g. MetaWorld's 39-D observation with the objects' poses. It is
            standardised with statistics kept in the weights (:meth:`set_native_stats`).
        shift: random-shift augmentation in pixels while training (0 off).
    """

    # Buffers, registered only with a native state; declared so that they read as tensors.
    native_mean: torch.Tensor
    native_scale: torch.Tensor

    def __init__(
        self,
        cameras: Sequence[str],
        vocabulary: Sequence[str],
        dim: int = 256,
        max_words: int = 16,
        state_token: bool = False,
        state_dim: int = UNIFIED_DIM,
        native_state: int = 0,
        shift: int = 0,
    ) -> None:
        super().__init__()
        self.dim, self.cameras, self.max_words, self.shift = dim, list(cameras), max_words, shift
        self.vocabulary = list(vocabulary)
        self._ids = {w: i + 2 for i, w in enumerate(self.vocabulary)}  # 0 pad, 1 unknown
        self.images = nn.ModuleList(ImageEncoder(dim) for _ in self.cameras)
        self.camera = nn.Parameter(torch.randn(max(len(self.cameras), 1), dim) * 0.02)
        self.embed = nn.Embedding(len(self.vocabulary) + 2, dim, padding_idx=0)
        self.word_pos = nn.Parameter(torch.randn(max_words, dim) * 0.02)
        self.state = nn.Linear(state_dim, dim) if state_token else None
        self.native = (
            nn.Sequential(nn.Linear(native_state, dim), nn.GELU(), nn.Linear(dim, dim))
            if native_state
            else None
        )
        if native_state:
            # Raw observations mix metres, quaternions and 0-1 grippers, and a goal that moves
            # by centimetres is invisible unscaled; buffers travel with the checkpoint.
            self.register_buffer("native_mean", torch.zeros(native_state))
            self.register_buffer("native_scale", torch.ones(native_state))
        self.generator: torch.Generator | None = None  # set by the trainer for reproducibility

    def set_native_stats(self, x: np.ndarray) -> None:
        """Standardise the native state with the mean and std of the training frames ``x``
        (N, width); constant dims (padding among them) map to 0, and no dim is scaled by more
        than 1 / ``NATIVE_STD_FLOOR``: a dim nearly constant in training (an object that
        never moved) would otherwise turn a small change at inference into a huge input."""
        x = np.asarray(x, dtype=np.float64)
        mean, std = x.mean(axis=0), x.std(axis=0)
        scale = np.where(std > 1e-8, 1.0 / np.maximum(std, NATIVE_STD_FLOOR), 0.0)
        self.native_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.native_scale.copy_(torch.as_tensor(scale, dtype=torch.float32))

    def token_ids(self, instructions: Sequence[str]) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, max_words) word ids and their mask."""
        ids = torch.zeros(len(instructions), self.max_words, dtype=torch.long)
        for i, text in enumerate(instructions):
            w = [self._ids.get(x, 1) for x in words(text)][: self.max_words]
            ids[i, : len(w)] = torch.tensor(w, dtype=torch.long)
        return ids, ids != 0

    def forward(self, batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        device = self.word_pos.device
        ids, word_mask = self.token_ids(batch["instruction"])
        ids, word_mask = ids.to(device), word_mask.to(device)
        tokens = [self.embed(ids) + self.word_pos]
        masks = [word_mask]
        cam_mask = batch.get("camera_mask")
        for c, (name, enc) in enumerate(zip(self.cameras, self.images, strict=True)):
            img = batch[IMAGE_PREFIX + name].to(device)
            if self.training and self.shift:
                img = random_shift(img.float(), self.shift, self.generator)
            tokens.append(enc(img) + self.camera[c])
            real = (
                torch.ones(len(img), dtype=torch.bool, device=device)
                if cam_mask is None
                else cam_mask[:, c].to(device).bool()
            )
            masks.append(real[:, None].expand(-1, 64))
        if self.state is not None:
            tokens.append(self.state(batch[STATE].to(device).float())[:, None])
            masks.append(torch.ones(len(ids), 1, dtype=torch.bool, device=device))
        if self.native is not None:
            x = (batch[NATIVE_STATE].to(device).float() - self.native_mean) * self.native_scale
            tokens.append(self.native(x)[:, None])
            masks.append(torch.ones(len(ids), 1, dtype=torch.bool, device=device))
        return torch.cat(tokens, dim=1), torch.cat(masks, dim=1)


def vocabulary(instructions: Sequence[str]) -> list[str]:
    """The sorted words of ``instructions``."""
    return sorted({w for text in instructions for w in words(text)})


FUSIONS = ("cross_attn", "concat", "qformer")


class Fused3D(FeatureProvider):
    """A provider's tokens fused with a 3D encoder's.

    Args:
        base: the 2D / VLM provider.
        encoder: maps the batch to 3D tokens (B, L3, dim3) — VGGT when a user has it, any
            module with that contract otherwise.
        dim3: the 3D tokens' width.
        mode: "cross_attn" (default; one cross-attention layer, the provider's tokens as
            queries, residual), "concat" (projected 3D tokens appended) or "qformer"
            (``queries`` learned queries read the 3D tokens and are appended).
    """

    def __init__(
        self,
        base: FeatureProvider,
        encoder: nn.Module | Callable[[dict[str, Any]], torch.Tensor],
        dim3: int,
        mode: str = "cross_attn",
        heads: int = 4,
        queries: int = 16,
    ) -> None:
        super().__init__()
        if mode not in FUSIONS:
            raise ValueError(f"mode must be one of {FUSIONS}, got {mode!r}")
        self.base, self.encoder, self.mode, self.dim = base, encoder, mode, base.dim
        self.proj = nn.Linear(dim3, base.dim)
        self.norm = nn.LayerNorm(base.dim)
        self.attn = nn.MultiheadAttention(base.dim, heads, batch_first=True)
        self.queries = (
            nn.Parameter(torch.randn(queries, base.dim) * 0.02) if mode == "qformer" else None
        )
        # Zero-initialised output: a fresh fusion leaves the provider's tokens unchanged.
        self.gate = nn.Parameter(torch.zeros(base.dim)) if mode == "cross_attn" else None

    def forward(self, batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        tokens, mask = self.base(batch)
        t3 = self.proj(self.encoder(batch))  # (B, L3, dim)
        b = len(tokens)
        if self.mode == "concat":
            real = torch.ones(b, t3.shape[1], dtype=torch.bool, device=tokens.device)
            return torch.cat([tokens, t3], 1), torch.cat([mask, real], 1)
        if self.mode == "qformer":
            assert self.queries is not None
            q = self.queries[None].expand(b, -1, -1)
            out, _ = self.attn(self.norm(q), t3, t3, need_weights=False)
            real = torch.ones(b, len(self.queries), dtype=torch.bool, device=tokens.device)
            return torch.cat([tokens, q + out], 1), torch.cat([mask, real], 1)
        assert self.gate is not None
        out, _ = self.attn(self.norm(tokens), t3, t3, need_weights=False)
        return tokens + self.gate * out, mask
