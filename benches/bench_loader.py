"""Loader throughput and peak memory against LeRobotDataset, in one run on the same frames.

    .venv/bin/python benches/bench_loader.py [--fixtures DIR] [--skip-png]

Items/s with 16-step action chunks, batch 32, shuffled (RandomSampler, seed 0), after one
warm-up batch, with num_workers 0 and 2; each loader runs in a process of its own, whose peak
resident memory (its own and its workers', summed) is reported.

- PNG / numbers (fixtures written by lerobot's writer, 40 episodes x 100 frames at 20 fps):
  LeRobotDataset + delta_timestamps, our raw mode (the same native chunks) and UniActDataset
  on the converted mix.
- Video: the 200-episode, two-camera 256x256 AV1 fixture of benches/bench_convert.py
  (``--fixtures``, written there if missing), converted with ``abot convert``; both cameras
  served at 224x224. LeRobotDataset (``video_backend="pyav"``, a torchvision Resize to 224 as
  its image transform) on the converted member against UniActDataset(image_size=224): the
  same frames, decoded from the same files.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")
H, BATCH = 16, 32


def _tree_rss(pid: int) -> int:
    """Resident bytes of ``pid`` and its descendants."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            children.setdefault(int(fields[1]), []).append(int(d.name))
            rss[int(d.name)] = int(fields[21]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, IndexError, ValueError):
            continue
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        total += rss.get(p, 0)
        todo += children.get(p, [])
    return total


def measure(kind: str, root: str, workers: int, batches: int, extra: dict) -> dict:
    """Runs in a child process: items/s of one loader (its parent samples the memory)."""
    import torch
    from torch.utils.data import DataLoader, RandomSampler

    g = torch.Generator().manual_seed(0)
    if kind == "lerobot":
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        kw = {}
        if extra.get("video"):
            from torchvision.transforms import Resize

            kw = {"video_backend": "pyav", "image_transforms": Resize((224, 224))}
        ds = LeRobotDataset(
            "bench/x",
            root=root,
            tolerance_s=1e-4,
            delta_timestamps={"action": [i / 20 for i in range(H)]},
            **kw,
        )
        loader = DataLoader(ds, BATCH, sampler=RandomSampler(ds, generator=g), num_workers=workers)
    else:
        from abot.data.loader import RawDataset, UniActDataset, make_loader

        if kind == "raw":
            ds = RawDataset(root, H, images=extra["images"])
        else:
            ds = UniActDataset(root, H, image_size=extra.get("image_size"))
        loader = make_loader(
            ds,
            BATCH,
            sampler=RandomSampler(ds, generator=g),
            num_workers=workers,
            persistent_workers=True,
        )
    it = iter(loader)
    next(it)  # warm-up: worker start-up and first decodes
    t0 = time.perf_counter()
    n = 0
    for _ in range(batches):
        try:
            b = next(it)
        except StopIteration:
            it = iter(loader)
            b = next(it)
        n += len(b["action"])
    return {"items_s": n / (time.perf_counter() - t0)}


def child(kind: str, root: Path, workers: int, batches: int, **extra: object) -> dict:
    code = (
        f"import json, sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
        "import bench_loader as b; "
        f"print(json.dumps(b.measure({kind!r}, {str(root)!r}, {workers}, {batches}, {extra!r})))"
    )
    # Memory is sampled from here: a sampling thread inside would take the GIL from the loader.
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True
    )
    peak = 0
    while proc.poll() is None:
        peak = max(peak, _tree_rss(proc.pid))
        time.sleep(0.05)
    out = proc.stdout.read() if proc.stdout else ""
    if proc.returncode:
        raise RuntimeError(f"{kind} loader on {root} failed ({proc.returncode})")
    return {**json.loads(out.strip().splitlines()[-1]), "peak_mb": peak / 2**20}


def png_rows(tmp: Path) -> list[tuple]:
    from abot.data.convert import convert
    from abot.data.fixtures import write_libero
    from abot.data.source import Source

    rows = []
    for label, cams in (("numbers only", ()), ("one 64x64 PNG image", ("image",))):
        root = write_libero(tmp / f"src{len(cams)}", 40, 100, 64, cameras=cams)
        src = Source.from_preset("libero", root)
        src = Source(
            **{**src.__dict__, "cameras": {f"observation.images.{c}": "main" for c in cams}}
        )
        convert([src], tmp / f"out{len(cams)}", progress=False)
        images = [f"observation.images.{c}" for c in cams]
        for workers in (0, 2):
            peer = child("lerobot", root, workers, 15 if cams else 40)
            raw = child("raw", root, workers, 300, images=images)
            uni = child("uniact", tmp / f"out{len(cams)}", workers, 300)
            rows.append((label, workers, peer, raw, uni))
            print(label, workers, peer, raw, uni, file=sys.stderr)
    return rows


def video_rows(fixtures: Path, tmp: Path) -> list[tuple]:
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_convert import fixture, source_file

    root = fixture(fixtures, "video", 200)
    out = tmp / "video-mix"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "abot",
            "convert",
            str(source_file(tmp, root, True)),
            "--out",
            str(out),
        ],
        check=True,
        capture_output=True,
    )
    member = out / "datasets" / root.name
    rows = []
    for workers in (0, 2):
        peer = child("lerobot", member, workers, 8, video=True)
        uni = child("uniact", out, workers, 40, image_size=224)
        rows.append(("two 256x256 AV1 videos, served at 224x224", workers, peer, uni))
        print(rows[-1], file=sys.stderr)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--fixtures", type=Path, default=Path(tempfile.gettempdir()) / "abot-bench")
    parser.add_argument("--skip-png", action="store_true", help="only the video fixture")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="abot-bench-loader-"))
    try:
        png = [] if args.skip_png else png_rows(tmp)
        video = video_rows(args.fixtures, tmp)
    finally:
        shutil.rmtree(tmp)
    now = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"\n{now}, {platform.processor() or platform.machine()}, {os.cpu_count()} cores")

    def cell(r: dict) -> str:
        return f"{r['items_s']:,.0f} ({r['peak_mb']:,.0f} MB)"

    if png:
        print(
            "\n| fixture | workers | LeRobotDataset | ours, raw mode | ours, UniACT "
            "| raw / lerobot | UniACT / lerobot |\n|---|---|---|---|---|---|---|"
        )
        for label, w, p, r, u in png:
            print(
                f"| {label} | {w} | {cell(p)} | {cell(r)} | {cell(u)} "
                f"| {r['items_s'] / p['items_s']:,.0f}x | {u['items_s'] / p['items_s']:,.0f}x |"
            )
    print(
        "\n| fixture | workers | LeRobotDataset (pyav) | UniActDataset | ratio |"
        "\n|---|---|---|---|---|"
    )
    for label, w, p, u in video:
        print(f"| {label} | {w} | {cell(p)} | {cell(u)} | {u['items_s'] / p['items_s']:.1f}x |")
    print("\nitems/s (peak resident memory of the loader's processes)")


if __name__ == "__main__":
    main()
