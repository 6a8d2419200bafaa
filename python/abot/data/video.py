"""Video frames: decoding at timestamps through decoders kept open, and re-encoding.

Decoding follows lerobot's rule for which frame a timestamp means (the frame whose time is
within ``TOLERANCE_S`` of it), so the frames served here are the frames lerobot serves. A
:class:`VideoFrames` keeps up to ``max_open`` files open per process (a forked worker opens its
own) and decodes the timestamps of one file in time order, seeking only when the next one is
further ahead than the file's keyframe spacing.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

# lerobot's default `tolerance_s`: a frame belongs to a timestamp within a tenth of a millisecond.
TOLERANCE_S = 1e-4
# The re-encoding settings lerobot's writer uses (GOP 2 keeps random access to ~1 extra decode).
CODECS = {"av1": "libsvtav1", "h264": "libx264"}
GOP = 2
CRF = 30


class VideoError(ValueError):
    """A video file that cannot be read or lacks a requested frame (the message says which)."""


@dataclass
class _Open:
    container: Any
    stream: Any
    keyframe_gap: int  # the largest distance between keyframes seen, in frames


def torchcodec_loads() -> bool:
    """Whether torchcodec imports and finds FFmpeg's shared libraries (its wheel ships none)."""
    try:
        from torchcodec.decoders import VideoDecoder  # noqa: F401
    except (ImportError, OSError, RuntimeError):
        return False
    return True


class VideoFrames:
    """Frames of video files at timestamps (seconds), as (H, W, 3) uint8 RGB arrays.

    Args:
        max_open: files kept open at once (least recently used closed first).
        threads: decoder threads per file (1 suits one process per core; 0 lets FFmpeg choose).
        backend: ``"pyav"``, ``"torchcodec"`` (about 7 % faster on random frames here, the
            same frames bit for bit; needs torch and FFmpeg's shared libraries) or ``"auto"``
            (torchcodec when it loads). :meth:`near` always decodes with PyAV.
    """

    def __init__(self, max_open: int = 32, threads: int = 1, backend: str = "pyav") -> None:
        if backend not in ("pyav", "torchcodec", "auto"):
            raise ValueError(f"backend must be 'pyav', 'torchcodec' or 'auto', got {backend!r}")
        if backend == "auto":
            backend = "torchcodec" if torchcodec_loads() else "pyav"
        elif backend == "torchcodec" and not torchcodec_loads():
            raise VideoError(
                "backend 'torchcodec': torchcodec does not load (it needs torch and FFmpeg's "
                "shared libraries, e.g. Debian's libavcodec59 and libavformat59)"
            )
        self.max_open, self.threads, self.backend = max_open, threads, backend
        self._open: OrderedDict[Path, _Open] = OrderedDict()
        self._tc: OrderedDict[Path, Any] = OrderedDict()
        self._pid = os.getpid()

    def _after_fork(self) -> None:
        if self._pid != os.getpid():  # a forked child never shares its parent's decoders
            self._open, self._tc, self._pid = OrderedDict(), OrderedDict(), os.getpid()

    def _get(self, path: Path) -> _Open:
        self._after_fork()
        entry = self._open.get(path)
        if entry is not None:
            self._open.move_to_end(path)
            return entry
        import av

        try:
            container = av.open(str(path))
            stream = container.streams.video[0]
        except (OSError, av.FFmpegError, IndexError) as e:
            raise VideoError(f"{path}: not a readable video ({e})") from e
        stream.codec_context.thread_count = self.threads
        entry = self._open[path] = _Open(container, stream, keyframe_gap=1)
        while len(self._open) > self.max_open:
            self._open.popitem(last=False)[1].container.close()
        return entry

    def close(self) -> None:
        """Closes every open file."""
        for entry in self._open.values():
            entry.container.close()
        self._open.clear()
        self._tc.clear()

    def _frames_tc(self, path: Path, want: np.ndarray) -> list[np.ndarray]:
        from torchcodec.decoders import VideoDecoder

        self._after_fork()
        dec = self._tc.get(path)
        if dec is None:
            try:
                dec = self._tc[path] = VideoDecoder(
                    str(path),
                    seek_mode="approximate",
                    num_ffmpeg_threads=self.threads,
                    dimension_order="NHWC",
                )
            except (RuntimeError, ValueError) as e:
                raise VideoError(f"{path}: not a readable video ({e})") from e
            while len(self._tc) > self.max_open:
                self._tc.popitem(last=False)
        else:
            self._tc.move_to_end(path)
        # "Played at" t is the last frame starting at or before t: asking just past t finds a
        # frame whose time rounds a hair above it, and the check below keeps lerobot's rule.
        try:
            batch = dec.get_frames_played_at((want + TOLERANCE_S / 2).tolist())
        except (RuntimeError, IndexError, ValueError) as e:
            raise VideoError(
                f"{path}: no frame at {want.min():.4f}..{want.max():.4f} s ({e})"
            ) from e
        pts = batch.pts_seconds.numpy()
        bad = np.flatnonzero(np.abs(pts - want) > TOLERANCE_S)
        if len(bad):
            i = bad[0]
            raise VideoError(
                f"{path}: no frame within {TOLERANCE_S} s of {want[i]:.4f} s "
                f"(nearest decoded: {pts[i]:.4f} s)"
            )
        return list(batch.data.numpy())

    def near(self, path: str | Path, timestamps: Sequence[float], start: float) -> list[np.ndarray]:
        """For each timestamp, the keyframe at or before it if that is not before ``start``
        (the frame at it otherwise): one decode each, without the frames a predicted frame
        depends on. For samples that need not be exact (the cleaning rules)."""
        path = Path(path)
        entry = self._get(path)
        out = []
        for t in np.asarray(timestamps, dtype=np.float64):
            try:
                entry.container.seek(
                    max(round(t / entry.stream.time_base), 0), stream=entry.stream, backward=True
                )
                frame = next(entry.container.decode(entry.stream), None)
            except Exception as e:  # av raises its own errors from FFmpeg
                raise VideoError(f"{path}: cannot seek to {t:.4f} s ({e})") from e
            if frame is None or not start - TOLERANCE_S <= frame.time <= t + TOLERANCE_S:
                out.append(self.frames(path, [t])[0])
            else:
                out.append(frame.to_ndarray(format="rgb24"))
        return out

    def frames(self, path: str | Path, timestamps: Sequence[float]) -> list[np.ndarray]:
        """The frames of ``path`` at ``timestamps`` (any order, repeats allowed).

        Raises:
            VideoError: an unreadable file, or no frame within ``TOLERANCE_S`` of a timestamp.
        """
        path = Path(path)
        want = np.asarray(timestamps, dtype=np.float64)
        if self.backend == "torchcodec":
            return self._frames_tc(path, want)
        entry = self._get(path)
        stream = entry.stream
        fps = float(stream.average_rate or stream.base_rate or 1)
        got: dict[float, np.ndarray] = {}
        decoder: Iterator[Any] | None = None
        pos = -np.inf  # time of the last decoded frame
        since_key = 0
        for t in np.unique(want):
            if decoder is None or t < pos - TOLERANCE_S or (t - pos) * fps > entry.keyframe_gap:
                try:
                    entry.container.seek(
                        max(round(t / stream.time_base), 0), stream=stream, backward=True
                    )
                except Exception as e:  # av raises its own errors from FFmpeg
                    raise VideoError(f"{path}: cannot seek to {t:.4f} s ({e})") from e
                decoder, pos = entry.container.decode(stream), -np.inf
            frame = None
            while pos < t - TOLERANCE_S:
                frame = next(decoder, None)
                if frame is None:
                    break
                pos = float(frame.time)
                since_key = 0 if frame.key_frame else since_key + 1
                entry.keyframe_gap = max(entry.keyframe_gap, since_key + 1)
            if frame is None or abs(pos - t) > TOLERANCE_S:
                decoder = None
                raise VideoError(
                    f"{path}: no frame within {TOLERANCE_S} s of {t:.4f} s "
                    f"(nearest decoded: {pos:.4f} s)"
                )
            got[float(t)] = frame.to_ndarray(format="rgb24")
        return [got[float(t)] for t in want]


