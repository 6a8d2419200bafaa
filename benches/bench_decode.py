"""Random-frame decoding: our PyAV reader (abot.data.video.VideoFrames, what the loader uses)
against torchcodec's VideoDecoder, on the conversion benchmark's video fixture, in one run.

    .venv/bin/python benches/bench_decode.py [--fixtures DIR] [--frames N] [--repeat R]

Both keep one decoder per file open and decode on one thread; each request is one frame at a
random frame time of a random file. torchcodec needs FFmpeg's shared libraries (Debian:
libavcodec59 libavformat59 libavutil57 libswscale6 libavdevice59 libavfilter8 libswresample4);
without them it is reported as not loadable. The frames of both are compared bit for bit.
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_convert import fixture  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--fixtures", type=Path, default=Path(tempfile.gettempdir()) / "abot-bench")
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    import av

    from abot.data.video import VideoFrames

    root = fixture(args.fixtures, "video", 200)
    files = sorted(str(p) for p in root.glob("videos/*/chunk-*/*.mp4"))
    count = {}
    for f in files:
        with av.open(f) as c:
            count[f] = c.streams.video[0].frames
    rng = np.random.default_rng(0)
    picks = rng.integers(0, len(files), args.frames)
    reqs = [(files[i], int(rng.integers(0, count[files[i]])) / 20) for i in picks]

    def ours() -> list[np.ndarray]:
        vf = VideoFrames(threads=1)
        try:
            return [vf.frames(f, [t])[0] for f, t in reqs]
        finally:
            vf.close()

    def theirs() -> list[np.ndarray]:
        from torchcodec.decoders import VideoDecoder

        open_: dict[str, VideoDecoder] = {}
        out = []
        for f, t in reqs:
            if f not in open_:
                open_[f] = VideoDecoder(
                    f, seek_mode="approximate", num_ffmpeg_threads=1, dimension_order="NHWC"
                )
            out.append(open_[f].get_frames_played_at([t]).data[0].numpy())
        return out

    try:
        theirs_ok: str | None = None
        reference = theirs()
    except Exception as e:  # noqa: BLE001 - any load failure is the answer
        theirs_ok, reference = f"not loadable ({type(e).__name__})", []
    rates: dict[str, list[float]] = {"PyAV (VideoFrames)": [], "torchcodec": []}
    for _ in range(args.repeat):  # interleaved: a shared VM's speed drifts
        for name, fn in (("PyAV (VideoFrames)", ours), ("torchcodec", theirs)):
            if name == "torchcodec" and theirs_ok:
                continue
            t0 = time.perf_counter()
            got = fn()
            rates[name].append(len(reqs) / (time.perf_counter() - t0))
    same = bool(reference) and all(
        np.array_equal(a, b) for a, b in zip(ours(), reference, strict=True)
    )
    when = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"{when}, {platform.machine()}, {len(got)} random frames, av {av.__version__}")
    print("| decoder | frames/s (median of runs) | runs |")
    print("|---|---|---|")
    for name, r in rates.items():
        if not r:
            print(f"| {name} | {theirs_ok} | |")
            continue
        runs = ", ".join(f"{x:.0f}" for x in r)
        print(f"| {name} | {sorted(r)[len(r) // 2]:.0f} | {runs} |")
    print(f"frames bit-identical: {same}")


if __name__ == "__main__":
    main()
