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

        d = cfg.data
        if not d.path:
            raise ValueError("data.path: give the UniACT dataset folder (--data)")
        self.ds = UniActDataset(
            d.path,
            horizon=cfg.policy.horizon,
            mode=d.norm,  # type: ignore[arg-type]
            cameras=None if d.cameras is None else list(d.cameras),
            native_state=d.native_state,
            image_size=d.image_size or None,
        )
        index = FrameIndex.from_dataset(self.ds)
        rule = _split_rule(d.val_split)
        self.val_episodes = validation_episodes(
            index, {n: rule for n in index.dataset_names}, seed=cfg.seed
        )
        val = index.restrict(self.val_episodes)
        self.train_frames = ~val
        p = frame_probabilities(index, d.sampling, keep=~val, inner=d.inner)
        self.sampler = FrameSampler(p, seed=cfg.seed, rank=rank, world_size=world)
        frames = np.flatnonzero(val)
        take = np.linspace(0, len(frames) - 1, min(cfg.log.val_frames, len(frames))).astype(int)
        self.val_frames = frames[take] if len(frames) else frames
        self.cameras = tuple(self.ds.cameras)
        first = self.ds.get_batch([0])
        shapes = {first[IMAGE_PREFIX + c].shape[-2:] for c in self.cameras}
        if any(h != w for h, w in shapes):
            raise ValueError(
                f"cameras {list(self.cameras)} are stored at {sorted(shapes)}; the policy takes "
                "square images: set data.image_size"
            )
        self.image_size = max((w for _, w in shapes), default=0)
        self.vocabulary = tuple(vocabulary(list(self.ds.tasks.values())))
