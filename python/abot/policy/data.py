"""The data of one training rank: the UniACT dataset, its train/validation split and the
training sampler."""

from __future__ import annotations

from typing import Any

import numpy as np

from abot.keys import IMAGE_PREFIX
from abot.policy.config import TrainConfig
from abot.policy.features import vocabulary


def _split_rule(text: str) -> Any:
    from abot.data.split import SplitRule

    kind, _, n = text.partition(":")
    try:
        return SplitRule(kind, int(n or 1))
    except ValueError as e:
        raise ValueError(f"val_split {text!r}: expected KIND:N ({e})") from None


class Data:
    """The dataset, its train/validation split and the training sampler of one rank."""

    def __init__(self, cfg: TrainConfig, rank: int, world: int) -> None:
        from abot.data.loader import UniActDataset
        from abot.data.sampling import FrameIndex, FrameSampler, frame_probabilities
        from abot.data.split import validation_episodes

        if not cfg.data:
            raise ValueError("TrainConfig.data: give the UniACT dataset folder (--data)")
        self.ds = UniActDataset(
            cfg.data,
            horizon=cfg.horizon,
            mode=cfg.norm,  # type: ignore[arg-type]
            cameras=None if cfg.cameras is None else list(cfg.cameras),
            native_state=cfg.native_state,
            image_size=cfg.image_size or None,
        )
        index = FrameIndex.from_dataset(self.ds)
        rule = _split_rule(cfg.val_split)
        self.val_episodes = validation_episodes(
            index, {n: rule for n in index.dataset_names}, seed=cfg.seed
        )
        val = index.restrict(self.val_episodes)
        self.train_frames = ~val
        p = frame_probabilities(index, cfg.sampling, keep=~val, inner=cfg.inner)
        self.sampler = FrameSampler(p, seed=cfg.seed, rank=rank, world_size=world)
        frames = np.flatnonzero(val)
        take = np.linspace(0, len(frames) - 1, min(cfg.val_frames, len(frames))).astype(int)
        self.val_frames = frames[take] if len(frames) else frames
        self.cameras = tuple(self.ds.cameras)
        first = self.ds.get_batch([0])
        shapes = {first[IMAGE_PREFIX + c].shape[-2:] for c in self.cameras}
        if any(h != w for h, w in shapes):
            raise ValueError(
                f"cameras {list(self.cameras)} are stored at {sorted(shapes)}; the policy takes "
                "square images: set image_size"
            )
        self.image_size = max((w for _, w in shapes), default=0)
        self.vocabulary = tuple(vocabulary(list(self.ds.tasks.values())))
