"""Small synthetic LeRobot v3.0 datasets in the presets' schemas, written with lerobot's own
writer: what the tests and benchmarks convert and load (nothing is downloaded).

The numbers are physically consistent: LIBERO-style states follow their OSC commands exactly,
ALOHA-style joint targets are the next joint positions. Images are textured so the image rules
see a sharp, non-blank scene.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

# Hook: (episode, frame, frame dict) -> frame dict, to plant faults in tests.
Edit = Callable[[int, int, dict[str, Any]], dict[str, Any]]


def texture(rng: np.random.Generator, size: int) -> np.ndarray:
    """A sharp random texture (H, W, 3) uint8."""
    base = rng.integers(0, 256, (size // 4, size // 4, 3), dtype=np.uint8)
    return np.kron(base, np.ones((4, 4, 1), dtype=np.uint8))


def _create(
    root: Path,
    fps: int,
    features: dict[str, Any],
    videos: bool,
    file_mb: float | None = None,
    video_mb: float | None = None,
) -> Any:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(
        repo_id=f"fixture/{root.name}", fps=fps, features=features, root=root, use_videos=videos
    )
    # Small files: episodes spread over several, as in real datasets.
    if file_mb is not None:
        ds.meta.info["data_files_size_in_mb"] = file_mb
    if video_mb is not None:
        ds.meta.info["video_files_size_in_mb"] = video_mb
    return ds


def _image_feature(size: int, videos: bool) -> dict[str, Any]:
    return {
        "dtype": "video" if videos else "image",
        "shape": (size, size, 3),
        "names": ["height", "width", "channel"],
    }


def write_libero(
    root: Path,
    episodes: int = 4,
    length: int | Callable[[int], int] = 30,
    size: int = 32,
    seed: int = 0,
    tasks: tuple[str, ...] = ("put the bowl on the plate", "open the top drawer"),
    videos: bool = False,
    edit: Edit | None = None,
    cameras: tuple[str, ...] = ("image", "wrist_image"),
    file_mb: float | None = None,
    video_mb: float | None = None,
    fps: int = 20,
) -> Path:
    """A LIBERO-as-converted dataset (preset ``libero``) at ``root``; returns ``root``.
    ``cameras`` selects which of its two views are written (``()`` for numbers only);
    ``file_mb`` and ``video_mb`` cap lerobot's data and video files so that episodes spread
    over several."""
    rng = np.random.default_rng(seed)
    feats = {
        "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
        **{f"observation.images.{c}": _image_feature(size, videos) for c in cameras},
    }
    ds = _create(root, fps, feats, videos, file_mb, video_mb)
    scene = texture(rng, size)
    for ep in range(episodes):
        n = length(ep) if callable(length) else length
        p = rng.normal([0.0, 0.0, 1.0], 0.05)
        r = Rotation.from_rotvec(rng.normal(size=3) * 0.3) * Rotation.from_euler("x", np.pi)
        fingers = 0.04
        phase = rng.uniform(0, 2 * np.pi, 7)
        for t in range(n):
            a = np.clip(0.6 * np.sin(0.2 * t + phase) + rng.normal(0, 0.05, 7), -1, 1)
            a[6] = 1.0 if (t // 10) % 2 else -1.0
            state = np.concatenate([p, r.as_rotvec(), [fingers, -fingers]])
            frame = {
                "observation.state": state.astype(np.float32),
                "action": a.astype(np.float32),
                "task": tasks[ep % len(tasks)],
            }
            views = {"image": np.roll(scene, t, axis=1), "wrist_image": np.roll(scene, -t, axis=0)}
            frame |= {f"observation.images.{c}": views[c] for c in cameras}
            ds.add_frame(edit(ep, t, frame) if edit else frame)
            p = p + 0.05 * a[:3]
            r = Rotation.from_rotvec(0.5 * a[3:6]) * r
            fingers = float(np.clip(fingers - 0.01 * a[6], 0.0, 0.04))
        ds.save_episode()
    ds.finalize()
    return root


def write_aloha(
    root: Path,
    episodes: int = 3,
    length: int = 40,
    size: int = 32,
    seed: int = 0,
    task: str = "pick up the cube and hand it over",
) -> Path:
    """An ALOHA-style joint-space bimanual dataset (preset ``aloha``) at ``root``."""
    rng = np.random.default_rng(seed)
    feats = {
        "observation.state": {"dtype": "float32", "shape": (14,), "names": None},
        "action": {"dtype": "float32", "shape": (14,), "names": None},
        "observation.images.top": _image_feature(size, False),
    }
    ds = _create(root, 50, feats, False)
    scene = texture(rng, size)
    home = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0])
    for _ in range(episodes):
        phase = rng.uniform(0, 2 * np.pi, 14)
        q = [
            np.concatenate(
                [
                    home + 0.3 * np.sin(0.05 * t + phase[:6]),
                    [0.5 + 0.5 * np.sin(0.1 * t + phase[6])],
                    home + 0.3 * np.sin(0.05 * t + phase[7:13]),
                    [0.5 + 0.5 * np.sin(0.1 * t + phase[13])],
                ]
            )
            for t in range(length + 1)
        ]
        for t in range(length):
            ds.add_frame(
                {
                    "observation.state": q[t].astype(np.float32),
                    "action": q[t + 1].astype(np.float32),
                    "observation.images.top": np.roll(scene, t, axis=1),
                    "task": task,
                }
            )
        ds.save_episode()
    ds.finalize()
    return root


def write_template(
    root: Path, episodes: int = 3, length: int = 25, size: int = 32, seed: int = 0
) -> Path:
    """A dataset in the schema of the documented template (preset ``template``): absolute
    end-effector targets as position + quaternion (x, y, z, w) + gripper opening in metres."""
    rng = np.random.default_rng(seed)
    feats = {
        "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
        "action": {"dtype": "float32", "shape": (8,), "names": None},
        "observation.images.front": _image_feature(size, False),
    }
    ds = _create(root, 15, feats, False)
    scene = texture(rng, size)
    for _ in range(episodes):
        p = rng.normal([0.4, 0.0, 0.3], 0.05)
        r = Rotation.random(random_state=int(rng.integers(1 << 31)))
        g = 0.0
        for t in range(length):
            p_next = p + rng.normal(0, 0.01, 3)
            r_next = Rotation.from_rotvec(rng.normal(0, 0.03, 3)) * r
            g_next = 0.08 if (t // 8) % 2 else 0.0
            q, q_next = r.as_quat(), r_next.as_quat()
            ds.add_frame(
                {
                    "observation.state": np.concatenate([p, q, [g]]).astype(np.float32),
                    "action": np.concatenate([p_next, q_next, [g_next]]).astype(np.float32),
                    "observation.images.front": np.roll(scene, t, axis=0),
                    "task": "wipe the table",
                }
            )
            p, r, g = p_next, r_next, g_next
        ds.save_episode()
    ds.finalize()
    return root
