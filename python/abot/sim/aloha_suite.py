"""The ALOHA bimanual ViperX scenes of gym-aloha 0.1.5 in their end-effector (mocap) variant, with
scripted experts of our own and success judged from the physics state.

Native interface:
    action (16): per arm (left first) the gripper link's target position (m, world frame),
        orientation quaternion (w, x, y, z) of the mocap body, and gripper 0 closed ... 1 open.
    observation.state (16): the same layout for the current gripper-link pose, expressed as the
        mocap pose that would hold it there, and the normalised gripper opening.
50 Hz, episodes of ``MAX_STEPS`` steps.

gym-aloha leaves these task classes unregistered, and under MuJoCo 3.x their mocap weld carries a
0.135 m offset; the offset is zeroed here so a target is the gripper link's own position.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

FPS = 50
MAX_STEPS = 400
TASKS = ("transfer-cube", "insertion")
INSTRUCTIONS = {
    "transfer-cube": "pick up the red cube with the right arm and hand it over to the left arm",
    "insertion": "pick up the peg and the socket and insert the peg into the socket",
}
CAMERAS = ("top", "angle", "front_close", "left_wrist", "right_wrist")
_XML = {
    "transfer-cube": "bimanual_viperx_end_effector_transfer_cube.xml",
    "insertion": "bimanual_viperx_end_effector_insertion.xml",
}
_SIDES = ("left", "right")
# Where the left pinch point takes the cube, relative to the right one's.
TAKE = np.array([0.01, 0.0, -0.025])
# Pitch of the right gripper onto the cube (degrees) and the depth of its pinch point below the
# cube's centre (m).
PITCH, DEPTH = 70.0, 0.002
# Where the left pinch point grasps the socket, relative to its centre.
SOCKET_GRIP = (0.02, 0.0, 0.0)
PEG_GRIP = (0.0, 0.0, 0.004)


def check_tasks(tasks: list[str]) -> list[str]:
    bad = [t for t in tasks if t not in TASKS]
    if bad:
        raise ValueError(f"unknown ALOHA tasks {bad}; tasks: {', '.join(TASKS)}")
    return tasks


def _wxyz(r: Rotation) -> np.ndarray:
    return np.roll(r.as_quat(), 1)


def _rot(q_wxyz: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.roll(np.asarray(q_wxyz, dtype=np.float64), -1))


def _contacts(physics: Any) -> set[tuple[str, str]]:
    names = set()
    for c in physics.data.contact[: physics.data.ncon]:
        a = physics.model.id2name(c.geom1, "geom")
        b = physics.model.id2name(c.geom2, "geom")
        names |= {(a, b), (b, a)}
    return names


@dataclass
class AlohaEnv:
    """One ALOHA end-effector task with object poses drawn from ``seed``."""

    task: str
    seed: int
    rng: np.random.Generator = field(init=False)

    def __post_init__(self) -> None:
        import gym_aloha
        from dm_control import mujoco as dm_mujoco
        from gym_aloha.constants import START_ARM_POSE
        from gym_aloha.tasks.sim_end_effector import BimanualViperXEndEffectorTask

        check_tasks([self.task])
        os.environ.setdefault("MUJOCO_GL", "egl")
        xml = os.path.join(os.path.dirname(gym_aloha.__file__), "assets", _XML[self.task])
        self.physics = dm_mujoco.Physics.from_xml_path(xml)
        self.physics.model.eq_data[:, 3:6] = 0  # the weld offset (see the module docstring)
        self._task = BimanualViperXEndEffectorTask()
        self._start = np.asarray(START_ARM_POSE, dtype=np.float64)
        # Orientation of each gripper link relative to its mocap body (the weld's relquat).
        self._rel = [_rot(self.physics.model.eq_data[k, 6:10]) for k in range(2)]
        self.rng = np.random.default_rng([self.seed, 7])
        self.instruction = INSTRUCTIONS[self.task]
        self.max_steps = MAX_STEPS
        self._substeps = int(round(1 / FPS / self.physics.model.opt.timestep))

    def _place(self, joint: str, xyz: np.ndarray) -> None:
        adr = self.physics.model.jnt_qposadr[self.physics.model.name2id(joint, "joint")]
        self.physics.data.qpos[adr : adr + 7] = np.concatenate([xyz, [1.0, 0, 0, 0]])

    def reset(self) -> np.ndarray:
        p = self.physics
        with p.reset_context():
            self._task.initialize_robots(p)
            p.named.data.qpos[:16] = self._start
            if self.task == "transfer-cube":
                self._place("red_box_joint", self.rng.uniform([0.0, 0.4, 0.05], [0.2, 0.6, 0.05]))
            else:
                self._place("red_peg_joint", self.rng.uniform([0.1, 0.4, 0.05], [0.2, 0.6, 0.05]))
                self._place(
                    "blue_socket_joint", self.rng.uniform([-0.2, 0.4, 0.05], [-0.1, 0.6, 0.05])
                )
        self.t = 0
        self.physics.step(self._substeps * 10)  # let the objects settle on the table
        return self.state()

    def state(self) -> np.ndarray:
        """(16,) per arm the mocap-equivalent pose of the gripper link and the gripper opening."""
        from gym_aloha.constants import normalize_puppet_gripper_position

        p = self.physics
        out = []
        for k, side in enumerate(_SIDES):
            link = f"vx300s_{side}/gripper_link"
            q = _rot(p.named.data.xquat[link]) * self._rel[k].inv()
            g = normalize_puppet_gripper_position(p.data.qpos[8 * k + 6])
            out += [p.named.data.xpos[link], _wxyz(q), [g]]
        return np.concatenate(out)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (16,) or not np.isfinite(a).all():
            raise ValueError(f"action must be 16 finite values, got shape {a.shape}")
        a = a.copy()
        for o in (3, 11):  # the mocap wants unit quaternions
            a[o : o + 4] /= np.linalg.norm(a[o : o + 4]) or 1.0
        self._task.before_step(a, self.physics)
        self.physics.step(self._substeps)
        self.t += 1
        return self.state(), self.success()

    def success(self) -> bool:
        """Judged from contacts and poses, not from gym-aloha's lenient reward."""
        c = _contacts(self.physics)
        if self.task == "transfer-cube":
            left = any(
                ("red_box", f"vx300s_left/{g}") in c
                for g in ("10_left_gripper_finger", "10_right_gripper_finger")
            )
            right = any(
                ("red_box", f"vx300s_right/{g}") in c
                for g in ("10_left_gripper_finger", "10_right_gripper_finger")
            )
            lifted = ("red_box", "table") not in c and self.physics.named.data.xpos["box"][2] > 0.1
            return left and not right and lifted
        sockets = [f"socket-{i}" for i in range(1, 5)]
        off_table = ("red_peg", "table") not in c and not any((s, "table") in c for s in sockets)
        # The peg's leading tip lies inside the socket's tube (in the socket's frame), and the
        # peg touches the pin that fills the tube's middle.
        d = self.physics.named.data
        rs = d.xmat["socket"].reshape(3, 3)
        px = d.xmat["peg"].reshape(3, 3)[:, 0]
        tips = [rs.T @ (d.xpos["peg"] + k * 0.06 * px - d.xpos["socket"]) for k in (-1, 1)]
        tip = min(tips, key=lambda v: float(np.linalg.norm(v)))
        inside = abs(tip[0]) <= 0.06 and abs(tip[1]) <= 0.018 and abs(tip[2]) <= 0.018
        return ("red_peg", "pin") in c and off_table and inside

    def pinch_offset(self, k: int) -> np.ndarray:
        """The point between arm k's finger pads, in its gripper-link frame."""
        p, side = self.physics, _SIDES[k]
        link = f"vx300s_{side}/gripper_link"
        pads = [
            p.named.data.geom_xpos[f"vx300s_{side}/10_{f}_gripper_finger"]
            for f in ("left", "right")
        ]
        r = _rot(p.named.data.xquat[link])
        return r.inv().apply(np.mean(pads, axis=0) - p.named.data.xpos[link])

    def mocap_for_pinch(self, k: int, point: np.ndarray, rot: Rotation) -> np.ndarray:
        """The mocap position that puts arm k's pinch point at ``point`` with mocap orientation
        ``rot``."""
        return point - (rot * self._rel[k]).apply(self._offsets[k])

    def expert(self) -> Any:
        """A waypoint expert for this episode's object poses (call after reset)."""
        self._offsets = [self.pinch_offset(k) for k in range(2)]
        if self.task == "transfer-cube":
            return _TransferExpert(self)
        return _InsertionExpert(self)


