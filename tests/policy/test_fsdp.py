"""Sharded training (``parallel=fsdp``) on torch's FSDP2 with 2 CPU processes (gloo) and the tiny
random Qwen3-VL: the same losses and weights as one process doing the same arithmetic, and
checkpoints that resume under FSDP exactly and load for single-process inference."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytestmark = pytest.mark.slow  # torchrun with two processes

ROOT = Path(__file__).resolve().parents[2]

EQUIVALENCE = """
import copy, json, sys, torch
from abot.policy.config import PolicyConfig
from abot.policy.model import AMLPolicy
from abot.policy import parallel

torch.distributed.init_process_group("gloo")
rank = torch.distributed.get_rank()
torch.manual_seed(0)
cfg = PolicyConfig(size="tiny", features="vlm:" + sys.argv[1], cameras=("main",),
                   action_queries=4)
model = AMLPolicy(cfg).train()
with torch.no_grad():  # the zero-initialised output layers would pass no gradient
    for p in model.parameters():
        if not p.abs().sum():
            p.normal_(0, 0.02)
g = torch.Generator().manual_seed(1)
def batch():
    return {
        "instruction": ["reach the goal", "press the button"],
        "observation.state": torch.randn(2, 14, generator=g),
        "camera_mask": torch.ones(2, 1, dtype=torch.bool),
        "observation.images.main": torch.randint(0, 255, (2, 3, 32, 32), generator=g,
                                                 dtype=torch.uint8),
        "action": torch.randn(2, 16, 14, generator=g),
        "action_mask": torch.ones(2, 16, 14, dtype=torch.bool),
    }
batches = [[batch(), batch()] for _ in range(3)]  # per step, one per rank
def loss(m, b):
    return m(b, torch.Generator().manual_seed(7))["loss"]
# One process: the mean of both ranks' losses, stepped by AdamW with clipping.
ref = copy.deepcopy(model)
opt = torch.optim.AdamW(ref.parameters(), lr=1e-3)
ref_losses = []
for step in batches:
    opt.zero_grad()
    total = sum(loss(ref, b) for b in step) / 2
    total.backward()
    torch.nn.utils.clip_grad_norm_(ref.parameters(), 0.5)
    opt.step()
    ref_losses.append(float(total))
# Two ranks, sharded: each its own batch; FSDP averages the gradients.
parallel.fully_shard_policy(model, torch.device("cpu"))
opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
losses = []
for step in batches:
    opt.zero_grad()
    mine = loss(model, step[rank])
    mine.backward()
    parallel.full(torch.nn.utils.clip_grad_norm_(model.parameters(), 0.5))
    opt.step()
    both = mine.detach().clone()
    torch.distributed.all_reduce(both)
    losses.append(float(both) / 2)
weights = parallel.full_state(model)
sharded = sum(p.to_local().numel() for p in model.parameters())
if rank == 0:
    want = ref.state_dict()
    worst = max(float((weights[k] - want[k]).abs().max()) for k in want)
    total = sum(p.numel() for p in ref.parameters())
    print("RESULT" + json.dumps([ref_losses, losses, worst, sharded, total]))
"""


def _torchrun(script: Path, *args: str, timeout: int = 300) -> str:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",  # a rendezvous on a free local port
            "--nproc_per_node",
            "2",
            str(script),
            *args,
        ],
        env=env,
        cwd=ROOT,
        timeout=timeout,
        capture_output=True,
        text=True,
    )
    # The ranks' own errors come before torchrun's summary of them: keep both.
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-20000:]
    return done.stdout


TRAIN = """
from safetensors.torch import save_file
from abot.policy.config import TrainConfig, override
from abot.policy.train import close_process_group, run
# The same settings three times: 4 steps at once, then 2 and a resumed run to 4 (it builds
# everything again from the checkpoint on disk, as a new process would).
for out, steps in (("whole", 4), ("cut", 2), ("cut", 4)):
    cfg = override(TrainConfig(), [f"out={sys.argv[2]}/{out}", f"optim.max_steps={steps}",
                                   *sys.argv[3:]])
    ckpt, model = run(cfg)
    weights = parallel.full_state(model)
    if rank == 0:
        save_file(weights, f"{cfg.out}/final.safetensors")
