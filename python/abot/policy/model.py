"""The AML policy: condition tokens → DiT action expert inside a flow head, and optionally the
FAST token head on the same tokens (stage-1 pre-training); or, as the floor every AML result is
measured against, a plain MLP head on the same tokens (``head="mlp"``)."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch
from torch import nn

from abot.keys import ACTION, ACTION_MASK, META_SOURCES, META_STATS, STATE
from abot.policy.config import PolicyConfig, from_dict, to_dict
from abot.policy.dit import CONFIGS, ActionExpert
from abot.policy.features import EmbeddedFeatures, FeatureProvider
from abot.policy.flow import FlowHead
from abot_core.codec import UNIFIED_DIM

# The files of a saved policy (the trainer's checkpoints add optimizer.pt and state.json).
POLICY_FILE = "policy.json"
WEIGHTS = "model.safetensors"
EMA_WEIGHTS = "ema.safetensors"


def read_policy_file(folder: str | Path) -> dict[str, Any]:
    """The config and normalisation a saved policy was written with (``policy.json``; a
    checkpoint written before it existed keeps them in ``state.json``)."""
    folder = Path(folder)
    for name in (POLICY_FILE, "state.json"):
        if (folder / name).is_file():
            info = json.loads((folder / name).read_text())
            return {k: info[k] for k in ("policy", "mode", "level")}
    raise FileNotFoundError(f"{folder}: not a saved policy (no {POLICY_FILE})")


def build_features(cfg: PolicyConfig, dim: int) -> FeatureProvider:
    base: FeatureProvider
    if cfg.features == "embedded":
        base = EmbeddedFeatures(
            cfg.cameras,
            cfg.vocabulary,
            dim=dim,
            state_token=cfg.state_token,
            native_state=cfg.native_state,
            shift=cfg.shift,
        )
    else:
        from abot.policy.vlm import VLMFeatures

        base = VLMFeatures.from_pretrained(
            cfg.features.removeprefix("vlm:"),
            cameras=cfg.cameras,
            layer=cfg.vlm_layer,
            action_queries=cfg.action_queries,
            image_size=cfg.image_size,
        )
    if not cfg.encoder3d:
        return base
    import importlib

    from abot.policy.features import Fused3D

    module, sep, name = cfg.encoder3d.partition(":")
    try:
        factory = getattr(importlib.import_module(module), name) if sep else None
    except (ImportError, AttributeError) as e:
        raise ValueError(f"encoder3d {cfg.encoder3d!r}: cannot import it ({e})") from None
    if factory is None:
        raise ValueError(f"encoder3d {cfg.encoder3d!r}: expected 'package.module:function'")
    encoder, dim3 = factory()
    return Fused3D(base, encoder, dim3, mode=cfg.fusion)


class AMLPolicy(nn.Module):
    """Features + action expert (+ FAST head); works on normalised unified batches."""

    def __init__(self, cfg: PolicyConfig, features: FeatureProvider | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        base = CONFIGS[cfg.size]
        self.features = features if features is not None else build_features(cfg, base.cond_dim)
        dit = replace(base, horizon=cfg.horizon, cond_dim=self.features.dim, dropout=cfg.dropout)
        self.flow = (
            FlowHead(ActionExpert(dit), cfg.prediction, cfg.schedule, cfg.k_draws, cfg.t_eps)
            if cfg.head in ("flow", "both")
            else None
        )
        self.fast = None
        if cfg.head in ("fast", "both"):
            from abot.policy.fast_head import FastHead

            if cfg.fast_vocab < 1 or cfg.fast_len < 1:
                raise ValueError("head 'fast' needs fast_vocab and fast_len (set by the trainer)")
            self.fast = FastHead(self.features.dim, cfg.fast_vocab, cfg.fast_len, base.width // 2)
        self.mlp = None
        if cfg.head == "mlp":
            from abot.policy.mlp_head import MLPHead

            self.mlp = MLPHead(self.features.dim, cfg.horizon, state_dim=dit.state_dim)
        self.null_state = nn.Parameter(torch.zeros(dit.state_dim)) if cfg.state_dropout else None

    def set_grad_checkpointing(self, on: bool) -> None:
        """Activation checkpointing in the action expert's blocks and the VLM's layers: their
        activations are recomputed in the backward pass instead of kept (less memory, about
        one more forward's time)."""
        if self.flow is not None and isinstance(self.flow.model, ActionExpert):
            self.flow.model.grad_checkpointing = on
        vlm = getattr(self.features, "vlm", None)
        if vlm is not None:
            if on:
                vlm.gradient_checkpointing_enable({"use_reentrant": False})
            else:
                vlm.gradient_checkpointing_disable()

    def save_pretrained(
        self,
        folder: str | Path,
        data: str | Path,
        norm: tuple[str, str],
        ema: dict[str, torch.Tensor] | None = None,
        weights: dict[str, torch.Tensor] | None = None,
    ) -> None:
        """Writes what inference needs into ``folder``: the weights (``weights``, gathered from
        a sharded model, or this model's own) and their EMA, the config with the normalisation
        ``norm`` = (mode, level), and the sources and statistics of ``data``, the UniACT
        dataset it was trained on (or a saved policy's folder)."""
        from safetensors.torch import save_file

        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        own = weights if weights is not None else self.state_dict()
        save_file({k: v.detach().cpu().contiguous() for k, v in own.items()}, str(folder / WEIGHTS))
        if ema is not None:
            save_file({k: v.cpu().contiguous() for k, v in ema.items()}, str(folder / EMA_WEIGHTS))
        for name in (META_SOURCES, META_STATS):
            src = Path(data) / name
            shutil.copy(src if src.is_file() else Path(data) / Path(name).name, folder)
        mode, level = norm
        info = {"policy": to_dict(self.cfg), "mode": mode, "level": level}
        (folder / POLICY_FILE).write_text(json.dumps(info, indent=1))

    @classmethod
    def from_pretrained(cls, folder: str | Path, ema: bool = True) -> AMLPolicy:
        """The policy :meth:`save_pretrained` wrote to ``folder`` (EMA weights when there are
        any and ``ema``), in eval mode."""
        info = read_policy_file(folder)
        model = cls(from_dict(PolicyConfig, info["policy"], str(Path(folder) / POLICY_FILE)))
        model.load_weights(folder, ema=ema)
        return model.eval()

    def load_weights(self, folder: str | Path, ema: bool = False) -> None:
        """Loads the weights saved in ``folder`` (its EMA with ``ema``, when saved); keys this
        model lacks are ignored, a shape that differs is an error."""
        from safetensors.torch import load_file

        folder = Path(folder)
        f = folder / (EMA_WEIGHTS if ema and (folder / EMA_WEIGHTS).is_file() else WEIGHTS)
        state = load_file(str(f))
        own = self.state_dict()
        bad = [k for k, v in state.items() if k in own and own[k].shape != v.shape]
        if bad:
            raise ValueError(f"{f}: shapes differ from this model's for {bad[:3]}")
        self.load_state_dict({k: v for k, v in state.items() if k in own}, strict=False)

    def expert_state(
        self, batch: dict[str, Any], device: torch.device, generator: torch.Generator | None
    ) -> torch.Tensor:
        """The state the action expert sees: the batch's, or the learned stand-in for a
        ``state_dropout`` share of training samples (for all of them at 1)."""
        state = batch[STATE].to(device).float()
        p = self.cfg.state_dropout
        if self.null_state is None or not (self.training or p >= 1.0):
            return state
        drop = (torch.rand(len(state), generator=generator) < p).to(device)  # CPU draw: see flow
        return torch.where(drop[:, None], self.null_state.to(state.dtype), state)

    def forward(
        self,
        batch: dict[str, Any],
        generator: torch.Generator | None = None,
        fast_tokens: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """Training losses of a batch: ``flow`` and/or ``fast`` (cross-entropy over
        ``fast_tokens`` (B, L) padded with -1), and their sum ``loss``."""
        cond, cond_mask = self.features(batch)
        out: dict[str, torch.Tensor] = {}
        if self.flow is not None:
            state = self.expert_state(batch, cond.device, generator)
            out["flow"] = self.flow.loss(
                batch[ACTION].to(cond.device).float(),
                batch[ACTION_MASK].to(cond.device),
                state,
                shared=(cond, cond_mask),
                generator=generator,
            )
        if self.fast is not None:
            if fast_tokens is None:
                raise ValueError("head 'fast' needs the batch's FAST tokens")
            out["fast"] = self.fast.loss(fast_tokens.to(cond.device), cond, cond_mask)
        if self.mlp is not None:
            state = self.expert_state(batch, cond.device, generator)
            actions = batch[ACTION].to(cond.device).float()
            mask = batch[ACTION_MASK].to(cond.device)
            out["mlp"] = self.mlp.loss(actions, mask, state, cond, cond_mask)
        out["loss"] = sum(out.values())  # type: ignore[assignment]
        return out

    @torch.no_grad()
    def sample(
        self,
        batch: dict[str, Any],
        steps: int | None = None,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Normalised unified chunks (B, H, 14) from the flow head (or the MLP head). The
        batch's ``action_mask`` ((B, H, 14) or (B, 1, 14), the robot's real dims) keeps the
        padded dims on the path training gave them; without it every dim is taken as real."""
        if self.flow is None and self.mlp is None:
            raise ValueError("this policy has no flow head (head='fast'); use sample_tokens")
        cond, cond_mask = self.features(batch)
        state = self.expert_state(batch, cond.device, None)
        if self.mlp is not None:
            return self.mlp(state, cond, cond_mask)
        assert self.flow is not None
        b = len(state)
        noise = torch.randn((b, self.cfg.horizon, UNIFIED_DIM), generator=generator).to(cond.device)
        mask = batch.get(ACTION_MASK)
        return self.flow.sample(
            noise.shape,
            state,
            cond,
            cond_mask,
            steps=steps or self.cfg.steps,
            noise=noise,
            mask=None if mask is None else mask.to(cond.device),
        )

    @torch.no_grad()
    def sample_tokens(self, batch: dict[str, Any]) -> list[list[int]]:
        """Greedy FAST token sequences from the token head."""
        if self.fast is None:
            raise ValueError("this policy has no FAST head (head='flow')")
        cond, cond_mask = self.features(batch)
        return self.fast.generate(cond, cond_mask)
