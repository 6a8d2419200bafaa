"""AML policy on this machine: inference latency per chunk (batch 1) for each size and N Euler
steps, and training throughput (samples/s) for tiny and small, on a synthetic batch shaped
like the demo's (one 64×64 camera, an instruction, the 14-D state, H = 16).

    python benches/bench_policy.py [--sizes tiny small base] [--device cpu|cuda] [--bf16]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(__file__))
from timing import best  # noqa: E402

from abot.policy.config import PolicyConfig  # noqa: E402
from abot.policy.model import AMLPolicy


def batch(b: int, device: str) -> dict:
    g = torch.Generator().manual_seed(0)
    return {
        "instruction": ["push the puck to the goal"] * b,
        "observation.state": torch.randn(b, 14, generator=g).to(device),
        "camera_mask": torch.ones(b, 1, dtype=torch.bool),
        "observation.images.main": torch.randint(
            0, 255, (b, 3, 64, 64), generator=g, dtype=torch.uint8
        ).to(device),
        "action": torch.randn(b, 16, 14, generator=g).to(device),
        "action_mask": torch.ones(b, 16, 14, dtype=torch.bool).to(device),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", nargs="*", default=["tiny", "small", "base"])
    ap.add_argument("--train-sizes", nargs="*", default=["tiny", "small"])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--batch", type=int, default=64)
    args = ap.parse_args()
    dev = args.device
    sync = torch.cuda.synchronize if dev.startswith("cuda") else (lambda: None)
    print(
        f"# {time.strftime('%Y-%m-%d %H:%M')} {platform.node()} {platform.processor()} "
        f"torch {torch.__version__} threads {torch.get_num_threads()} device {dev} "
        f"bf16 {args.bf16}"
    )
    print("| size | parameters | N = 2 (ms) | N = 4 (ms) | N = 10 (ms) |")
    print("|---|---|---|---|---|")
    one = batch(1, dev)
    for size in args.sizes:
        torch.manual_seed(0)
        m = AMLPolicy(PolicyConfig(size=size, cameras=("main",), vocabulary=("push",))).to(dev)
        m.eval()
        params = sum(p.numel() for p in m.parameters())
        cells = []
        for n in (2, 4, 10):

            def call(n=n, m=m):
                with torch.autocast(dev.split(":")[0], torch.bfloat16, enabled=args.bf16):
                    m.sample(one, steps=n)
                sync()

            repeat = 3 if size == "base" else 20
            cells.append(f"{best(call, repeat) * 1e3:.2f}")
        print(f"| {size} | {params / 1e6:.2f} M | " + " | ".join(cells) + " |")
    print()
    print(f"| size | K draws | training samples/s (batch {args.batch}) | step (ms) |")
    print("|---|---|---|---|")
    big = batch(args.batch, dev)
    for size in args.train_sizes:
        for k in (2, 4):
            torch.manual_seed(0)
            m = AMLPolicy(
                PolicyConfig(size=size, cameras=("main",), vocabulary=("push",), k_draws=k)
            ).to(dev)
            opt = torch.optim.AdamW(m.parameters(), lr=1e-4)

            def step(m=m, opt=opt):
                with torch.autocast(dev.split(":")[0], torch.bfloat16, enabled=args.bf16):
                    loss = m(big)["loss"]
                opt.zero_grad()
                loss.backward()
                opt.step()
                sync()

            t = best(step, 5)
            print(f"| {size} | {k} | {args.batch / t:.0f} | {t * 1e3:.0f} |")


if __name__ == "__main__":
    main()
