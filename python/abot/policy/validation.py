"""Validation during training: the sampled chunks' MAE in unified units on held-out frames,
overall and per dataset and embodiment, and the FAST head's decoded chunks."""

from __future__ import annotations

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