def stream_info(path: str | Path) -> dict[str, Any]:
    """lerobot's ``info`` entry of a video feature (codec, size, pixel format, fps)."""
    import av

    # Returned after the block: PyAV's stubs type the container's __exit__ as returning bool (it
    # returns None), so to mypy a return inside the block might be skipped.
    with av.open(str(path)) as c:
        s = c.streams.video[0]
        assert s.base_rate is not None  # lerobot's videos have a constant frame rate
        info = {
            "video.height": s.height,
            "video.width": s.width,
            "video.codec": s.codec_context.codec.canonical_name,
            "video.pix_fmt": s.pix_fmt,
            "video.is_depth_map": False,
            "video.fps": int(s.base_rate),
            "video.channels": 3,
            "has_audio": bool(c.streams.audio),
        }
    return info


class VideoWriter:
    """Appends (H, W, 3) uint8 frames to a new mp4 at ``fps``, with lerobot's settings
    (yuv420p, GOP 2, CRF 30; libsvtav1 preset 12). Frame k is at k / fps seconds."""

    def __init__(self, path: str | Path, fps: float, size: int, codec: str = "av1") -> None:
        import av

        if codec not in CODECS:
            raise ValueError(f"codec must be one of {sorted(CODECS)}, got {codec!r}")
        name = CODECS[codec]
        options: dict[str, object] = {"g": str(GOP), "crf": str(CRF)}
        if name == "libsvtav1":
            options["preset"] = "12"
        self.path, self.size, self.frames = Path(path), size, 0
        self._c = av.open(str(path), "w")
        from fractions import Fraction

        stream = self._c.add_stream(name, rate=Fraction(fps).limit_denominator(1001))
        assert isinstance(stream, av.VideoStream)  # every codec in CODECS is a video encoder
        self._s = stream
        self._s.width = self._s.height = size
        self._s.pix_fmt = "yuv420p"
        self._s.options = options

    def add(self, frames: np.ndarray) -> None:
        """Appends frames (N, size, size, 3) uint8."""
        import av

        for f in frames:
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            for packet in self._s.encode(frame):
                self._c.mux(packet)
            self.frames += 1

    def close(self) -> None:
        """Flushes the encoder and closes the file."""
        for packet in self._s.encode():
            self._c.mux(packet)
        self._c.close()
