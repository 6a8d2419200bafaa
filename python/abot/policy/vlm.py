"""The Hugging Face VLM feature provider: Qwen3-VL (transformers) read from a local folder.

Each sample's prompt is one image placeholder per camera followed by the instruction; the
processor turns it into token ids and patches. The condition tokens are the hidden states of

- ``layer="last"``: the last layer (ABot-M0's default),
- ``layer="intermediate"``: the layer at ≈ 70 % depth,
- ``layer="all"``: every layer's output concatenated along the feature axis,

of every prompt token, or — with ``action_queries`` > 0 — only of that many learned query
embeddings appended after the prompt (the report's 64 action queries).

The processor's work (prompt, image resize and patching, tokenisation) is :class:`VLMInputs`,
which the trainer runs in the loader's workers: a training batch reaches the step as tensors
(``vlm.*`` keys). A batch without them (inference) is processed on the spot, the same way.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from torch import nn

from abot.keys import IMAGE_PREFIX
from abot.policy.features import FeatureProvider

if TYPE_CHECKING:
    from transformers import Qwen3VLModel

LAYERS = ("last", "intermediate", "all")


VLM_KEYS = ("vlm.input_ids", "vlm.attention_mask", "vlm.pixel_values", "vlm.image_grid_thw")


class VLMInputs:
    """A batch's prompts through the VLM's processor, as tensors (``VLM_KEYS``); holds only the
    processor, so it pickles into loader workers.

    Args:
        processor: a ``Qwen3VLProcessor``.
        cameras: camera names whose images go into the prompt, in order.
        image_size: every image is resized to this square size (0: the processor's own rule).
    """

    def __init__(self, processor: Any, cameras: tuple[str, ...], image_size: int = 0) -> None:
        import copy

        self.processor, self.cameras = copy.deepcopy(processor), tuple(cameras)
        if image_size:
            ip = self.processor.image_processor
            ip.min_pixels = ip.max_pixels = image_size * image_size
            if hasattr(ip, "size") and isinstance(ip.size, dict):
                ip.size = {"shortest_edge": image_size**2, "longest_edge": image_size**2}
        self.image_token = getattr(processor, "image_token", "<|image_pad|>")
        self.vision_start = getattr(processor, "vision_start_token", "<|vision_start|>")
        self.vision_end = getattr(processor, "vision_end_token", "<|vision_end|>")

    def __call__(self, batch: dict[str, Any]) -> dict[str, Any]:
        texts, images = [], []
        for i, instruction in enumerate(batch["instruction"]):
            views = [batch[IMAGE_PREFIX + c][i] for c in self.cameras]
            marks = "".join(
                f"{self.vision_start}{self.image_token}{self.vision_end}" for _ in views
            )
            texts.append(marks + str(instruction))
            images.append([v.permute(1, 2, 0).cpu().numpy() for v in views])
        enc = self.processor(
            text=texts, images=images if self.cameras else None, return_tensors="pt", padding=True
        )
        out = dict(batch)
        for key in VLM_KEYS:
            name = key.removeprefix("vlm.")
            if name in enc:
                out[key] = enc[name]
        return out


class VLMFeatures(FeatureProvider):
    """Args:
    model: a ``Qwen3VLModel`` (``Qwen3VLForConditionalGeneration.model``).
    processor: its ``Qwen3VLProcessor``.
    cameras: camera names whose images go into the prompt, in order.
    layer: "last", "intermediate" or "all".
    action_queries: learned query tokens appended to the prompt (0: use the prompt's tokens).
    freeze: keep the VLM's weights fixed (the queries still learn).
    image_size: the square size images are resized to (0: the processor's own rule).
    """

    def __init__(
        self,
        model: Qwen3VLModel,
        processor: Any,
        cameras: tuple[str, ...] = (),
        layer: str = "last",
        action_queries: int = 0,
        freeze: bool = False,
        image_size: int = 0,
    ) -> None:
        super().__init__()
        if layer not in LAYERS:
            raise ValueError(f"layer must be one of {LAYERS}, got {layer!r}")
        if action_queries < 0:
            raise ValueError(f"action_queries must be >= 0, got {action_queries}")
        self.vlm, self.processor, self.cameras = model, processor, tuple(cameras)
        self.layer, self.n_queries = layer, action_queries
        text = model.config.text_config
        self.n_layers, hidden = text.num_hidden_layers, text.hidden_size
        self.dim = hidden * self.n_layers if layer == "all" else hidden
        self.queries = (
            nn.Parameter(torch.randn(action_queries, hidden) * 0.02) if action_queries else None
        )
        if freeze:
            for p in self.vlm.parameters():
                p.requires_grad_(False)
        tok = processor.tokenizer
        self.inputs = VLMInputs(processor, self.cameras, image_size)
        self.pad_id = tok.pad_token_id if tok.pad_token_id is not None else 0

    @staticmethod
    def from_pretrained(folder: str | Path, **kwargs: Any) -> VLMFeatures:
        """A Qwen3-VL checkpoint and processor from a local folder (nothing is downloaded)."""
        folder = Path(folder)
        if not (folder / "config.json").is_file():
            raise FileNotFoundError(
                f"{folder}: no config.json; give a local folder with a Qwen3-VL checkpoint "
                "(config.json, *.safetensors, the tokenizer and preprocessor files), e.g. a "
                "copy of Qwen/Qwen3-VL-4B-Instruct made on a machine with internet access"
            )
        from transformers import AutoProcessor, Qwen3VLForConditionalGeneration

        full = Qwen3VLForConditionalGeneration.from_pretrained(folder, local_files_only=True)
        processor = AutoProcessor.from_pretrained(folder, local_files_only=True)
        return VLMFeatures(full.model, processor, **kwargs)

    def forward(self, batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
        if VLM_KEYS[0] not in batch:  # not prepared by the loader: inference
            batch = self.inputs(batch)
        device = next(self.vlm.parameters()).device
        ids = batch["vlm.input_ids"].to(device)
        attn = batch["vlm.attention_mask"].to(device)
        embeds = self.vlm.get_input_embeddings()(ids)
        if self.queries is not None:
            b, q = len(ids), len(self.queries)
            ids = torch.cat(
                [ids, torch.full((b, q), self.pad_id, dtype=ids.dtype, device=device)], 1
            )
            attn = torch.cat([attn, torch.ones(b, q, dtype=attn.dtype, device=device)], 1)
            embeds = torch.cat([embeds, self.queries[None].expand(b, -1, -1).to(embeds.dtype)], 1)
        grid = batch.get("vlm.image_grid_thw")
        grid = grid.to(device) if grid is not None else None
        pixels = batch.get("vlm.pixel_values")
        position_ids, _ = self.vlm.get_rope_index(ids, grid, None, attn)
        out = self.vlm(
            inputs_embeds=embeds,
            attention_mask=attn,
            position_ids=position_ids,
            pixel_values=pixels.to(device) if pixels is not None else None,
            image_grid_thw=grid,
            output_hidden_states=True,
        )
        hs = out.hidden_states  # embeddings, then one per layer
        if self.layer == "last":
            tokens = hs[-1]
        elif self.layer == "intermediate":
            tokens = hs[max(1, round(0.7 * self.n_layers))]
        else:
            tokens = torch.cat(list(hs[1:]), dim=-1)
        mask = attn.bool()
        if self.queries is not None:
            tokens, mask = tokens[:, -len(self.queries) :], mask[:, -len(self.queries) :]
        return tokens.float(), mask
