"""Loader and conversion throughput against LeRobotDataset, in one run on the same fixtures.

    .venv/bin/python benches/bench_loader.py

Fixtures (written by lerobot's writer): LIBERO-style, 40 episodes x 100 frames at 20 fps,
numbers only and with one 64x64 image feature. Items/s with 16-step action chunks, batch 32,
shuffled, num_workers 0 and 2: LeRobotDataset + delta_timestamps, our raw mode (the same native
chunks) and UniActDataset on the converted dataset (normalised unified chunks + masks).
Conversion: frames/s of `convert` (2 staging processes), from the start to the renamed output.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch
from torch.utils.data import DataLoader, RandomSampler

from abot.data.convert import convert
from abot.data.fixtures import write_libero
from abot.data.loader import RawDataset, UniActDataset, make_loader
from abot.data.source import Source

H, BATCH, EPISODES, LENGTH = 16, 32, 40, 100


def items_per_s(loader: DataLoader, batches: int) -> float:
    it = iter(loader)
    next(it)  # warm-up: worker start-up and first decode
    t0 = time.perf_counter()
    n = 0
    for _ in range(batches):
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            b = next(it)
        n += len(b["action"])
    return n / (time.perf_counter() - t0)


def main() -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    tmp = Path(tempfile.mkdtemp(prefix="abot-bench-"))
    try:
        rows = []
        for label, cams in (("numbers only", ()), ("one 64x64 image", ("image",))):
            root = write_libero(tmp / f"src{len(cams)}", EPISODES, LENGTH, 64, cameras=cams)
            src = Source.from_preset("libero", root)
            src = Source(
                **{**src.__dict__, "cameras": {f"observation.images.{c}": "main" for c in cams}}
            )
            t0 = time.perf_counter()
            convert([src], tmp / f"out{len(cams)}", workers=2, progress=False)
            conv = EPISODES * LENGTH / (time.perf_counter() - t0)
            ref = LeRobotDataset(
                "bench/x", root=root, delta_timestamps={"action": [i / 20 for i in range(H)]}
            )
            raw = RawDataset(root, H, images=[f"observation.images.{c}" for c in cams])
            uni = UniActDataset(tmp / f"out{len(cams)}", H)
            for workers in (0, 2):
                g = torch.Generator().manual_seed(0)
                peer = DataLoader(
                    ref, BATCH, sampler=RandomSampler(ref, generator=g), num_workers=workers
                )
                kw = {"batch_size": BATCH, "num_workers": workers, "persistent_workers": True}
                ours_raw = make_loader(raw, sampler=RandomSampler(raw, generator=g), **kw)
                ours_uni = make_loader(uni, sampler=RandomSampler(uni, generator=g), **kw)
                p = items_per_s(peer, 15 if cams else 40)
                r = items_per_s(ours_raw, 300)
                u = items_per_s(ours_uni, 300)
                rows.append((label, workers, p, r, u))
                print(
                    f"{label:16} workers={workers}: lerobot {p:9.0f}  raw {r:9.0f} "
                    f"({r / p:5.0f}x)  "
                    f"uniact {u:9.0f} ({u / p:5.0f}x) items/s",
                    file=sys.stderr,
                )
            rows.append((label, "convert", conv, 0, 0))
            print(f"{label:16} convert: {conv:.0f} frames/s", file=sys.stderr)
        print(
            "\n| fixture | workers | LeRobotDataset | ours, raw mode | ours, UniACT "
            "| raw / lerobot | UniACT / lerobot |"
        )
        print("|---|---|---|---|---|---|---|")
        for label, w, p, r, u in rows:
            if w == "convert":
                continue
            print(
                f"| {label} | {w} | {p:,.0f} | {r:,.0f} | {u:,.0f} "
                f"| {r / p:,.0f}x | {u / p:,.0f}x |"
            )
        print("\n| fixture | conversion (frames/s, 2 processes) |\n|---|---|")
        for label, w, p, _, _ in rows:
            if w == "convert":
                print(f"| {label} | {p:,.0f} |")
    finally:
        shutil.rmtree(tmp)


if __name__ == "__main__":
    main()
