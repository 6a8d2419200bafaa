"""The DiT action expert and its flow head: exact Euler sampling with a perfect predictor, the
prediction-type losses against their formulas, masking, the time schedules, and the sizes."""

import pytest
import torch

from abot.policy.dit import CONFIGS, ActionExpert, DiTConfig
from abot.policy.flow import FlowHead

B, H, A = 3, 16, 14


def test_euler_steps_reach_the_target_exactly_with_a_perfect_predictor():
    g = torch.Generator().manual_seed(0)
    target = torch.randn(B, H, A, generator=g, dtype=torch.float64)
    noise = torch.randn(B, H, A, generator=g, dtype=torch.float64)
    perfect = {
        "aml": lambda x, tau: target,  # the clean chunk
        "a_pred": lambda x, tau: target,
        "v_pred": lambda x, tau: (target - x) / (1 - tau[:, None, None]),  # = target - noise
    }
    for kind, model in perfect.items():
        for steps in (1, 2, 4, 10, 50):
            out = FlowHead(model, prediction=kind).sample((B, H, A), steps=steps, noise=noise)
            assert torch.abs(out - target).max() <= 1e-12, (kind, steps)


def test_losses_follow_their_formulas_and_respect_the_mask():
    g = torch.Generator().manual_seed(1)
    a = torch.randn(2, H, A, generator=g)
    mask = torch.ones(2, H, A, dtype=torch.bool)
    mask[:, :, :7] = False  # a single-arm source
    mask[1, 10:] = False  # steps past the end

    def model(noisy, tau):
        return 0.5 * noisy

    for kind in ("aml", "v_pred", "a_pred"):
        head = FlowHead(model, prediction=kind, k_draws=2)
        loss = head.loss(a, mask, generator=torch.Generator().manual_seed(5))
        # Recompute by hand with the same random draws.
        gen = torch.Generator().manual_seed(5)
        aa = a.repeat_interleave(2, 0)
        m = mask.repeat_interleave(2, 0).float()
        tau = head.sample_tau(len(aa), gen)
        eps = torch.randn(aa.shape, generator=gen)
        t = tau[:, None, None]
        noisy = (t * aa + (1 - t) * eps) * m.amax(1, keepdim=True)  # padded arm held at 0
        out = 0.5 * noisy
        if kind == "aml":
            d = (1 - t).clamp_min(0.05)
            want = ((out - aa) / d).square()
        elif kind == "v_pred":
            want = (out - (aa - eps)).square()
        else:
            want = (out - aa).square()
        assert torch.allclose(loss, (want * m).sum() / m.sum(), rtol=1e-6), kind
        # Masked values never matter.
        b = a.clone()
        b[~mask] = 1e6
        assert torch.allclose(head.loss(b, mask, generator=torch.Generator().manual_seed(5)), loss)


