"""``abot train``: the AML policy (and/or the FAST head) on a UniACT dataset.

One :class:`TrainConfig` holds every setting, in sections; named recipes (:data:`RECIPES`)
give the report's two stages — ``pretrain`` (flow + FAST heads) and ``sft`` (from a
checkpoint, lower learning rate, dropout, action-noise perturbation) — and ``demo``. AdamW
with linear warm-up and cosine decay, gradient clipping, optional EMA of the weights, bf16
autocast on GPU.

Runs under torchrun as DDP (gloo on CPU, nccl on GPU); each rank draws its own positions of
the one sample stream (:class:`abot.data.sampling.FrameSampler`). A checkpoint
(``out/checkpoints/step_XXXXXXX/``) holds the weights (safetensors), the EMA, the optimiser,
the schedule, the sampler's position and every RNG state, so a resumed run continues the same
sample stream and ends with the same weights as one that never stopped. Metrics go to
``out/metrics.jsonl``; validation reports the MAE in unified units (m, rad, gripper 0–1) per
dataset and embodiment on held-out episodes.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from abot.keys import ACTION, ACTION_MASK
from abot.policy import parallel
from abot.policy.checkpoint import (
    CHECKPOINTS,
    latest_checkpoint,
    restore_random_states,
    save_checkpoint,
)
from abot.policy.config import OptimConfig, TrainConfig, to_dict
from abot.policy.data import Data
from abot.policy.model import AMLPolicy
from abot.policy.validation import validate, validate_fast

METRICS = "metrics.jsonl"


def lr_at(cfg: OptimConfig, step: int) -> float:
    """Linear warm-up to ``lr``, then cosine decay to ``min_lr`` at ``max_steps``."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    progress = min(1.0, (step - cfg.warmup) / max(1, cfg.max_steps - cfg.warmup))
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1 + math.cos(math.pi * progress))


def _dist() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not torch.distributed.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        torch.distributed.init_process_group(backend)
    return (torch.distributed.get_rank(), world) if world > 1 else (0, 1)


def close_process_group() -> None:
    """Destroys the process group :func:`run` started under torchrun. Without it, gloo's worker
    threads can abort the process as the interpreter exits (SIGABRT, "terminate called without
    an active exception"), and torchrun reports a finished run as failed."""
    if torch.distributed.is_initialized():
        torch.distributed.destroy_process_group()


def _device(cfg: TrainConfig, rank: int) -> torch.device:
    """The configured device; "auto" and a bare "cuda" mean this process's GPU under torchrun."""
    if cfg.device not in ("auto", "cuda"):
        return torch.device(cfg.device)
    if cfg.device == "cuda" or torch.cuda.is_available():
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", rank)))
    return torch.device("cpu")


def _fast_tokenizer(cfg: TrainConfig, data: Data, out: Path) -> tuple[Any, int]:
    """The FAST tokenizer of this run, fitted once on up to 5,000 training chunks (rank 0), and
    the longest token sequence among them."""
    from abot_core.fast import FastTokenizer

    path = out / "fast_tokenizer"
    if not (path / "tokenizer.json").is_file() and parallel.rank() == 0:
        rng = np.random.default_rng(cfg.seed)
        keep = np.setdiff1d(np.arange(len(data.ds)), data.val_frames)
        idx = rng.choice(keep, size=min(5000, len(keep)), replace=False)
        chunks = data.ds.get_batch(np.sort(idx))[ACTION].astype(np.float64)
        tok = FastTokenizer.fit(
            chunks, scale=cfg.policy.fast_scale, vocab_size=cfg.policy.fast_vocab
        )
        tok.save(path)
        longest = max(len(t) for t in tok.encode(chunks))
        (path / "abot_longest.json").write_text(json.dumps({"longest": longest}))
    parallel.barrier()
    longest = json.loads((path / "abot_longest.json").read_text())["longest"]
    return FastTokenizer.load(path), int(longest)


def _param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    decay = [p for p in model.parameters() if p.ndim >= 2]
    rest = [p for p in model.parameters() if p.ndim < 2]
    return [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]


def train(cfg: TrainConfig) -> Path:
    """Runs (or resumes, if ``out`` holds a checkpoint) training; returns the final
    checkpoint's folder."""
    return run(cfg)[0]


