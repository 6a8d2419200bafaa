"""Conversion: the whole ``abot convert`` command, against the converter it replaced (frames
through lerobot's ``add_frame`` / ``save_episode``, videos decoded into PNGs), in one run.

    .venv/bin/python benches/bench_convert.py [--fixtures DIR] [--baseline REV] [--only NAME ...]

Fixtures, written by lerobot's own writer (kept in ``--fixtures`` for the next run; writing
them takes most of an hour on 2 cores):

- video: LIBERO-style, 200 episodes x 100 frames at 20 fps, two 256x256 AV1 cameras;
- numbers: LIBERO-style, 1,000 episodes x 200 frames, no cameras.

Each is converted by ``python -m abot convert`` in a fresh process (wall time of the command,
imports included; the median of ``--repeat`` runs, since a shared 2-core VM's speed moves by a
third between runs). The old converter (``abot`` at git revision ``--baseline``, with today's
``abot_core``) would take hours on the full fixtures, so it converts the first episodes only
(fixtures written with the same seed, so those episodes are the same). Sizes: the apparent
bytes of every output file (hard-linked videos counted in full) against the source's.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

BASELINE = "6c74d5a"  # the last revision whose converter wrote through lerobot's writer
FIXTURES = {
    # name: (episodes, frames per episode, camera size or 0, episodes for the old path)
    "video": (200, 100, 256, 5),
    "numbers": (1000, 200, 0, 100),
}


def fixture(folder: Path, name: str, episodes: int) -> Path:
    """The fixture ``name`` with ``episodes`` episodes, written once."""
    from abot.data.fixtures import write_libero

    _, length, size, _ = FIXTURES[name]
    root = folder / f"{name}{episodes}"
    if not (root / "meta" / "info.json").is_file():
        shutil.rmtree(root, ignore_errors=True)
        cams = ("image", "wrist_image") if size else ()
        print(f"writing {root} with lerobot's writer ...", file=sys.stderr)
        write_libero(root, episodes, length, size=size or 32, videos=bool(size), cameras=cams)
    return root


def source_file(folder: Path, root: Path, cameras: bool) -> Path:
    """A source file for ``root``: the libero preset, numbers only when there are no cameras."""
    path = folder / f"{root.name}.toml"
    extra = "" if cameras else "[source]\ncameras = {}\n"
    path.write_text(f'root = "{root}"\npreset = "libero"\n{extra}')
    return path


def size(root: Path) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file())


def run(src: Path, out: Path, env: dict[str, str]) -> float:
    """Wall seconds of ``abot convert SRC --out OUT`` in a fresh process."""
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "abot", "convert", str(src), "--out", str(out)],
        env=env,
        check=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    return time.perf_counter() - t0


def baseline_env(rev: str, tmp: Path) -> dict[str, str]:
    """An environment whose ``abot`` is the package at ``rev`` (``abot_core`` stays today's)."""
    repo = Path(__file__).resolve().parents[1]
    old = tmp / "baseline"
    old.mkdir()
    archive = subprocess.run(
        ["git", "-C", str(repo), "archive", rev, "python/abot"], check=True, capture_output=True
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(old)], input=archive, check=True)
    return {**os.environ, "PYTHONPATH": str(old / "python"), "HF_HUB_OFFLINE": "1"}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--fixtures", type=Path, default=Path(tempfile.gettempdir()) / "abot-bench")
    parser.add_argument("--baseline", default=BASELINE, help="git revision of the old converter")
    parser.add_argument("--repeat", type=int, default=3, help="runs of the new converter")
    parser.add_argument(
        "--only",
        choices=sorted(FIXTURES),
        nargs="*",
        default=sorted(FIXTURES),
        help="fixtures to run (default: all)",
    )
    args = parser.parse_args()
    args.fixtures.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="abot-bench-convert-"))
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    old_env = baseline_env(args.baseline, tmp)
    rows = []
    try:
        for name, (episodes, length, cam, old_episodes) in FIXTURES.items():
            if name not in args.only:
                continue
            for who, n, e, repeat in (
                ("abot convert", episodes, env, args.repeat),
                ("previous converter", old_episodes, old_env, 1),
            ):
                root = fixture(args.fixtures, name, n)
                src = source_file(tmp, root, bool(cam))
                out = tmp / f"out-{name}-{n}"
                times = sorted(run(src, out, e) for _ in range(repeat))
                seconds = times[len(times) // 2]
                frames = n * length
                rows.append((name, who, frames, times, size(out) / size(root)))
                print(
                    f"{name:8} {who:20} {frames:7} frames {seconds:7.1f} s "
                    f"{frames / seconds:9,.0f} frames/s  output/source {rows[-1][4]:.3f}",
                    file=sys.stderr,
                )
                shutil.rmtree(out)
    finally:
        shutil.rmtree(tmp)
    now = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"\n{now}, {platform.processor() or platform.machine()}, {os.cpu_count()} cores\n")
    print(
        "| fixture | converter | frames | wall time, s (runs) | frames/s (median) "
        "| output / source bytes |\n|---|---|---|---|---|---|"
    )
    for name, who, frames, times, ratio in rows:
        median = times[len(times) // 2]
        runs = ", ".join(f"{t:.1f}" for t in times)
        print(
            f"| {name} | {who} | {frames:,} | {median:.1f} ({runs}) | {frames / median:,.0f} "
            f"| {ratio:.3f} |"
        )


if __name__ == "__main__":
    main()
