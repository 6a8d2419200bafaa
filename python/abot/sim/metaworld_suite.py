"""MetaWorld 3.1.1 (Sawyer, 50 tasks with scripted experts) as a recording and evaluation suite.

Native interface, as the env applies it:
    observation.state (39): [0:3] hand position (m, base frame), [3] gripper opening (1 open,
        0 closed), [4:18] objects, [18:36] the previous step's 18 values, [36:39] goal.
    action (4) in [-1, 1]: a[:3] * 0.01 m moves the hand's mocap target in the base frame
        (``action_scale = 1/100``; the target is clipped to the workspace), a[3] gripper
        effort (+1 closes). The hand orientation is held fixed by the mocap weld at the quaternion
        (w, x, y, z) = (1, 0, 1, 0) / sqrt 2, i.e. the rotation vector (0, pi/2, 0).
80 Hz control (frame_skip 5 x 2.5 ms), 500 steps at most, success from ``info["success"]``.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from metaworld.policies.policy import Policy

FPS = 80
MAX_STEPS = 500
# MetaWorld's MT10 training set, and held-out tasks from ML10's test set not in it.
TRAIN_TASKS = (
    "reach-v3",
    "push-v3",
    "pick-place-v3",
    "door-open-v3",
    "drawer-open-v3",
    "drawer-close-v3",
    "button-press-topdown-v3",
    "peg-insert-side-v3",
    "window-open-v3",
    "window-close-v3",
)
HELDOUT_TASKS = (
    "door-close-v3",
    "shelf-place-v3",
    "sweep-into-v3",
    "lever-pull-v3",
    "button-press-v3",
)

INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "pick up the nut and place it over the peg",
    "basketball-v3": "pick up the ball and dunk it into the basket",
    "bin-picking-v3": "pick up the cube and move it into the other bin",
    "box-close-v3": "pick up the lid and put it on the box",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button from the top behind the wall",
    "button-press-v3": "push the button forward",
    "button-press-wall-v3": "push the button behind the wall",
    "coffee-button-v3": "press the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "turn the dial",
    "disassemble-v3": "pick the nut off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "turn the door lock down",
    "door-open-v3": "open the door",
    "door-unlock-v3": "turn the door lock up to unlock it",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "pull the drawer open",
    "faucet-close-v3": "turn the faucet handle to close it",
    "faucet-open-v3": "turn the faucet handle to open it",
    "hammer-v3": "pick up the hammer and hit the nail",
    "hand-insert-v3": "put the gripper into the hole",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-v3": "pull the handle up",
    "handle-pull-side-v3": "pull the handle up from the side",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "lever-pull-v3": "pull the lever up",
    "peg-unplug-side-v3": "pull the peg out of the hole",
    "pick-out-of-hole-v3": "pick the peg up out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
    "plate-slide-back-side-v3": "slide the plate back into the cabinet from the side",
    "plate-slide-back-v3": "slide the plate back into the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the goal",
    "plate-slide-v3": "slide the plate into the goal",
    "reach-v3": "move the gripper to the goal",
    "reach-wall-v3": "reach over the wall to the goal",
    "push-back-v3": "push the puck back to the goal",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "shelf-place-v3": "pick up the puck and put it on the shelf",
    "soccer-v3": "kick the ball into the goal",
    "stick-pull-v3": "grab the stick and pull the box with it",
    "stick-push-v3": "grab the stick and push the box with it",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-close-v3": "slide the window closed",
    "window-open-v3": "slide the window open",
}

# The corner views render upside down; abot.sim.render flips them.
CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview", "behindGripper", "gripperPOV")
# MetaWorld draws the goal as a 2 cm sphere, one or two pixels in a 64×64 image, so a camera
# policy could not see where reach, push or pick-place must go. It is drawn twice as large.
# Sites have no physics and success is computed from positions: only the images change.
GOAL_MARKER_RADIUS = 0.04
# MetaWorld scores reach at the tool centre point (between the finger pads, 4.5 cm below the
# hand), but its reach experts drive the hand (observation 0:3) to the goal: they settle 4.5 cm
# from it against a 5 cm threshold, so a policy a few millimetres off their path never
# succeeds. Recording aims the tool centre point at the goal instead (the success test is
# unchanged).
AIM_TCP = frozenset({"reach-v3", "reach-wall-v3"})


def check_tasks(tasks: list[str]) -> list[str]:
    """The task names, checked against MetaWorld's 50."""
    bad = [t for t in tasks if t not in INSTRUCTIONS]
    if bad:
        raise ValueError(f"unknown MetaWorld tasks {bad}; e.g. {', '.join(TRAIN_TASKS[:4])}")
    return tasks


@dataclass
class MetaWorldEnv:
    """One MetaWorld task whose object and goal positions are drawn from a seed."""

    task: str
    seed: int

    def __post_init__(self) -> None:
        import metaworld

        check_tasks([self.task])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            bench = metaworld.MT1(self.task, seed=self.seed)
        self.env = bench.train_classes[self.task]()
        self.env.set_task(bench.train_tasks[0])
        # Fresh random object/goal configurations per seed instead of the 50 pre-sampled ones.
        self.env._freeze_rand_vec = False
        self.env.seeded_rand_vec = True
        self.env.seed(self.seed)
        model = self.env.model
        for i in range(model.nsite):
            if model.site(i).name == "goal":
                model.site_size[i, 0] = max(model.site_size[i, 0], GOAL_MARKER_RADIUS)
        self.instruction = INSTRUCTIONS[self.task]
        self.max_steps = MAX_STEPS

    def reset(self) -> np.ndarray:
        import mujoco

        obs, _ = self.env.reset()
        # reset moves the goal site in the model only; without this the first rendered frame
        # shows the previous episode's goal.
        mujoco.mj_kinematics(self.env.model, self.env.data)
        return np.asarray(obs, dtype=np.float64)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """One control step; returns the observation and whether the task is solved."""
        obs, _, _, _, info = self.env.step(np.clip(action, -1.0, 1.0))
        return np.asarray(obs, dtype=np.float64), bool(info["success"])

    def expert(self) -> Any:
        from metaworld.policies import ENV_POLICY_MAP

        # Each entry is a concrete subclass, but mypy joins the map's values into the abstract
        # base's constructor, which it refuses to call.
        make_policy: Callable[[], Policy] = ENV_POLICY_MAP[self.task]
        policy = make_policy()
        aim_tcp = self.task in AIM_TCP

        def act(obs: np.ndarray) -> np.ndarray:
            # Some experts edit their argument in place (door-open and door-close shift the
            # door's position), which would corrupt the observation the caller records.
            obs = obs.copy()
            if aim_tcp:  # the goal as seen from the hand, so the tcp lands on it
                obs[-3:] += obs[:3] - self.env.tcp_center
            with warnings.catch_warnings():
                # Its gains are known to exceed the action range; the env clips, and so do we.
                warnings.filterwarnings("ignore", "Constant\\(s\\) may be too high", UserWarning)
                return np.clip(policy.get_action(obs), -1.0, 1.0)

        return act

    @property
    def physics(self) -> tuple[Any, Any]:
        return self.env.model, self.env.data
