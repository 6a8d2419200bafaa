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
    if (out / "fast_tokenizer").is_dir():
        shutil.copytree(out / "fast_tokenizer", tmp / "fast_tokenizer")
    state = {"step": step, "train": to_dict(cfg), "sampler": loader.state_dict()}
    (tmp / "state.json").write_text(json.dumps(state, indent=1))
    os.replace(tmp, final)
    done = sorted((out / CHECKPOINTS).glob("step_???????"))
    for old in done[:-keep]:
        shutil.rmtree(old)
    return final
