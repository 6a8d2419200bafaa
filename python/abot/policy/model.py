"""The AML policy: condition tokens → DiT action expert inside a flow head, and optionally the
FAST token head on the same tokens (stage-1 pre-training); or, as the floor every AML result is
measured against, a plain MLP head on the same tokens (``head="mlp"``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

import torch
from torch import nn

from abot.policy.dit import CONFIGS, ActionExpert
from abot.policy.features import EmbeddedFeatures, FeatureProvider
from abot.policy.flow import PREDICTIONS, SCHEDULES, FlowHead

HEADS = ("flow", "fast", "both", "mlp")
ACTION, MASK, STATE = "action", "action_mask", "observation.state"


@dataclass(frozen=True)
class PolicyConfig:
    """Everything that fixes the network's shape and its training objective."""

    size: str = "small"
    horizon: int = 16
    prediction: str = "aml"
    schedule: str = "logit_normal"  # the trainer's default (train.py says why)
    k_draws: int = 4
    t_eps: float = 0.05
    steps: int = 4  # Euler steps at inference
    head: str = "flow"  # "flow", "fast", "both" or "mlp"
    features: str = "embedded"  # or "vlm:<local folder>"
    vlm_layer: str = "last"  # VLM features: "last", "intermediate" or "all"
    action_queries: int = 0  # VLM features: learned queries appended to the prompt
    # Optional 3D stream: "package.module:function" returning (encoder module, its token width);
    # the encoder maps a batch to (B, L3, width) tokens (VGGT when a user has it).
    encoder3d: str = ""
    fusion: str = "cross_attn"  # "cross_attn", "concat" or "qformer"
    cameras: tuple[str, ...] = ()
    vocabulary: tuple[str, ...] = ()
    state_token: bool = False
    native_state: int = 0  # width of observation.native_state given as a token (0 off)
    image_size: int = 0  # (square) training images; others are resized at inference
    shift: int = 0  # random-shift augmentation in pixels; off: docs/results.md, "shift"
    dropout: float = 0.0
    # Share of training samples whose proprioception the action expert does not see (a learned
    # stand-in instead); 1 drops it at inference too. From a fixed start, the hand's position
    # along an expert's path gives away where it is heading, and an image policy that learns
    # that shortcut never looks for its goal (docs/results.md, "proprioception").
    state_dropout: float = 0.0
    fast_vocab: int = 0  # FAST tokenizer vocabulary (set by the trainer)
    fast_len: int = 0  # longest FAST sequence the token head decodes

    def __post_init__(self) -> None:
        if self.size not in CONFIGS:
            raise ValueError(f"size must be one of {sorted(CONFIGS)}, got {self.size!r}")
        if self.prediction not in PREDICTIONS or self.schedule not in SCHEDULES:
            raise ValueError(
                f"prediction must be one of {PREDICTIONS} and schedule one of {SCHEDULES}, got "
                f"{self.prediction!r}, {self.schedule!r}"
            )
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {self.head!r}")
        if not 0.0 <= self.state_dropout <= 1.0:
            raise ValueError(f"state_dropout must be in [0, 1], got {self.state_dropout}")
        if self.state_dropout and self.state_token:
            raise ValueError(
                "state_dropout hides the state from the action expert only; "
                "with state_token the features would still show it"
            )
        if self.horizon < 1 or self.steps < 1:
            raise ValueError(f"horizon and steps must be >= 1, got {self.horizon}, {self.steps}")
        if not (self.features == "embedded" or self.features.startswith("vlm:")):
            raise ValueError(f"features must be 'embedded' or 'vlm:FOLDER', got {self.features!r}")
        if self.native_state and self.features != "embedded":
            raise ValueError(
                f"native_state: only the embedded features take a native-state token, not "
                f"{self.features!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> PolicyConfig:
        d = dict(d)
        for k in ("cameras", "vocabulary"):
            d[k] = tuple(d.get(k, ()))
        return PolicyConfig(**d)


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

    def expert_state(
        self, batch: dict[str, Any], device: torch.device, generator: torch.Generator | None
    ) -> torch.Tensor:
        """The state the action expert sees: the batch's, or the learned stand-in for a
        ``state_dropout`` share of training samples (for all of them at 1)."""
        state = batch[STATE].to(device).float()
        p = self.cfg.state_dropout
        if self.null_state is None or not (self.training or p >= 1.0):
            return state
        drop = torch.rand(len(state), generator=generator, device=device) < p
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
                batch[MASK].to(cond.device),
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
            mask = batch[MASK].to(cond.device)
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
        noise = torch.randn((b, self.cfg.horizon, 14), generator=generator).to(cond.device)
        mask = batch.get(MASK)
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