class _WaypointPolicy:
    """Per arm, waypoints (step, xyz, rotation, gripper) followed by linear interpolation of
    position and gripper and slerp of orientation; called once per step."""

    def __init__(self, plan: list[list[tuple[int, np.ndarray, Rotation, float]]]) -> None:
        self.plan = plan
        self.t = 0

    def __call__(self, _obs: np.ndarray) -> np.ndarray:
        out = []
        for way in self.plan:
            steps = [w[0] for w in way]
            t = min(self.t, steps[-1])
            j = max(0, int(np.searchsorted(steps, t, side="right")) - 1)
            k = min(j + 1, len(way) - 1)
            (t0, p0, r0, g0), (t1, p1, r1, g1) = way[j], way[k]
            f = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
            rot = Slerp([0, 1], Rotation.concatenate([r0, r1]))(f)
            out += [p0 + f * (p1 - p0), _wxyz(rot), [g0 + f * (g1 - g0)]]
        self.t += 1
        return np.concatenate(out)


def _home(env: AlohaEnv) -> list[tuple[np.ndarray, Rotation]]:
    s = env.state()
    return [(s[o : o + 3].copy(), _rot(s[o + 3 : o + 7])) for o in (0, 8)]


class _TransferExpert(_WaypointPolicy):
    """Right arm (waypoints): grasp the cube from above and carry it to the meeting point, open
    at ``RELEASE``. Left arm: wait beside the meeting point; from ``LOOK`` on, servo its pinch
    point onto the free lower half of the cube where it actually hangs, close, pull away."""

    LOOK, REACH, CLOSE, RELEASE = 260, 300, 320, 340

    def __init__(self, env: AlohaEnv) -> None:
        self.env = env
        box = env.physics.named.data.xpos["box"].copy()
        (lp, lr), (rp, rr) = _home(env)
        m = np.array([0.0, 0.5, 0.25])
        down = Rotation.from_euler("y", -PITCH, degrees=True) * rr
        self.side = lr

        # Turn the wrist towards the cube as seen from the right arm's base.
        v = box - env.physics.named.data.xpos["vx300s_right"]
        grasp = Rotation.from_euler("z", np.arctan2(-v[1], -v[0])) * down

        def r(point: np.ndarray, rot: Rotation = down) -> np.ndarray:
            return env.mocap_for_pinch(1, point, rot)

        right = [
            (0, rp, rr, 1.0),
            (80, r(box + [0, 0, 0.08], grasp), grasp, 1.0),
            (120, r(box + [0, 0, -DEPTH], grasp), grasp, 1.0),
            (150, r(box + [0, 0, -DEPTH], grasp), grasp, 0.0),
            (170, r(box + [0, 0, 0.06], grasp), grasp, 0.0),
            (220, r(m), down, 0.0),
            (self.RELEASE, r(m), down, 0.0),
            (self.RELEASE + 10, r(m), down, 1.0),
            (self.RELEASE + 40, r(m + [0.1, 0, 0.05]), down, 1.0),
            (MAX_STEPS, r(m + [0.1, 0, 0.05]), down, 1.0),
        ]
        self.standoff = env.mocap_for_pinch(0, m + [-0.1, 0, -0.03], self.side)
        left = [
            (0, lp, lr, 1.0),
            (180, self.standoff, self.side, 1.0),
            (MAX_STEPS, self.standoff, self.side, 1.0),
        ]
        self.hold: np.ndarray | None = None
        super().__init__([left, right])

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        t = self.t
        a = super().__call__(obs)
        if t < self.LOOK:
            return a
        cube = self.env.physics.named.data.xpos["box"].copy()
        goal = self.env.mocap_for_pinch(0, cube + TAKE, self.side)
        if t < self.REACH:
            f = (t - self.LOOK) / (self.REACH - self.LOOK)
            pos, g = self.standoff + f * (goal - self.standoff), 1.0
        elif t < self.RELEASE + 10:
            pos, g = goal, max(0.0, 1.0 - (t - self.REACH) / (self.CLOSE - self.REACH))
            self.hold = goal
        else:
            assert self.hold is not None  # set at every step of the grasp, which comes first
            f = min(1.0, (t - self.RELEASE - 10) / 40)
            pos, g = self.hold + f * np.array([-0.1, 0, 0.02]), 0.0
        a[:3], a[3:7], a[7] = pos, _wxyz(self.side), g
        return a


