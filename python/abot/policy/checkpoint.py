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

from abot.policy import parallel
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


def _random_states(gen: torch.Generator, device: torch.device) -> dict[str, Any]:
    states = {"torch_rng": torch.get_rng_state(), "generator": gen.get_state()}
    if device.type == "cuda":  # dropout draws from the device's own generator
        states["cuda_rng"] = torch.cuda.get_rng_state(device)
    return states


def restore_random_states(folder: Path, gen: torch.Generator, device: torch.device) -> None:
    """Sets this rank's random states, and ``gen``'s, to those a checkpoint saved for it."""
    rank = parallel.rank()
    path = folder / f"rng_rank{rank}.pt"
    if not path.is_file() and rank == 0 and (folder / "optimizer.pt").is_file():
        path = folder / "optimizer.pt"  # written before the states moved to one file per rank
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no random states for rank {rank}; resume on the number of processes the "
            "checkpoint was saved from"
        )
    states = torch.load(path, weights_only=False)
    torch.set_rng_state(states["torch_rng"])
    gen.set_state(states["generator"])
    if device.type == "cuda" and "cuda_rng" in states:
        torch.cuda.set_rng_state(states["cuda_rng"], device)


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
    device: torch.device,
    sharded: bool,
) -> Path:
    """Every rank calls it (a collective under torchrun). Rank 0 writes the policy, the
    optimiser and the run's state; each rank writes its own random states, rng_rank{r}.pt, so
    that a resumed run draws every rank's noise where it left off. Under FSDP the weights,
    optimiser state and EMA are sharded (``parallel.save_sharded``) and the gathered weights
    and EMA are saved as a policy too, so inference needs no process group."""
    rank = parallel.rank()
    final = out / CHECKPOINTS / f"step_{step:07d}"
    tmp = final.with_name(final.name + ".partial")
    if rank == 0:
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
    parallel.barrier()
    torch.save(_random_states(gen, device), tmp / f"rng_rank{rank}.pt")
    if sharded:
        parallel.save_sharded(tmp, model, opt, ema)
        weights = parallel.full_state(model)
        averaged = {k: parallel.full(v) for k, v in ema.items()} if ema is not None else None
    parallel.barrier()  # every shard and random state is on disk
    if rank == 0:
        mode = (data.ds.mode, data.ds.level)
        if sharded:
            model.save_pretrained(tmp, cfg.data.path, mode, averaged, weights)
        else:
            model.save_pretrained(tmp, cfg.data.path, mode, ema)
            torch.save({"optimizer": opt.state_dict()}, tmp / "optimizer.pt")
        _finish(out, tmp, final, step, loader, cfg, keep)
    parallel.barrier()
    return final
