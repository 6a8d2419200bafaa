"""Validation: the sampled chunks' MAE in unified units on a run's held-out frames, overall and
per dataset and embodiment (during training, and of a saved checkpoint for ``abot eval``), and
the FAST head's decoded chunks."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from abot.data.loader import to_torch
from abot.keys import ACTION, ACTION_MASK
from abot.policy.config import TrainConfig
from abot.policy.data import Data
from abot.policy.model import AMLPolicy
from abot_core.codec import GRIPPER_DIMS, POS_DIMS, ROT_DIMS


@torch.no_grad()
def validate_fast(model: AMLPolicy, data: Data, cfg: TrainConfig, tokenizer: Any) -> dict[str, Any]:
    """The FAST head on the validation frames: greedy tokens decoded by the tokenizer's
    relaxed decode; chunks that do not decode are counted (never scored as zero actions), the
    MAE (unified units) is over the ones that do."""
    from abot.policy.fast_head import decode_tokens

    was = model.training
    model.eval()
    failures, errs = 0, []
    for i in range(0, len(data.val_frames), cfg.data.batch_size):
        batch = data.ds.get_batch(data.val_frames[i : i + cfg.data.batch_size])
        tb = to_torch(batch)
        actions, valid = decode_tokens(tokenizer, model.sample_tokens(tb), cfg.policy.horizon)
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
    for i in range(0, len(data.val_frames), cfg.data.batch_size):
        idx = data.val_frames[i : i + cfg.data.batch_size]
        batch = data.ds.get_batch(idx)
        tb = to_torch(batch)
        pred = model.sample(tb, steps=cfg.policy.steps, generator=gen).float().cpu().numpy()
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


def checkpoint_config(checkpoint: str | Path) -> tuple[Path, TrainConfig]:
    """The checkpoint folder and the :class:`TrainConfig` of the run that wrote it."""
    from abot.policy.checkpoint import latest_checkpoint
    from abot.policy.config import from_dict

    path = latest_checkpoint(checkpoint)
    if path is None:
        raise FileNotFoundError(f"{checkpoint}: no checkpoint (state.json) there")
    saved = json.loads((path / "state.json").read_text())["train"]
    return path, from_dict(TrainConfig, saved, str(path / "state.json"))


def validation_mae(checkpoint: str | Path, steps: int | None = None) -> dict[str, Any]:
    """Validation MAE of the checkpoint (EMA weights if any) on its run's held-out episodes."""
    from abot.policy.inference import TrainedPolicy

    path, cfg = checkpoint_config(checkpoint)
    if not Path(cfg.data.path).is_dir():
        raise FileNotFoundError(f"{path}: its training data {cfg.data.path} is not there")
    cfg = replace(cfg, policy=replace(cfg.policy, steps=steps or cfg.policy.steps))
    data = Data(cfg, 0, 1)
    policy = TrainedPolicy(path, steps=cfg.policy.steps)
    return validate(policy.model, data, cfg, torch.device("cpu"))


def mae_table(v: dict[str, Any]) -> str:
    """Validation MAE as a plain-text table."""
    if not v:
        return "(no validation episodes: every task has a single episode)"
    rows: list[tuple[str, ...]] = [("group", "MAE", "pos (m)", "rot (rad)", "gripper")]
    groups = [("overall", v["overall"])]
    groups += [(f"dataset {k}", b) for k, b in v.get("datasets", {}).items()]
    groups += [(f"embodiment {k}", b) for k, b in v.get("embodiments", {}).items()]
    for name, b in groups:
        rows.append((name, *(f"{b[k]:.4f}" for k in ("mae", "mae_pos", "mae_rot", "mae_grip"))))
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    return "\n".join("  ".join(x.ljust(w) for x, w in zip(r, widths, strict=True)) for r in rows)
