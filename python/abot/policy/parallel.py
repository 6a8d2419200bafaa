"""Sharded data parallelism (``parallel=fsdp``) on torch's FSDP2 (``fully_shard``) and its
checkpoints on ``torch.distributed.checkpoint``.

Each VLM decoder layer, each vision block and each action-expert block is one FSDP unit; the
rest (embeddings, projections, heads) is the root's. Parameters, gradients and optimiser states
are sharded over the ranks; a unit's full weights exist only during its forward and backward.
On a GPU the units compute in bf16 with fp32 gradient reductions and fp32 master weights (the
optimiser steps the fp32 shards); on a CPU (gloo) everything stays fp32, which is how the tests
run it. A checkpoint holds the sharded state in ``dcp/`` (for resuming under FSDP on the same
number of ranks) and the gathered weights as a saved policy (for single-process inference, ``abot
eval`` and ``abot serve``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

DCP = "dcp"


def rank() -> int:
    """This process's rank under torchrun, 0 without a process group."""
    return torch.distributed.get_rank() if torch.distributed.is_initialized() else 0


def barrier() -> None:
    """Waits for every rank (nothing to wait for without a process group)."""
    if torch.distributed.is_initialized():
        torch.distributed.barrier()


def shard_units(model: nn.Module) -> list[nn.Module]:
    """The blocks FSDP shards one by one: VLM decoder layers, vision blocks, DiT blocks."""
    from abot.policy.dit import ActionExpert

    units: list[nn.Module] = []
    features = getattr(model.features, "base", model.features)  # under a 3D stream
    vlm = getattr(features, "vlm", None)
    if vlm is not None:
        units += list(vlm.language_model.layers)
        units += list(vlm.visual.blocks)
    flow = getattr(model, "flow", None)
    if flow is not None and isinstance(flow.model, ActionExpert):
        units += list(flow.model.blocks)
    return units


def fully_shard_policy(model: nn.Module, device: torch.device) -> nn.Module:
    """Shards ``model`` in place over all ranks of the default process group."""
    from torch.distributed.device_mesh import init_device_mesh
    from torch.distributed.fsdp import MixedPrecisionPolicy, fully_shard

    world = torch.distributed.get_world_size()
    mesh = init_device_mesh(device.type, (world,))
    if device.type == "cuda":
        mp = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32)
    else:
        mp = MixedPrecisionPolicy()
    for unit in shard_units(model):
        fully_shard(unit, mesh=mesh, mp_policy=mp)
    fully_shard(model, mesh=mesh, mp_policy=mp)
    return model


def local(t: torch.Tensor) -> torch.Tensor:
    """This rank's shard of a DTensor (sharing its storage), or the tensor itself."""
    from torch.distributed.tensor import DTensor

    return t.to_local() if isinstance(t, DTensor) else t


def full(t: torch.Tensor) -> torch.Tensor:
    """The whole tensor, gathered from every rank (a collective), on the CPU."""
    from torch.distributed.tensor import DTensor

    return (t.full_tensor() if isinstance(t, DTensor) else t).detach().cpu()


def full_state(model: nn.Module) -> dict[str, torch.Tensor]:
    """The unsharded weights on every rank's CPU (a collective)."""
    return {k: full(v).contiguous() for k, v in model.state_dict().items()}


def save_sharded(
    folder: Path,
    model: nn.Module,
    opt: torch.optim.Optimizer,
    ema: dict[str, torch.Tensor] | None,
) -> None:
    """Every rank writes its shards of the weights, optimiser state and EMA into ``folder``/dcp
    (a collective)."""
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.state_dict import get_state_dict

    msd, osd = get_state_dict(model, opt)
    state: dict[str, Any] = {"model": msd, "optim": osd}
    if ema is not None:
        state["ema"] = ema
    dcp.save(state, checkpoint_id=str(folder / DCP))


def load_sharded(
    folder: Path,
    model: nn.Module,
    opt: torch.optim.Optimizer,
    ema: dict[str, torch.Tensor] | None,
) -> None:
    """Loads what :func:`save_sharded` wrote into the sharded ``model``, ``opt`` and ``ema``
    (in place)."""
    import torch.distributed.checkpoint as dcp
    from torch.distributed.checkpoint.state_dict import get_state_dict, set_state_dict

    msd, osd = get_state_dict(model, opt)
    state: dict[str, Any] = {"model": msd, "optim": osd}
    if ema is not None:
        state["ema"] = ema
    dcp.load(state, checkpoint_id=str(folder / DCP))
    set_state_dict(model, opt, model_state_dict=state["model"], optim_state_dict=state["optim"])
