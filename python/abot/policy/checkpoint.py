"""Training checkpoints: a saved policy (:meth:`AMLPolicy.save_pretrained`) plus what resuming
needs — the optimiser, every random state, the sampler's position and the run's config —
written to a partial folder and renamed into place once complete."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch

from abot.policy.config import TrainConfig, to_dict
from abot.policy.data import Data
from abot.policy.model import POLICY_FILE, AMLPolicy

CHECKPOINTS = "checkpoints"


def latest_checkpoint(out: str | Path) -> Path | None:
    """The newest complete checkpoint under ``out`` (or ``out`` itself if it is one, or a
    policy folder written by :meth:`AMLPolicy.save_pretrained`)."""
    out = Path(out)
    if (out / "state.json").is_file() or (out / POLICY_FILE).is_file():
        return out
    found = sorted((out / CHECKPOINTS).glob("step_*/state.json")) if out.is_dir() else []
    return found[-1].parent if found else None


def _finish(
    out: Path, tmp: Path, final: Path, step: int, loader: Any, cfg: TrainConfig, keep: int
) -> Path:
    if (out / "fast_tokenizer").is_dir():
        shutil.copytree(out / "fast_tokenizer", tmp / "fast_tokenizer")
    state = {"step": step, "train": to_dict(cfg), "sampler": loader.state_dict()}
    (tmp / "state.json").write_text(json.dumps(state, indent=1))
    os.replace(tmp, final)
    done = sorted((out / CHECKPOINTS).glob("step_???????"))
    for old in done[:-keep]:
        shutil.rmtree(old)
    return final


def save_sharded_checkpoint(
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
    """:func:`save_checkpoint` of an FSDP run (every rank calls it): the sharded weights,
    optimiser state and EMA with each rank's random states (``parallel.save_sharded``), and the
    gathered weights and EMA as a saved policy, so inference needs no process group."""
    from abot.policy import parallel

    rank = torch.distributed.get_rank()
    final = out / CHECKPOINTS / f"step_{step:07d}"
    tmp = final.with_name(final.name + ".partial")
    if rank == 0:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    torch.distributed.barrier()
    rng = {"torch_rng": torch.get_rng_state(), "generator": gen.get_state()}
    parallel.save_sharded(tmp, model, opt, ema, rng)
    weights = parallel.full_state(model)
    averaged = {k: parallel.full(v) for k, v in ema.items()} if ema is not None else None
    torch.distributed.barrier()  # every shard and random state is on disk
    if rank == 0:
        model.save_pretrained(tmp, cfg.data.path, (data.ds.mode, data.ds.level), averaged, weights)
        _finish(out, tmp, final, step, loader, cfg, keep)
    torch.distributed.barrier()
    return final


def save_checkpoint(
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
    model.save_pretrained(tmp, cfg.data.path, (data.ds.mode, data.ds.level), ema)
    torch.save(
        {
            "optimizer": opt.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "generator": gen.get_state(),
        },
        tmp / "optimizer.pt",
    )
    return _finish(out, tmp, final, step, loader, cfg, keep)
