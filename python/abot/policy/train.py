"""``abot train``: the AML policy (and/or the FAST head) on a UniACT dataset.

One :class:`TrainConfig` holds every setting; named recipes (:data:`RECIPES`) give the report's
two stages — ``pretrain`` (flow + FAST heads) and ``sft`` (from a checkpoint, lower learning
rate, dropout, action-noise perturbation) — and ``demo``. AdamW with linear warm-up and cosine
decay, gradient clipping, optional EMA of the weights, bf16 autocast on GPU.

Runs under torchrun as DDP (gloo on CPU, nccl on GPU); each rank draws its own positions of
the one sample stream (:class:`abot.data.sampling.FrameSampler`). A checkpoint
(``out/checkpoints/step_XXXXXXX/``) holds the weights (safetensors), the EMA, the optimiser,
the schedule, the sampler's position and every RNG state, so a resumed run continues the same
sample stream and ends with the same weights as one that never stopped. Metrics go to
``out/metrics.jsonl``; validation reports the MAE in unified units (m, rad, gripper 0–1) per
dataset and embodiment on held-out episodes.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from abot.data.loader import to_torch
from abot.keys import ACTION, ACTION_MASK, IMAGE_PREFIX
from abot.policy.config import TrainConfig
from abot.policy.features import vocabulary
from abot.policy.model import POLICY_FILE, AMLPolicy
from abot_core.codec import GRIPPER_DIMS, POS_DIMS, ROT_DIMS

CHECKPOINTS = "checkpoints"
METRICS = "metrics.jsonl"


def lr_at(cfg: TrainConfig, step: int) -> float:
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


def _device(cfg: TrainConfig, rank: int) -> torch.device:
    if cfg.device != "auto":
        return torch.device(cfg.device)
    if torch.cuda.is_available():
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", rank)))
    return torch.device("cpu")


def _split_rule(text: str) -> Any:
    from abot.data.split import SplitRule

    kind, _, n = text.partition(":")
    try:
        return SplitRule(kind, int(n or 1))
    except ValueError as e:
        raise ValueError(f"val_split {text!r}: expected KIND:N ({e})") from None


class Data:
    """The dataset, its train/validation split and the training sampler of one rank."""

    def __init__(self, cfg: TrainConfig, rank: int, world: int) -> None:
        from abot.data.loader import UniActDataset
        from abot.data.sampling import FrameIndex, FrameSampler, frame_probabilities
        from abot.data.split import validation_episodes

        if not cfg.data:
            raise ValueError("TrainConfig.data: give the UniACT dataset folder (--data)")
        self.ds = UniActDataset(
            cfg.data,
            horizon=cfg.horizon,
            mode=cfg.norm,  # type: ignore[arg-type]
            cameras=None if cfg.cameras is None else list(cfg.cameras),
            native_state=cfg.native_state,
            image_size=cfg.image_size or None,
        )
        index = FrameIndex.from_dataset(self.ds)
        rule = _split_rule(cfg.val_split)
        self.val_episodes = validation_episodes(
            index, {n: rule for n in index.dataset_names}, seed=cfg.seed
        )
        val = index.restrict(self.val_episodes)
        self.train_frames = ~val
        p = frame_probabilities(index, cfg.sampling, keep=~val, inner=cfg.inner)
        self.sampler = FrameSampler(p, seed=cfg.seed, rank=rank, world_size=world)
        frames = np.flatnonzero(val)
        take = np.linspace(0, len(frames) - 1, min(cfg.val_frames, len(frames))).astype(int)
        self.val_frames = frames[take] if len(frames) else frames
        self.cameras = tuple(self.ds.cameras)
        first = self.ds.get_batch([0])
        shapes = {first[IMAGE_PREFIX + c].shape[-2:] for c in self.cameras}
        if any(h != w for h, w in shapes):
            raise ValueError(
                f"cameras {list(self.cameras)} are stored at {sorted(shapes)}; the policy takes "
                "square images: set image_size"
            )
        self.image_size = max((w for _, w in shapes), default=0)
        self.vocabulary = tuple(vocabulary(list(self.ds.tasks.values())))


def _fast_tokenizer(cfg: TrainConfig, data: Data, out: Path) -> tuple[Any, int]:
    """The FAST tokenizer of this run, fitted once on up to 5,000 training chunks (rank 0), and
    the longest token sequence among them."""
    from abot_core.fast import FastTokenizer

    path = out / "fast_tokenizer"
    if not (path / "tokenizer.json").is_file() and _rank() == 0:
        rng = np.random.default_rng(cfg.seed)
        keep = np.setdiff1d(np.arange(len(data.ds)), data.val_frames)
        idx = rng.choice(keep, size=min(5000, len(keep)), replace=False)
        chunks = data.ds.get_batch(np.sort(idx))[ACTION].astype(np.float64)
        tok = FastTokenizer.fit(chunks, scale=cfg.fast_scale, vocab_size=cfg.fast_vocab)
        tok.save(path)
        longest = max(len(t) for t in tok.encode(chunks))
        (path / "abot_longest.json").write_text(json.dumps({"longest": longest}))
    _barrier()
    longest = json.loads((path / "abot_longest.json").read_text())["longest"]
    return FastTokenizer.load(path), int(longest)


def _rank() -> int:
    return torch.distributed.get_rank() if torch.distributed.is_initialized() else 0


def _barrier() -> None:
    if torch.distributed.is_initialized():
        torch.distributed.barrier()


def _param_groups(model: nn.Module, weight_decay: float) -> list[dict[str, Any]]:
    decay = [p for p in model.parameters() if p.ndim >= 2]
    rest = [p for p in model.parameters() if p.ndim < 2]
    return [{"params": decay, "weight_decay": weight_decay}, {"params": rest, "weight_decay": 0.0}]


def latest_checkpoint(out: str | Path) -> Path | None:
    """The newest complete checkpoint under ``out`` (or ``out`` itself if it is one, or a
    policy folder written by :meth:`AMLPolicy.save_pretrained`)."""
    out = Path(out)
    if (out / "state.json").is_file() or (out / POLICY_FILE).is_file():
        return out
    found = sorted((out / CHECKPOINTS).glob("step_*/state.json")) if out.is_dir() else []
    return found[-1].parent if found else None


def _save(
    out: Path,
    step: int,
    model: AMLPolicy,
    ema: dict[str, torch.Tensor] | None,
    opt: torch.optim.Optimizer,
    data: Data,
    loader: Any,
    gen: torch.Generator,
    cfg: TrainConfig,
    keep: int,
) -> Path:
    final = out / CHECKPOINTS / f"step_{step:07d}"
    tmp = final.with_name(final.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    model.save_pretrained(tmp, cfg.data, (data.ds.mode, data.ds.level), ema)
    torch.save(
        {
            "optimizer": opt.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "generator": gen.get_state(),
        },
        tmp / "optimizer.pt",
    )
    if (out / "fast_tokenizer").is_dir():
        shutil.copytree(out / "fast_tokenizer", tmp / "fast_tokenizer")
    state = {
        "step": step,
        "train": asdict(cfg),
        "policy": model.cfg.to_dict(),
        "sampler": loader.state_dict(),
        "mode": data.ds.mode,
        "level": data.ds.level,
    }
    (tmp / "state.json").write_text(json.dumps(state, indent=1))
    os.replace(tmp, final)
    done = sorted((out / CHECKPOINTS).glob("step_???????"))
    for old in done[:-keep]:
        shutil.rmtree(old)
    return final


@torch.no_grad()
def validate_fast(model: AMLPolicy, data: Data, cfg: TrainConfig, tokenizer: Any) -> dict[str, Any]:
    """The FAST head on the validation frames: greedy tokens decoded by the tokenizer's
    relaxed decode; chunks that do not decode are counted (never scored as zero actions), the
    MAE (unified units) is over the ones that do."""
    from abot.policy.fast_head import decode_tokens

    was = model.training
    model.eval()
    failures, errs = 0, []
    for i in range(0, len(data.val_frames), cfg.batch_size):
        batch = data.ds.get_batch(data.val_frames[i : i + cfg.batch_size])
        tb = to_torch(batch)
        actions, valid = decode_tokens(tokenizer, model.sample_tokens(tb), cfg.horizon)
        failures += int((~valid).sum())
        d = batch["dataset_id"]
        p_u = data.ds.unnormalize_actions(actions, d)
        t_u = data.ds.unnormalize_actions(batch[ACTION], d)
        m = batch[ACTION_MASK] & valid[:, None, None]
        errs.append(np.abs(p_u - t_u)[m])
    model.train(was)
    e = np.concatenate(errs) if errs else np.zeros(0)
    n = len(data.val_frames)
    return {
        "chunks": n,
        "decode_failures": failures,
        "mae": float(e.mean()) if len(e) else float("nan"),
    }


@torch.no_grad()
def validate(
    model: AMLPolicy, data: Data, cfg: TrainConfig, device: torch.device
) -> dict[str, Any]:
    """Validation MAE of the sampled chunks in unified units, overall and per dataset and
    embodiment, over the valid (unmasked, in-episode) entries; also split by position (m),
    rotation (rad) and gripper."""
    if not len(data.val_frames) or (model.flow is None and model.mlp is None):
        return {}
    was = model.training
    model.eval()
    gen = torch.Generator().manual_seed(cfg.seed)
    errs, masks, ds_ids, emb_ids = [], [], [], []
    for i in range(0, len(data.val_frames), cfg.batch_size):
        idx = data.val_frames[i : i + cfg.batch_size]
        batch = data.ds.get_batch(idx)
        tb = to_torch(batch)
        pred = model.sample(tb, steps=cfg.steps, generator=gen).float().cpu().numpy()
        d = batch["dataset_id"]
        p_u = data.ds.unnormalize_actions(pred, d)
        t_u = data.ds.unnormalize_actions(batch[ACTION], d)
        errs.append(np.abs(p_u - t_u))
        masks.append(batch[ACTION_MASK])
        ds_ids.append(d)
        emb_ids.append(batch["embodiment_id"])
    err, mask = np.concatenate(errs), np.concatenate(masks)
    ds_id, emb_id = np.concatenate(ds_ids), np.concatenate(emb_ids)
    dims = {"pos": list(POS_DIMS), "rot": list(ROT_DIMS), "grip": list(GRIPPER_DIMS)}

    def block(rows: np.ndarray) -> dict[str, float]:
        e, m = err[rows], mask[rows]
        out = {"mae": float(e[m].mean()) if m.any() else float("nan")}
        for name, cols in dims.items():
            mm = m[..., cols]
            out[f"mae_{name}"] = float(e[..., cols][mm].mean()) if mm.any() else float("nan")
        return out

    names = [d["name"] for d in data.ds.meta["datasets"]]
    embodiments = list(data.ds.meta["embodiments"])
    result: dict[str, Any] = {"overall": block(np.ones(len(err), dtype=bool))}
    result["datasets"] = {names[int(d)]: block(ds_id == d) for d in np.unique(ds_id)}
    result["embodiments"] = {embodiments[int(e)]: block(emb_id == e) for e in np.unique(emb_id)}
    model.train(was)
    return result


def train(cfg: TrainConfig) -> Path:
    """Runs (or resumes, if ``out`` holds a checkpoint) training; returns the final
    checkpoint's folder."""
    return run(cfg)[0]