@pytest.mark.parametrize("kind", ["aml", "v_pred", "a_pred"])
def test_padded_dims_see_at_every_euler_step_what_training_showed_them(kind):
    """A fresh expert outputs 0 everywhere, and the padded arm's outputs never get a gradient,
    so they stay 0. Whatever the sampler then feeds the padded dims must match training's
    noisy input there at the same time (under v_pred a zero velocity used to leave them at ε,
    std 1 where training had 1 − τ)."""
    n, steps = 2000, 4
    mask = torch.zeros(n, H, A, dtype=torch.bool)
    mask[:, :, 7:] = True  # single-arm data: the right arm's dims
    mask[: n // 2, 12:] = False  # some chunks end early
    seen: list[tuple[torch.Tensor, torch.Tensor]] = []

    def fresh(noisy, tau):
        seen.append((noisy.clone(), tau.clone()))
        return torch.zeros_like(noisy)

    head = FlowHead(fresh, prediction=kind, k_draws=1)
    head.sample((n, H, A), steps=steps, generator=torch.Generator().manual_seed(3), mask=mask)
    sampled = [x[:, :, :7].std().item() for x, _ in seen]
    for i in range(steps):
        seen.clear()
        head.sample_tau = lambda m, *_, i=i: torch.full((m,), i / steps)  # type: ignore[method-assign]
        actions = torch.randn(n, H, A) * mask[:, :1]  # padded dims normalise to 0
        head.loss(actions, mask, generator=torch.Generator().manual_seed(i))
        ((noisy, tau),) = seen
        assert torch.all(tau == i / steps)
        trained = noisy[:, :, :7].std().item()
        assert abs(sampled[i] - trained) <= 0.02, (kind, i, sampled[i], trained)


def test_time_schedules():
    g = torch.Generator().manual_seed(2)
    beta = FlowHead(lambda x, t: x, schedule="beta").sample_tau(200_000, g)
    # tau = (s - u)/s with u ~ Beta(1.5, 1): mean (s - 0.6)/s.
    assert abs(beta.mean().item() - (0.999 - 0.6) / 0.999) < 3e-3
    # As released: u reaches 1, so tau reaches (s - 1)/s = -0.001 (a hair past pure noise).
    assert beta.min() >= (0.999 - 1) / 0.999 - 1e-9 and beta.max() <= 1
    ln = FlowHead(lambda x, t: x, schedule="logit_normal").sample_tau(200_000, g)
    z = torch.logit(ln.double())
    assert abs(z.mean().item() + 0.8) < 1e-2 and abs(z.std().item() - 0.8) < 1e-2
    with pytest.raises(ValueError, match="prediction must be one of"):
        FlowHead(lambda x, t: x, prediction="eps")


def _expert_batch(cfg):
    """Chunks, their mask, states, and 5 condition tokens per sample, some of them padding."""
    a = torch.randn(B, cfg.horizon, cfg.action_dim)
    mask = torch.ones_like(a, dtype=torch.bool)
    state = torch.randn(B, cfg.state_dim)
    cond = torch.randn(B, 5, cfg.cond_dim)
    cond_mask = torch.tensor([[1, 1, 1, 0, 0], [1, 1, 1, 1, 1], [1, 0, 0, 0, 0]], dtype=torch.bool)
    return a, mask, state, cond, cond_mask


def test_the_expert_trains_and_samples_with_masks():
    torch.manual_seed(0)
    cfg = CONFIGS["tiny"]
    model = ActionExpert(cfg)
    head = FlowHead(model, prediction="aml", k_draws=2)
    a, mask, state, cond, cond_mask = _expert_batch(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = None
    for _ in range(60):
        loss = head.loss(a, mask, state, cond, cond_mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
        first = first if first is not None else loss.item()
    assert loss.item() < 0.5 * first  # it learns the three chunks
    out = head.sample((B, cfg.horizon, cfg.action_dim), state, cond, cond_mask, steps=4)
    assert out.shape == (B, cfg.horizon, cfg.action_dim) and torch.isfinite(out).all()
    # Padded condition tokens do not change the output.
    cond2 = cond.clone()
    cond2[0, 3:] = 100.0
    tau = torch.full((B,), 0.3)
    x = torch.randn(B, cfg.horizon, cfg.action_dim)
    assert torch.allclose(
        model(x, tau, state, cond, cond_mask)[0],
        model(x, tau, state, cond2, cond_mask)[0],
        atol=1e-5,
    )


def test_the_expert_normalises_its_condition_and_is_modulated_by_the_state():
    torch.manual_seed(1)
    cfg = CONFIGS["tiny"]
    model = ActionExpert(cfg)
    for p in model.parameters():  # past the zero initialisation of the gates and the output
        torch.nn.init.normal_(p, std=0.1)
    _, _, state, cond, cond_mask = _expert_batch(cfg)
    tau = torch.full((B,), 0.3)
    x = torch.randn(B, cfg.horizon, cfg.action_dim)
    out = model(x, tau, state, cond, cond_mask)
    # Condition tokens of any scale reach the attention at one scale.
    assert torch.allclose(model(x, tau, state, 30.0 * cond, cond_mask), out, atol=1e-4)
    # Each block's AdaLN depends on the state: with no self-attention block (depth 1) the
    # state token cannot reach the action tokens through the sequence, yet the state counts.
    one = ActionExpert(DiTConfig(width=64, depth=1, heads=4, cond_dim=64, future_tokens=2))
    for p in one.parameters():
        torch.nn.init.normal_(p, std=0.1)
    with torch.no_grad():
        one.state_in.weight.zero_()
        one.state_in.bias.zero_()
    moved = one(x, tau, state + 1.0, cond, cond_mask)
    assert not torch.allclose(one(x, tau, state, cond, cond_mask), moved)


def test_named_sizes():
    base = ActionExpert(CONFIGS["base"])
    n = sum(p.numel() for p in base.parameters())
    assert 0.14e9 < n < 0.18e9, n  # the report's ≈ 0.16 B expert
    with pytest.raises(ValueError, match="width 100 is not a multiple of heads 12"):
        DiTConfig(width=100, heads=12)
    with pytest.raises(ValueError, match="horizon 8, the expert was built for 16"):
        ActionExpert(CONFIGS["tiny"])(
            torch.zeros(1, 8, 14), torch.zeros(1), torch.zeros(1, 14), torch.zeros(1, 1, 64)
        )


def test_a_shared_condition_gives_the_loss_and_gradients_of_a_repeated_one():
    # The flow head passes the condition once per sample and the expert folds the k draws
    # into one query sequence; that must be the same computation as repeating it k times.
    torch.manual_seed(0)
    cfg = CONFIGS["tiny"]
    model = ActionExpert(cfg)
    for p in model.parameters():  # the zero-initialised gates would hide the attention
        torch.nn.init.normal_(p, std=0.2)
    head = FlowHead(model, prediction="aml", k_draws=3)
    a, mask, state, cond, cond_mask = _expert_batch(cfg)
    results = []
    for shared in (True, False):
        model.zero_grad()
        g = torch.Generator().manual_seed(7)
        if shared:
            loss = head.loss(a, mask, state, shared=(cond, cond_mask), generator=g)
        else:
            loss = head.loss(a, mask, state, cond, cond_mask, generator=g)
        loss.backward()
        results.append((loss.detach(), [p.grad.clone() for p in model.parameters()]))
    (l1, g1), (l2, g2) = results
    assert l1 > 0.1 and torch.allclose(l1, l2, rtol=1e-5)
    for x, y in zip(g1, g2, strict=True):
        assert torch.allclose(x, y, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="cond: 2 rows"):
        model(torch.zeros(B, cfg.horizon, cfg.action_dim), torch.zeros(B), state, cond[:2])