class _InsertionExpert(_WaypointPolicy):
    """Both arms turn their wrists towards their object and grasp it from above (right: the
    peg; left: the socket), then lift to face each other at the meeting point. From ``ALIGN``
    on, the right arm's target is servoed from the measured poses (rate-limited, with an
    integral term for the weld's lag) so the peg's leading tip sits on the socket's axis 8 cm
    outside its mouth; from ``INSERT`` on, once the tip is within 4 mm of the axis, it is pushed
    4 cm into the tube, where it meets the pin."""

    ALIGN, INSERT = 230, 270

    def __init__(self, env: AlohaEnv) -> None:
        self.env = env
        phys = env.physics.named.data
        peg, socket = phys.xpos["peg"].copy(), phys.xpos["socket"].copy()
        (lp, lr), (rp, rr) = _home(env)
        self.meet = np.array([0.0, 0.5, 0.15])
        self.down_r = Rotation.from_euler("y", -PITCH, degrees=True) * rr
        down_l = Rotation.from_euler("y", PITCH, degrees=True) * lr
        self.grip_r, grip_l = np.array(PEG_GRIP), np.array(SOCKET_GRIP)

        # Each wrist turns towards its object as seen from its arm's base before grasping.
        vr = peg - phys.xpos["vx300s_right"]
        vl = socket - phys.xpos["vx300s_left"]
        grasp_r = Rotation.from_euler("z", np.arctan2(-vr[1], -vr[0])) * self.down_r
        grasp_l = Rotation.from_euler("z", np.arctan2(vl[1], vl[0])) * down_l

        def r(point: np.ndarray, rot: Rotation | None = None) -> np.ndarray:
            return env.mocap_for_pinch(1, point, rot or self.down_r)

        def left(point: np.ndarray, rot: Rotation = down_l) -> np.ndarray:
            return env.mocap_for_pinch(0, point, rot)

        m = self.meet
        lift_r = m + [0.20, 0, 0] + self.grip_r
        lift_l = m + [-0.06, 0, 0] + grip_l
        right = [
            (0, rp, rr, 1.0),
            (90, r(peg + self.grip_r + [0, 0, 0.08], grasp_r), grasp_r, 1.0),
            (130, r(peg + self.grip_r, grasp_r), grasp_r, 1.0),
            (160, r(peg + self.grip_r, grasp_r), grasp_r, 0.0),
            (self.ALIGN, r(lift_r), self.down_r, 0.0),
            (MAX_STEPS, r(lift_r), self.down_r, 0.0),
        ]
        left_plan = [
            (0, lp, lr, 1.0),
            (90, left(socket + grip_l + [0, 0, 0.08], grasp_l), grasp_l, 1.0),
            (130, left(socket + grip_l, grasp_l), grasp_l, 1.0),
            (160, left(socket + grip_l, grasp_l), grasp_l, 0.0),
            (self.ALIGN, left(lift_l), down_l, 0.0),
            (MAX_STEPS, left(lift_l), down_l, 0.0),
        ]
        self.last: np.ndarray | None = None
        self.bias = np.zeros(3)
        self.start: int | None = None
        super().__init__([left_plan, right])

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        t = self.t
        a = super().__call__(obs)
        if t < self.ALIGN:
            return a
        phys = self.env.physics.named.data
        peg, socket = phys.xpos["peg"].copy(), phys.xpos["socket"].copy()
        pads = np.mean(
            [phys.geom_xpos[f"vx300s_right/10_{f}_gripper_finger"] for f in ("left", "right")],
            axis=0,
        )
        # Where the peg's centre should be: on the socket's axis, 14 cm out, then pushed in
        # until its tip is 4 cm inside (the pin starts 2 cm in).
        # Servo the peg's tip, not its centre (the peg tilts in the grasp): first onto the
        # socket's axis 8 cm outside its mouth, then, once there, 4 cm in (the pin starts 2 cm in).
        px = phys.xmat["peg"].reshape(3, 3)[:, 0]
        sx = phys.xmat["socket"].reshape(3, 3)[:, 0]
        tip = peg - 0.06 * px * np.sign(px[0])
        mouth = socket + 0.06 * sx * np.sign(sx[0])
        err = np.abs((tip - mouth)[1:]).max()
        if self.start is None and err < 0.004 and t >= self.INSERT:
            self.start = t
        f = 0.0 if self.start is None else min(1.0, (t - self.start) / 80)
        want = mouth + [0.08 - f * 0.12, 0, 0]
        self.bias = np.clip(self.bias + 0.05 * (want - tip), -0.05, 0.05)
        pinch = pads + (want - tip) + self.bias
        target = self.env.mocap_for_pinch(1, pinch, self.down_r)
        # Move the target at most 4 mm per step: jumps throw the peg out of the grasp.
        last = self.last if self.last is not None else a[8:11]
        self.last = last + np.clip(target - last, -0.004, 0.004)
        a[8:11] = self.last
        return a