def run(cfg: TrainConfig) -> tuple[Path, AMLPolicy]:
    """:func:`train`, also returning this rank's trained model."""
    from abot.data.loader import make_loader

    rank, world = _dist()
    device = _device(cfg, rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)  # NCCL's collectives run on the current device
    out = Path(cfg.out)
    torch.manual_seed(cfg.seed + rank)
    gen = torch.Generator().manual_seed(cfg.seed * 1000 + rank)
    data = Data(cfg, rank, world)
    resume = latest_checkpoint(out) if (out / CHECKPOINTS).is_dir() else None
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(to_dict(cfg), indent=1))
    parallel.barrier()
    pcfg = replace(
        cfg.policy,
        cameras=data.cameras,
        vocabulary=data.vocabulary,
        image_size=data.image_size,
        native_state=data.ds.native_dim,
    )
    tokenizer = None
    if cfg.policy.head in ("fast", "both"):
        tokenizer, longest = _fast_tokenizer(cfg, data, out)
        # Room for twice the longest fitted sequence; longer targets are cut (and counted).
        pcfg = replace(pcfg, fast_vocab=tokenizer.bpe_vocab_size, fast_len=2 * longest)
    model = AMLPolicy(pcfg).to(device)
    model.features.generator = gen  # type: ignore[assignment]
    if data.ds.native is not None:
        # Under a 3D stream the embedded features sit inside Fused3D. An init= checkpoint
        # loaded below brings its own statistics, which its weights were trained with.
        embedded = getattr(model.features, "base", model.features)
        embedded.set_native_stats(data.ds.native[data.train_frames])  # type: ignore[operator]
    if cfg.init and resume is None:
        src = latest_checkpoint(cfg.init)
        if src is None:
            raise FileNotFoundError(f"init {cfg.init!r}: no checkpoint there")
        model.load_weights(src, ema=True)
    sharded = cfg.parallel == "fsdp" and world > 1
    if sharded:
        parallel.fully_shard_policy(model, device)
    ema = (
        {k: v.detach().clone() for k, v in model.state_dict().items()}
        if cfg.optim.ema > 0
        else None
    )
    buffers = {k for k, _ in model.named_buffers()}  # constants: copied, not averaged
    opt = torch.optim.AdamW(
        _param_groups(model, cfg.optim.weight_decay), lr=cfg.optim.lr, betas=(0.9, 0.95)
    )
    step = 0
    if resume is not None and sharded:
        state = json.loads((resume / "state.json").read_text())
        parallel.load_sharded(resume, model, opt, ema)
        restore_random_states(resume, gen, device)
        step = int(state["step"])
        data.sampler.load_state_dict(state["sampler"])
    elif resume is not None:
        state = json.loads((resume / "state.json").read_text())
        model.load_weights(resume)
        if ema is not None and (resume / "ema.safetensors").is_file():
            from safetensors.torch import load_file

            ema = {k: v.to(device) for k, v in load_file(str(resume / "ema.safetensors")).items()}
        extra = torch.load(resume / "optimizer.pt", weights_only=False)
        opt.load_state_dict(extra["optimizer"])
        restore_random_states(resume, gen, device)
        step = int(state["step"])
        data.sampler.load_state_dict(state["sampler"])
    if resume is not None:
        if rank == 0 and (out / METRICS).is_file():  # drop what ran after that checkpoint
            rows = (out / METRICS).read_text().splitlines()
            kept = [r for r in rows if r.strip() and json.loads(r)["step"] <= step]
            (out / METRICS).write_text("".join(x + "\n" for x in kept))
    # The EMA update as two fused calls over lists (one op per tensor cost ~6 % of a step);
    # state_dict() tensors share storage with the live weights, so the lists stay current.
    averaged: tuple[list[torch.Tensor], list[torch.Tensor]] = ([], [])
    copied: tuple[list[torch.Tensor], list[torch.Tensor]] = ([], [])
    if ema is not None:
        for k, v in model.state_dict().items():
            pair = averaged if v.dtype.is_floating_point and k not in buffers else copied
            pair[0].append(parallel.local(ema[k]))  # under FSDP: this rank's shards
            pair[1].append(parallel.local(v))
    # A VLM's processor (prompts, image resize and patching, tokens) runs in the loader's
    # workers, beside decoding: the step gets its inputs as tensors.
    vlm_inputs = getattr(getattr(model.features, "base", model.features), "inputs", None)
    loader = make_loader(
        data.ds,
        cfg.data.batch_size,
        data.sampler,
        num_workers=cfg.data.workers,
        persistent_workers=cfg.data.workers > 0,
        drop_last=True,
        transform=vlm_inputs,
    )
    model.train()
    ddp: nn.Module = model
    if world > 1 and not sharded:
        # Searching the graph for parameters without a gradient costs DDP a pass every step;
        # it is asked to only where a probe step leaves some without one.
        unused = _unused_parameters(model, data, cfg, gen, tokenizer, vlm_inputs)
        ddp = nn.parallel.DistributedDataParallel(model, find_unused_parameters=unused)
    autocast = device.type == "cuda"
    metrics = (out / METRICS).open("a") if rank == 0 else None
    bar = None
    if rank == 0 and cfg.log.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.optim.max_steps, initial=step, desc="train", unit="step")
    t0, seen = time.perf_counter(), 0
    # Steps whose gradient was clipped and steps, since the last metrics row (the count stays
    # on the device: reading it every step would synchronise a GPU).
    clipped: torch.Tensor | int = 0
    since = 0
    model.set_grad_checkpointing(cfg.optim.grad_checkpointing)
    last = resume
    accumulate, pending = cfg.optim.accumulate, []
    while step < cfg.optim.max_steps:
        for batch in loader:
            if step >= cfg.optim.max_steps:
                break
            pending.append(batch)
            if len(pending) < accumulate:
                continue
            micro, pending = pending, []
            for g in opt.param_groups:
                g["lr"] = lr_at(cfg.optim, step)
            opt.zero_grad(set_to_none=True)
            # Each micro-batch weighs its share of the step's valid action entries, so the
            # step's loss is the masked mean over all its samples, as one batch of them (the
            # FAST head's token mean is weighted the same way, which is close, not exact).
            counts = [float(b[ACTION_MASK].sum()) for b in micro] if accumulate > 1 else [1.0]
            losses: dict[str, torch.Tensor] = {}
            cut = 0
            for i, batch in enumerate(micro):
                if cfg.optim.action_noise > 0:
                    noise = torch.randn(batch[ACTION].shape, generator=gen)
                    batch[ACTION] = (
                        batch[ACTION] + noise * cfg.optim.action_noise * batch[ACTION_MASK]
                    )
                fast_targets = None
                if tokenizer is not None:
                    seqs = tokenizer.encode(batch[ACTION].double().numpy())
                    cut += sum(len(t) > pcfg.fast_len for t in seqs)
                    fast_targets = model.fast.targets(seqs)  # type: ignore[union-attr]
                weight = counts[i] / max(sum(counts), 1.0)
                # Gradients are averaged over the ranks once per optimiser step, on its last
                # micro-batch; the others only accumulate locally.
                inner = i < accumulate - 1
                if sharded:  # FSDP reduce-scatters the gradients only when told to
                    model.set_requires_gradient_sync(not inner)  # type: ignore[operator]
                inner = inner and isinstance(ddp, nn.parallel.DistributedDataParallel)
                with ddp.no_sync() if inner else contextlib.nullcontext():  # type: ignore[operator]
                    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
                        out_losses = ddp(batch, gen, fast_targets)
                    (out_losses["loss"] * weight).backward()
                for k, v in out_losses.items():
                    losses[k] = losses.get(k, 0) + v.detach() * weight
                seen += len(batch[ACTION]) * world
            gnorm = parallel.full(nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.clip))
            clipped, since = clipped + (gnorm > cfg.optim.clip), since + 1
            opt.step()
            if ema is not None:
                with torch.no_grad():
                    torch._foreach_lerp_(averaged[0], averaged[1], 1 - cfg.optim.ema)
                    if copied[0]:
                        torch._foreach_copy_(copied[0], copied[1])
            step += 1
            if bar is not None:
                bar.update(1)
            if metrics is not None and (
                step % cfg.log.log_every == 0 or step == cfg.optim.max_steps
            ):
                rate = seen / (time.perf_counter() - t0)
                row: dict[str, object] = {
                    "step": step,
                    "lr": lr_at(cfg.optim, step - 1),
                    "grad_norm": float(gnorm),
                    "clipped_share": float(clipped) / since,
                    "samples_per_s": rate,
                    **{k: float(v.detach()) for k, v in losses.items()},
                }
                clipped = since = 0
                if tokenizer is not None:
                    row["fast_targets_cut"] = cut
                metrics.write(json.dumps(row) + "\n")
                metrics.flush()
                if bar is not None:
                    bar.set_postfix(loss=f"{row['loss']:.4f}")
            if step % cfg.log.val_every == 0 or step == cfg.optim.max_steps:
                # Under FSDP every rank gathers the weights; rank 0 validates an unsharded copy.
                unsharded = _unsharded(model, ema, pcfg) if sharded else None
                if rank == 0 and metrics is not None:
                    shadow = unsharded or _with_ema(model, ema)
                    v = validate(shadow, data, cfg, device)
                    row = {"step": step, "validation": v}
                    if tokenizer is not None and len(data.val_frames):
                        row["validation_fast"] = validate_fast(shadow, data, cfg, tokenizer)
                    metrics.write(json.dumps(row) + "\n")
                    metrics.flush()
            if step % cfg.log.ckpt_every == 0 or step == cfg.optim.max_steps:
                last = save_checkpoint(
                    out,
                    step,
                    model,
                    ema,
                    opt,
                    data,
                    loader,
                    gen,
                    cfg,
                    cfg.log.keep,
                    device,
                    sharded,
                )
        else:
            data.sampler.set_epoch(data.sampler.epoch + 1)
    if bar is not None:
        bar.close()
    if metrics is not None:
        metrics.close()
    parallel.barrier()
    if last is None:
        last = latest_checkpoint(out)
    assert last is not None
    return last, model