close_process_group()
"""


def _settings(data, qwen):
    return [
        f"data.path={data}",
        "parallel=fsdp",
        f"policy.features=vlm:{qwen}",
        "policy.size=tiny",
        "policy.action_queries=4",
        "policy.k_draws=1",
        "data.batch_size=2",
        "optim.accumulate=2",
        "log.val_every=100",
        "log.log_every=1",
        "log.ckpt_every=2",
        "log.keep=5",
        "log.progress=false",
    ]


@pytest.fixture(scope="module")
def sharded_runs(mw_uniact, tmp_path_factory):
    """One torchrun (its start-up is most of the cost): the equivalence check, then the runs."""
    pytest.importorskip("transformers")
    sys.path.insert(0, str(Path(__file__).parent))
    from vlm_fixture import tiny_qwen3_vl

    tmp = tmp_path_factory.mktemp("fsdp")
    qwen = tiny_qwen3_vl(tmp / "qwen")
    script = tmp / "fsdp.py"
    script.write_text(EQUIVALENCE + TRAIN)
    stdout = _torchrun(script, str(qwen), str(tmp), *_settings(mw_uniact, qwen), timeout=600)
    line = next(x for x in stdout.splitlines() if x.startswith("RESULT"))
    return {"equivalence": json.loads(line.removeprefix("RESULT")), "out": tmp}


def test_fsdp_matches_one_process_doing_the_same_steps(sharded_runs):
    ref, got, worst, sharded, total = sharded_runs["equivalence"]
    # fp32 on one CPU: the same sums in another order (the gradient reduce-scatter).
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    assert worst <= 1e-5, worst
    assert sharded < 0.6 * total  # each rank holds about half of the parameters


def test_fsdp_checkpoints_resume_exactly_and_load_in_one_process(sharded_runs):
    from safetensors.torch import load_file

    from abot.policy.checkpoint import latest_checkpoint
    from abot.policy.inference import TrainedPolicy
    from abot.policy.validation import validation_mae

    whole, cut = sharded_runs["out"] / "whole", sharded_runs["out"] / "cut"
    step2 = whole / "checkpoints" / "step_0000002"
    assert (step2 / "dcp" / ".metadata").is_file()
    assert sorted(p.name for p in step2.glob("rng_rank*.pt")) == ["rng_rank0.pt", "rng_rank1.pt"]
    a, b = load_file(str(whole / "final.safetensors")), load_file(str(cut / "final.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    ra = [json.loads(x) for x in (whole / "metrics.jsonl").read_text().splitlines()]
    rb = [json.loads(x) for x in (cut / "metrics.jsonl").read_text().splitlines()]
    assert [r["loss"] for r in ra if "loss" in r] == [r["loss"] for r in rb if "loss" in r]
    assert [r["step"] for r in rb if "loss" in r] == [1, 2, 3, 4]
    # The checkpoint is a saved policy too: the gathered weights, loadable without torchrun.
    ckpt = latest_checkpoint(whole)
    assert ckpt is not None and ckpt.name == "step_0000004"
    saved = load_file(str(ckpt / "model.safetensors"))
    assert all(torch.equal(saved[k], a[k]) for k in a)
    policy = TrainedPolicy(ckpt, steps=2)
    obs = {
        "state": np.r_[0.0, 0.6, 0.2, 1.0, np.zeros(35)],
        "instruction": "reach the goal",
        "images": {"corner": np.zeros((32, 32, 3), np.uint8)},
    }
    assert policy.predict(obs).shape[1] == 4
    assert np.isfinite(validation_mae(ckpt, steps=2)["overall"]["mae_pos"])
