"""A trained checkpoint as a deployable policy: native observation in, native actions out.

:meth:`TrainedPolicy.predict` builds the unified state exactly as training saw it (end-effector
pose through the source's action spec, the rotation vector continued from the previous
prediction's, as the conversion continues it within an episode), normalises it with the
dataset's statistics, samples a normalised unified chunk, unnormalises it and maps it back with
``from_unified``.

A unified action is a step from the state it is taken in; :meth:`act` (the simulation
harness's interface) therefore converts each row of the chunk with the live state when it is
executed, re-planning every ``execute`` steps. :meth:`predict` converts the whole chunk at the
current state, which is exact for its first row and for delta sources whose orientation does not
change within the chunk.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from abot.data.images import resize
from abot.data.stats import load_stats_file
from abot.keys import ACTION, ACTION_MASK, IMAGE_PREFIX, NATIVE_STATE, STATE
from abot.policy.config import PolicyConfig, from_dict
from abot.policy.model import POLICY_FILE, AMLPolicy, read_policy_file
from abot_core import codec
from abot_core.rotation import rotvec_continuous


class TrainedPolicy:
    """Args:
    checkpoint: a checkpoint folder (or a training ``out`` folder: its newest checkpoint).
    dataset: which of the training mix's datasets the robot is (its name, or its
        embodiment's) — its action spec, statistics and cameras; default the only / first one.
    steps: Euler steps (default: the checkpoint's).
    execute: actions run per chunk by :meth:`act` before re-planning.
    camera_map: dataset camera name → key of ``observation["images"]`` (default: the source
        columns' camera names, e.g. ``corner`` for ``observation.images.corner``).
    seed: seed of the sampling noise (per :meth:`reset` it restarts from here).
    ema: use the EMA weights when the checkpoint has them.
    """

    def __init__(
        self,
        checkpoint: str | Path,
        dataset: str | None = None,
        steps: int | None = None,
        execute: int = 8,
        camera_map: dict[str, str] | None = None,
        seed: int = 0,
        ema: bool = True,
        device: str = "cpu",
    ) -> None:
        from abot.policy.checkpoint import latest_checkpoint

        path = latest_checkpoint(checkpoint)
        if path is None:
            raise FileNotFoundError(f"{checkpoint}: no checkpoint (state.json) there")
        self.path = path
        info = read_policy_file(path)
        self.cfg = from_dict(PolicyConfig, info["policy"], str(path / POLICY_FILE))
        self.mode, self.level = info["mode"], info["level"]
        meta = json.loads((path / "abot_sources.json").read_text())
        names = [d["name"] for d in meta["datasets"]]
        embodiments = [d.get("embodiment", "") for d in meta["datasets"]]
        name = dataset or names[0]
        if name not in names and name in embodiments:
            if embodiments.count(name) > 1:
                same = [n for n, e in zip(names, embodiments, strict=True) if e == name]
                raise ValueError(f"embodiment {name!r} is several datasets {same}: name one")
            name = names[embodiments.index(name)]
        if name not in names:
            raise ValueError(
                f"dataset {name!r} not in the checkpoint's mix: datasets {names}, "
                f"embodiments {embodiments}"
            )
        entry = meta["datasets"][names.index(name)]
        self.dataset, self.embodiment = name, str(entry.get("embodiment", ""))
        self.spec = codec.ActionSpec.from_dict(entry["spec"])
        stats = load_stats_file(path / "abot_stats.json")
        group = {
            "dataset": stats["datasets"][name],
            "embodiment": stats["embodiments"].get(entry.get("embodiment", ""), {}),
            "overall": stats["overall"],
        }[self.level]
        self.action_stats, self.state_stats = group[ACTION], group[STATE]
        self.mask = np.asarray(self.spec.mask, dtype=bool)
        if camera_map is None:
            inverse = {v: k.removeprefix(IMAGE_PREFIX) for k, v in entry["cameras"].items()}
            camera_map = {c: inverse.get(c, c) for c in self.cfg.cameras}
        self.camera_map = camera_map
        self.model = AMLPolicy.from_pretrained(path, ema=ema).to(device)
        self.device = device
        self.steps = steps or self.cfg.steps
        self.execute, self.seed = execute, seed
        self.reset("", "", seed)

    @property
    def sim_cameras(self) -> tuple[str, ...]:
        """The observation image keys the policy reads."""
        return tuple(self.camera_map[c] for c in self.cfg.cameras)

    def reset(self, task: str, instruction: str, seed: int) -> None:
        """Starts an episode: forgets the previous frame and the current chunk."""
        self._prev_rotvec: np.ndarray | None = None
        self._chunk: np.ndarray | None = None
        self._used = 0
        self._gen = torch.Generator().manual_seed(self.seed * 1_000_003 + seed)

    def _unified_state(self, state: np.ndarray) -> np.ndarray:
        u = np.asarray(codec.unified_state(state[None], self.spec), dtype=np.float64)[0]
        rot = u[list(codec.ROT_DIMS)].reshape(2, 3)
        if self._prev_rotvec is not None:
            rot = rotvec_continuous(np.stack([self._prev_rotvec, rot], axis=1))[:, 1]
        self._prev_rotvec = rot
        u[list(codec.ROT_DIMS)] = rot.reshape(-1)
        return u

    def _batch(self, observation: dict[str, Any]) -> dict[str, Any]:
        state = np.asarray(observation["state"], dtype=np.float64)
        if state.shape != (self.spec.state_dim,):
            raise ValueError(
                f"observation['state']: shape {state.shape}, the spec expects "
                f"({self.spec.state_dim},)"
            )
        u = self._unified_state(state)
        s = codec.normalize(u[None], self.state_stats, mode=self.mode, mask=self.mask)
        batch: dict[str, Any] = {
            STATE: torch.from_numpy(np.asarray(s, dtype=np.float32)),
            "instruction": [str(observation.get("instruction", ""))],
            "camera_mask": torch.ones(1, len(self.cfg.cameras), dtype=torch.bool),
            ACTION_MASK: torch.from_numpy(self.mask)[None, None],  # the robot's real dims
        }
        if self.cfg.native_state:
            if len(state) > self.cfg.native_state:
                raise ValueError(
                    f"observation['state']: {len(state)} values, the policy was trained on "
                    f"native states of width {self.cfg.native_state}"
                )
            native = np.zeros((1, self.cfg.native_state), dtype=np.float32)
            native[0, : len(state)] = state
            batch[NATIVE_STATE] = torch.from_numpy(native)
        images = observation.get("images", {})
        for cam in self.cfg.cameras:
            key = self.camera_map[cam]
            if key not in images:
                raise ValueError(f"observation['images'] has no {key!r} (camera {cam!r})")
            img = np.asarray(images[key], dtype=np.uint8)[None]
            if self.cfg.image_size:  # as the loader resizes in training
                img = resize(img, self.cfg.image_size)
            batch[IMAGE_PREFIX + cam] = torch.from_numpy(
                np.ascontiguousarray(img.transpose(0, 3, 1, 2))
            )
        return batch

    def predict_unified(self, observation: dict[str, Any]) -> np.ndarray:
        """The unified chunk (H, 14) in unified units for this observation."""
        batch = self._batch(observation)
        with torch.no_grad():
            pred = self.model.sample(batch, steps=self.steps, generator=self._gen)
        y = pred[0].float().cpu().numpy().astype(np.float64)
        u = np.asarray(
            codec.unnormalize(y, self.action_stats, mode=self.mode, mask=self.mask), np.float64
        )
        return u

    def predict(self, observation: dict[str, Any]) -> np.ndarray:
        """Native actions (H, action_dim) for this observation, converted at its state."""
        u = self.predict_unified(observation)
        states = np.repeat(np.asarray(observation["state"], np.float64)[None], len(u), axis=0)
        return np.asarray(codec.from_unified(u, states, self.spec))

    def act(self, observation: dict[str, Any]) -> np.ndarray:
        """One native action (1, action_dim): the next row of the current chunk converted at
        the live state, re-planning every ``execute`` steps."""
        # The rotation vector's continuity runs from one re-plan to the next (a step of less
        # than pi between them picks the same branch as frame by frame), so a policy served
        # over the network, which sees only the re-planning frames, acts the same.
        if self._chunk is None or self._used >= min(self.execute, len(self._chunk)):
            self._chunk, self._used = self.predict_unified(observation), 0
        row = self._chunk[self._used : self._used + 1]
        self._used += 1
        state = np.asarray(observation["state"], np.float64)[None]
        return np.asarray(codec.from_unified(row, state, self.spec))


def policy_factory(checkpoint: str, **kwargs: Any) -> TrainedPolicy:
    """A picklable factory for the evaluation workers."""
    torch.set_num_threads(1)
    return TrainedPolicy(checkpoint, **kwargs)
