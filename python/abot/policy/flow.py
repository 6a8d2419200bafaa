"""Flow matching around the action expert, with the prediction type behind one switch:

- ``"aml"`` (ABot-M0's action-manifold learning): the network predicts the clean chunk Â; the
  loss is on velocities v̂ = (Â − A_τ)/(1 − τ) and v = (A − A_τ)/(1 − τ), the denominator
  clamped at ``t_eps`` (0.05, as the released trainer);
- ``"v_pred"`` (GR00T-style): the network predicts the velocity A − ε directly;
- ``"a_pred"``: the network predicts the clean chunk with a plain action loss.

The noisy chunk is A_τ = τ A + (1 − τ) ε, τ = 0 pure noise. Times come from the released
Beta(1.5, 1) schedule τ = (s − u)/s, s = 0.999, or logit-normal (−0.8, 0.8); each sample gets
``k_draws`` noise/time draws. Losses are averaged over the dims the action mask marks.

Dims the mask never marks in a chunk (the padded arm of single-arm data) are held at 0 in the
noisy chunk, in training and at every Euler step alike: their outputs get no gradient, so
what a sampler would otherwise feed back there (ε for ever under ``v_pred``, whose velocity
stays 0) is an input the expert never saw in training.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from abot.policy.config import PREDICTIONS, SCHEDULES

Predictor = Callable[..., torch.Tensor]


class FlowHead(nn.Module):
    """Training loss and Euler sampling for a predictor ``model(noisy, tau, *context)``."""

    def __init__(
        self,
        model: nn.Module | Predictor,
        prediction: str = "aml",
        schedule: str = "beta",
        k_draws: int = 4,
        t_eps: float = 0.05,
    ) -> None:
        super().__init__()
        if prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, got {prediction!r}")
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
        if k_draws < 1 or not 0.0 < t_eps < 1.0:
            raise ValueError(f"need k_draws >= 1 and 0 < t_eps < 1, got {k_draws} and {t_eps}")
        self.model = model
        self.prediction, self.schedule, self.k_draws, self.t_eps = (
            prediction,
            schedule,
            k_draws,
            t_eps,
        )

    def sample_tau(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """n times from the configured schedule: in [-0.001, 1] for "beta" (as released, u ~
        Beta(1.5, 1) reaches 1), in (0, 1) for "logit_normal"."""
        if self.schedule == "beta":
            # Beta(1.5, 1) by inversion: its CDF is u^1.5.
            u = torch.rand(n, generator=generator) ** (1 / 1.5)
            return (0.999 - u) / 0.999
        z = torch.randn(n, generator=generator) * 0.8 - 0.8
        return torch.sigmoid(z)

    def loss(
        self,
        actions: torch.Tensor,
        mask: torch.Tensor,
        *context: torch.Tensor | None,
        shared: tuple[torch.Tensor | None, ...] = (),
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Masked flow-matching loss of clean chunks ``actions`` (B, H, A) with ``mask``
        (B, H, A). The predictor gets (noisy, tau, *context, *shared): ``context`` repeated
        per draw, ``shared`` once per sample (a predictor that takes it must accept B rows
        against B * k_draws noisy chunks, the k draws of a sample consecutive)."""
        k = self.k_draws
        a = actions.repeat_interleave(k, dim=0)
        m = mask.repeat_interleave(k, dim=0).to(a.dtype)
        ctx = [c.repeat_interleave(k, dim=0) if c is not None else None for c in context]
        ctx += list(shared)
        # Drawn on the CPU and moved: a CUDA draw would reject the trainer's CPU generator, and
        # the same seed gives the same noise on every device.
        tau = self.sample_tau(len(a), generator).to(a.device, a.dtype)
        eps = torch.randn(a.shape, generator=generator).to(a.device, a.dtype)
        t = tau[:, None, None]
        noisy = (t * a + (1 - t) * eps) * active_dims(m)
        out = self.model(noisy, tau, *ctx)
        if self.prediction == "aml":
            denom = (1 - t).clamp_min(self.t_eps)
            err = (out - noisy) / denom - (a - noisy) / denom
        elif self.prediction == "v_pred":
            err = out - (a - eps)
        else:
            err = out - a
        return (err.square() * m).sum() / m.sum().clamp_min(1.0)

    @torch.no_grad()
    def sample(
        self,
        shape: tuple[int, ...],
        *context: torch.Tensor | None,
        steps: int = 4,
        generator: torch.Generator | None = None,
        noise: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """A clean chunk of ``shape`` (B, H, A) from ``steps`` Euler steps of the flow, starting
        at ``noise`` (default: standard normal). ``mask`` (B, H, A) or (B, 1, A), the action
        mask as in training: dims it never marks stay 0 (default: every dim is real)."""
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        x = noise if noise is not None else torch.randn(shape, generator=generator)
        if mask is not None and (mask.ndim != 3 or mask.shape[::2] != x.shape[::2]):
            raise ValueError(
                f"mask: shape {tuple(mask.shape)}, expected (B, H or 1, A) for chunks "
                f"{tuple(x.shape)}"
            )
        keep = active_dims(mask.to(x.device, x.dtype)) if mask is not None else 1.0
        x = x * keep
        for i in range(steps):
            tau = torch.full((x.shape[0],), i / steps, dtype=x.dtype, device=x.device)
            out = self.model(x, tau, *context)
            # At inference 1 − τ ≥ 1/steps; the training clamp would stop the flow short of
            # τ = 1 for steps > 1/t_eps, so the exact denominator is used.
            v = out if self.prediction == "v_pred" else (out - x) / (1 - i / steps)
            x = (x + v / steps) * keep
        return x


def active_dims(mask: torch.Tensor) -> torch.Tensor:
    """(B, 1, A): 1 where the action mask (B, H, A) marks a dim at any step of the chunk."""
    return mask.amax(dim=1, keepdim=True).to(mask.dtype)