def _unused_parameters(
    model: AMLPolicy,
    data: Data,
    cfg: TrainConfig,
    gen: torch.Generator,
    tokenizer: Any,
    transform: Any,
) -> bool:
    """Whether a training step leaves a trainable parameter without a gradient on some rank:
    one forward and backward of the first training frames, every random state restored after
    (a resumed run stays on the uninterrupted run's stream)."""
    from abot.data.loader import to_torch

    states = torch.get_rng_state(), gen.get_state()
    cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None
    idx = np.flatnonzero(data.train_frames)[: cfg.data.batch_size]
    batch = to_torch(data.ds.get_batch(idx))
    if transform is not None:
        batch = transform(batch)
    targets = None
    if tokenizer is not None:
        targets = model.fast.targets(tokenizer.encode(batch[ACTION].double().numpy()))  # type: ignore[union-attr]
    with torch.autocast("cuda", dtype=torch.bfloat16, enabled=next(model.parameters()).is_cuda):
        model(batch, gen, targets)["loss"].backward()
    unused = any(p.requires_grad and p.grad is None for p in model.parameters())
    model.zero_grad(set_to_none=True)
    torch.set_rng_state(states[0])
    gen.set_state(states[1])
    if cuda is not None:
        torch.cuda.set_rng_state_all(cuda)
    if not torch.distributed.is_initialized():
        return unused
    flag = torch.tensor([int(unused)], device=next(model.parameters()).device)
    torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
    return bool(flag.item())


def _unsharded(
    model: AMLPolicy, ema: dict[str, torch.Tensor] | None, pcfg: Any
) -> AMLPolicy | None:
    """A plain copy of a sharded model with its EMA (or live) weights on rank 0; every rank
    takes part in the gathering, the others get None."""
    weights = (
        {k: parallel.full(v) for k, v in ema.items()}
        if ema is not None
        else parallel.full_state(model)
    )
    if parallel.rank() != 0:
        return None
    plain = AMLPolicy(pcfg)
    plain.load_state_dict(weights)
    return plain


def _with_ema(model: AMLPolicy, ema: dict[str, torch.Tensor] | None) -> AMLPolicy:
    if ema is None:
        return model
    import copy

    shadow = copy.deepcopy(model)
    shadow.load_state_dict(ema)
    return shadow