def run(cfg: TrainConfig) -> tuple[Path, AMLPolicy]:
    """:func:`train`, also returning this rank's trained model."""
    from abot.data.loader import make_loader

    rank, world = _dist()
    device = _device(cfg, rank)
    out = Path(cfg.out)
    torch.manual_seed(cfg.seed + rank)
    gen = torch.Generator().manual_seed(cfg.seed * 1000 + rank)
    data = Data(cfg, rank, world)
    resume = latest_checkpoint(out) if (out / CHECKPOINTS).is_dir() else None
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    _barrier()
    pcfg = cfg.policy_config(data.cameras, data.vocabulary, data.image_size, data.ds.native_dim)
    tokenizer = None
    if cfg.head in ("fast", "both"):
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
    ema = {k: v.detach().clone() for k, v in model.state_dict().items()} if cfg.ema > 0 else None
    buffers = {k for k, _ in model.named_buffers()}  # constants: copied, not averaged
    opt = torch.optim.AdamW(_param_groups(model, cfg.weight_decay), lr=cfg.lr, betas=(0.9, 0.95))
    step = 0
    if resume is not None:
        state = json.loads((resume / "state.json").read_text())
        model.load_weights(resume)
        if ema is not None and (resume / "ema.safetensors").is_file():
            from safetensors.torch import load_file

            ema = {k: v.to(device) for k, v in load_file(str(resume / "ema.safetensors")).items()}
        extra = torch.load(resume / "optimizer.pt", weights_only=False)
        opt.load_state_dict(extra["optimizer"])
        torch.set_rng_state(extra["torch_rng"])
        gen.set_state(extra["generator"])
        step = int(state["step"])
        data.sampler.load_state_dict(state["sampler"])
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
            pair[0].append(ema[k])
            pair[1].append(v)
    ddp = (
        nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
        if world > 1
        else model
    )
    loader = make_loader(
        data.ds,
        cfg.batch_size,
        data.sampler,
        num_workers=cfg.workers,
        persistent_workers=cfg.workers > 0,
        drop_last=True,
    )
    autocast = device.type == "cuda"
    metrics = (out / METRICS).open("a") if rank == 0 else None
    bar = None
    if rank == 0 and cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.max_steps, initial=step, desc="train", unit="step")
    t0, seen = time.perf_counter(), 0
    # Steps whose gradient was clipped and steps, since the last metrics row (the count stays
    # on the device: reading it every step would synchronise a GPU).
    clipped: torch.Tensor | int = 0
    since = 0
    model.train()
    last = resume
    while step < cfg.max_steps:
        for batch in loader:
            if step >= cfg.max_steps:
                break
            for g in opt.param_groups:
                g["lr"] = lr_at(cfg, step)
            if cfg.action_noise > 0:
                noise = torch.randn(batch[ACTION].shape, generator=gen) * cfg.action_noise
                batch[ACTION] = batch[ACTION] + noise * batch[ACTION_MASK]
            fast_targets, cut = None, 0
            if tokenizer is not None:
                seqs = tokenizer.encode(batch[ACTION].double().numpy())
                cut = sum(len(t) > pcfg.fast_len for t in seqs)
                fast_targets = model.fast.targets(seqs)  # type: ignore[union-attr]
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
                losses = ddp(batch, gen, fast_targets)
            opt.zero_grad(set_to_none=True)
            losses["loss"].backward()
            gnorm = nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
            clipped, since = clipped + (gnorm > cfg.clip), since + 1
            opt.step()
            if ema is not None:
                with torch.no_grad():
                    torch._foreach_lerp_(averaged[0], averaged[1], 1 - cfg.ema)
                    if copied[0]:
                        torch._foreach_copy_(copied[0], copied[1])
            step += 1
            seen += len(batch[ACTION]) * world
            if bar is not None:
                bar.update(1)
            if metrics is not None and (step % cfg.log_every == 0 or step == cfg.max_steps):
                rate = seen / (time.perf_counter() - t0)
                row: dict[str, object] = {
                    "step": step,
                    "lr": lr_at(cfg, step - 1),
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
            if step % cfg.val_every == 0 or step == cfg.max_steps:
                if rank == 0 and metrics is not None:
                    shadow = _with_ema(model, ema)
                    v = validate(shadow, data, cfg, device)
                    row = {"step": step, "validation": v}
                    if tokenizer is not None and len(data.val_frames):
                        row["validation_fast"] = validate_fast(shadow, data, cfg, tokenizer)
                    metrics.write(json.dumps(row) + "\n")
                    metrics.flush()
            if step % cfg.ckpt_every == 0 or step == cfg.max_steps:
                if rank == 0:
                    last = _save(out, step, model, ema, opt, data, loader, gen, cfg, cfg.keep)
                _barrier()
        else:
            data.sampler.set_epoch(data.sampler.epoch + 1)
    if bar is not None:
        bar.close()
    if metrics is not None:
        metrics.close()
    _barrier()
    if last is None:
        last = latest_checkpoint(out)
    assert last is not None
    return last, model


def _with_ema(model: AMLPolicy, ema: dict[str, torch.Tensor] | None) -> AMLPolicy:
    if ema is None:
        return model
    import copy

    shadow = copy.deepcopy(model)
    shadow.load_state_dict(ema)
    return shadow
