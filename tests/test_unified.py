"""Action specs and the unified 14-D action space, checked against scipy's Rotation algebra.

Tolerances: unified actions ≤ 1e-12 against an independent scipy computation; native → unified →
native round trips ≤ 1e-9.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import abot_core
from abot.robots import arm_urdf
from abot_core.codec import ActionSpec, from_unified, to_unified, unified_state
from abot_core.kinematics import Chain

rng = np.random.default_rng(5)
T = 200


def random_rotations(n):
    return Rotation.from_rotvec(rng.normal(size=(n, 3)))


LIBERO = """
action_dim = 7
state_dim = 8
[[arms]]
side = "right"
action = { type = "delta", frame = "base", position = [0, 3], rotation = [3, 6], repr = "rotvec" }
state = { type = "pose", position = [0, 3], rotation = [3, 6], repr = "rotvec" }
gripper = { action = 6, state = 6, open = -1.0, closed = 1.0 }
"""


def test_base_frame_deltas_become_ee_deltas_and_back():
    spec = ActionSpec.from_toml(LIBERO)
    r = random_rotations(T)
    states = np.column_stack(
        [rng.normal(size=(T, 3)), r.as_rotvec(), rng.uniform(-1, 1, T), rng.normal(size=T)]
    )
    actions = np.column_stack(
        [
            rng.normal(scale=0.01, size=(T, 3)),
            rng.normal(scale=0.05, size=(T, 3)),
            rng.uniform(-1, 1, T),
        ]
    )
    u, mask = to_unified(actions, states, spec)
    assert u.shape == (T, 14) and mask.tolist() == [False] * 7 + [True] * 7
    assert (u[:, :7] == 0).all()
    assert np.abs(u[:, 7:10] - r.inv().apply(actions[:, :3])).max() <= 1e-12
    assert np.abs(u[:, 10:13] - r.inv().apply(actions[:, 3:6])).max() <= 1e-12
    assert np.abs(u[:, 13] - (actions[:, 6] + 1) / 2).max() <= 1e-15
    assert np.abs(from_unified(u, states, spec) - actions).max() <= 1e-9
    st = unified_state(states, spec)
    assert np.abs(st[:, 7:10] - states[:, :3]).max() == 0
    assert np.abs(st[:, 13] - (states[:, 6] + 1) / 2).max() <= 1e-15


OSC = LIBERO.replace(
    'repr = "rotvec" }', 'repr = "rotvec", position_scale = 0.05, rotation_scale = 0.5 }', 1
).replace(
    "open = -1.0, closed = 1.0 }",
    "open = -1.0, closed = 1.0, state_open = 0.04, state_closed = 0.0 }",
)


def test_scaled_osc_deltas_and_a_state_gripper_in_metres():
    spec = ActionSpec.from_toml(OSC)
    assert spec.to_dict()["arms"][0]["action"]["rotation_scale"] == 0.5
    r = random_rotations(T)
    states = np.column_stack(
        [rng.normal(size=(T, 3)), r.as_rotvec(), rng.uniform(0, 0.04, T), rng.normal(size=T)]
    )
    actions = rng.uniform(-1, 1, size=(T, 7))
    u, _ = to_unified(actions, states, spec)
    # robosuite's OSC: the goal is R_delta @ R with R_delta = exp(0.5 * a[3:6]), p + 0.05 * a[:3].
    goal = Rotation.from_rotvec(0.5 * actions[:, 3:6]) * r
    assert np.abs(u[:, 7:10] - r.inv().apply(0.05 * actions[:, :3])).max() <= 1e-12
    assert np.abs(u[:, 10:13] - (r.inv() * goal).as_rotvec()).max() <= 1e-12
    assert np.abs(from_unified(u, states, spec) - actions).max() <= 1e-9
    st = unified_state(states, spec)
    assert np.abs(st[:, 13] - (0.04 - states[:, 6]) / 0.04).max() <= 1e-15


def test_rotation_scale_needs_rotation_vectors():
    bad = OSC.replace('repr = "rotvec", position', 'repr = "euler_xyz", position')
    with pytest.raises(abot_core.AbotError, match=r"arms\[0\]\.action\.rotation_scale needs"):
        ActionSpec.from_toml(bad)
    msg = r"state_open \(0\) and state_closed \(0\) must be finite and differ"
    with pytest.raises(abot_core.AbotError, match=msg):
        ActionSpec.from_toml(OSC.replace("state_open = 0.04", "state_open = 0.0"))


ALOHA = {
    "action_dim": 16,
    "state_dim": 16,
    "arms": [
        {
            "side": side,
            "action": {
                "type": "absolute",
                "position": [o, o + 3],
                "rotation": [o + 3, o + 7],
                "repr": "quat_wxyz",
            },
            "state": {
                "type": "pose",
                "position": [o, o + 3],
                "rotation": [o + 3, o + 7],
                "repr": "quat_wxyz",
            },
            "gripper": {"action": o + 7, "state": o + 7, "open": 1.0, "closed": 0.0},
        }
        for side, o in [("left", 0), ("right", 8)]
    ],
}


def test_bimanual_absolute_quaternion_poses():
    spec = ActionSpec.from_dict(ALOHA)
    assert spec.mask.all()
    states, actions, rots = np.zeros((T, 16)), np.zeros((T, 16)), []
    for o in (0, 8):
        rs, ra = random_rotations(T), random_rotations(T)
        rots.append((rs, ra))
        states[:, o : o + 3], actions[:, o : o + 3] = (
            rng.normal(size=(T, 3)),
            rng.normal(size=(T, 3)),
        )
        states[:, o + 3 : o + 7] = rs.as_quat(scalar_first=True, canonical=True)
        actions[:, o + 3 : o + 7] = ra.as_quat(scalar_first=True, canonical=True)
        states[:, o + 7], actions[:, o + 7] = rng.uniform(0, 1, T), rng.uniform(0, 1, T)
    u, _ = to_unified(actions, states, spec)
    for o, (rs, ra) in zip((0, 8), rots, strict=True):
        dp = rs.inv().apply(actions[:, o : o + 3] - states[:, o : o + 3])
        half = 0 if o == 0 else 7
        assert np.abs(u[:, half : half + 3] - dp).max() <= 1e-12
        assert np.abs(u[:, half + 3 : half + 6] - (rs.inv() * ra).as_rotvec()).max() <= 1e-12
        assert np.abs(u[:, half + 6] - (1 - actions[:, o + 7])).max() <= 1e-15
    assert np.abs(from_unified(u, states, spec) - actions).max() <= 1e-9


def test_the_first_bad_row_is_reported_over_arms_and_threads():
    """Rows go in blocks, arm by arm, over the pool: the error still names the first bad row."""
    spec = ActionSpec.from_dict(ALOHA)
    n = 5000
    states, actions = np.zeros((n, 16)), np.zeros((n, 16))
    for x in (states, actions):
        x[:, [3, 11]] = 1.0  # identity quaternions (w first)
    actions[4000, 11:15] = 0.0  # right arm, a later block
    actions[1703, 11:15] = 0.0  # right arm
    actions[1710, 3:7] = 0.0  # left arm, same block, later row
    for parallel in (True, False):
        abot_core.set_parallelism(parallel)
        try:
            with pytest.raises(ValueError, match=r"actions\[1703\] \(rotation\)"):
                to_unified(actions, states, spec)
        finally:
            abot_core.set_parallelism(True)
    states[1703, 3:7] = 0.0  # the left arm's state in that row fails first
    with pytest.raises(ValueError, match=r"states\[1703\] \(rotation\)"):
        to_unified(actions, states, spec)


def test_ee_deltas_in_euler_angles():
    spec = ActionSpec.from_dict(
        {
            "action_dim": 6,
            "state_dim": 7,
            "arms": [
                {
                    "side": "right",
                    "action": {
                        "type": "delta",
                        "frame": "ee",
                        "position": [0, 3],
                        "rotation": [3, 6],
                        "repr": "euler_xyz",
                    },
                    "state": {
                        "type": "pose",
                        "position": [0, 3],
                        "rotation": [3, 7],
                        "repr": "quat_xyzw",
                    },
                }
            ],
        }
    )
    assert spec.mask.tolist() == [False] * 7 + [True] * 6 + [False]
    states = np.column_stack([rng.normal(size=(T, 3)), random_rotations(T).as_quat()])
    actions = np.column_stack(
        [rng.normal(scale=0.01, size=(T, 3)), rng.uniform(-0.3, 0.3, size=(T, 3))]
    )
    u, _ = to_unified(actions, states, spec)
    assert (
        np.abs(u[:, 10:13] - Rotation.from_euler("xyz", actions[:, 3:]).as_rotvec()).max() <= 1e-12
    )
    assert (u[:, 13] == 0).all()
    assert np.abs(from_unified(u, states, spec) - actions).max() <= 1e-9


METAWORLD = """
action_dim = 4
state_dim = 39
[[arms]]
side = "right"
action = { type = "delta", frame = "base", position = [0, 3], position_scale = 0.01 }
state = { type = "pose", position = [0, 3], fixed_rotation = [0.0, 0.0, 0.0] }
gripper = { action = 3, state = 3, open = -1.0, closed = 1.0 }
"""


def test_position_only_deltas_with_a_scale_and_fixed_orientation():
    spec = ActionSpec.from_toml(METAWORLD)
    states = rng.normal(size=(T, 39))
    actions = rng.uniform(-1, 1, size=(T, 4))
    u, mask = to_unified(actions, states, spec)
    assert np.abs(u[:, 7:10] - 0.01 * actions[:, :3]).max() <= 1e-15
    assert (u[:, 10:13] == 0).all() and mask[10:13].all()
    assert np.abs(from_unified(u, states, spec) - actions).max() <= 1e-12


def test_joint_space_source_through_forward_kinematics(tmp_path):
    urdf = arm_urdf("panda")
    spec_text = f"""
action_dim = 8
state_dim = 9
[[arms]]
side = "right"
action = {{ type = "joints", indices = [0, 7] }}
gripper = {{ action = 7, state = 7, open = 0.04, closed = 0.0 }}
[arms.state]
type = "joints"
indices = [0, 7]
urdf = "{urdf}"
base_link = "panda_link0"
tip_link = "panda_hand"
"""
    path = tmp_path / "panda.toml"
    path.write_text(spec_text)
    spec = ActionSpec.load(path)
    chain = Chain.from_urdf(urdf, "panda_link0", "panda_hand")
    q = rng.uniform(-1, 1, size=(T, 7))
    target = q + rng.normal(scale=0.02, size=(T, 7))
    states = np.column_stack([q, rng.uniform(0, 0.04, T), np.zeros(T)])
    actions = np.column_stack([target, rng.uniform(0, 0.04, T)])
    u, _ = to_unified(actions, states, spec)
    tq, tt = chain.fk(q), chain.fk(target)
    rel = np.linalg.inv(tq) @ tt
    assert np.abs(u[:, 7:10] - rel[:, :3, 3]).max() <= 1e-12
    assert np.abs(u[:, 10:13] - Rotation.from_matrix(rel[:, :3, :3]).as_rotvec()).max() <= 1e-12
    st = unified_state(states, spec)
    assert np.abs(st[:, 7:10] - tq[:, :3, 3]).max() <= 1e-12
    # Panda has 7 joints: a pose has a family of joint solutions, and inverse kinematics returns
    # one near the state, not necessarily the recorded one. The round trip holds at the pose.
    back = from_unified(u, states, spec)
    assert np.abs(to_unified(back, states, spec)[0] - u).max() <= 1e-9
    assert np.abs(back[:, 7] - actions[:, 7]).max() <= 1e-15
    assert np.abs(back[:, :7] - q).max() < 0.2


def test_six_joint_arm_round_trips_in_joint_space(tmp_path):
    urdf = arm_urdf("ur5")
    path = tmp_path / "ur5.json"
    spec = {
        "action_dim": 6,
        "state_dim": 6,
        "arms": [
            {
                "side": "right",
                "action": {"type": "joints", "indices": [0, 6]},
                "state": {
                    "type": "joints",
                    "indices": [0, 6],
                    "urdf": str(urdf),
                    "base_link": "base_link",
                    "tip_link": "tool0",
                },
            }
        ],
    }
    path.write_text(__import__("json").dumps(spec))
    spec = ActionSpec.load(path)
    # Away from the elbow (q2 = 0) and wrist (q4 = 0) singularities, where a pose has isolated
    # joint solutions and the one by the state is the recorded one.
    q = rng.uniform(-2, 2, size=(T, 6))
    q[:, 2] = rng.uniform(0.5, 2.5, T) * rng.choice([-1, 1], T)
    q[:, 4] = rng.uniform(0.5, 2.5, T) * rng.choice([-1, 1], T)
    target = q + rng.normal(scale=0.02, size=(T, 6))
    u, _ = to_unified(target, q, spec)
    back = from_unified(u, q, spec)
    wrong = np.abs(back - target).max(axis=1) > 1e-9
    assert not wrong.any(), (np.flatnonzero(wrong), np.abs(back - target).max(axis=1)[wrong])


def test_spec_files_round_trip(tmp_path):
    spec = ActionSpec.from_toml(LIBERO)
    for name in ["s.toml", "s.json"]:
        spec.save(tmp_path / name)
        assert ActionSpec.load(tmp_path / name).to_dict() == spec.to_dict()
    assert spec.action_dim == 7 and spec.state_dim == 8


def spec_error(d):
    with pytest.raises(abot_core.AbotError) as e:
        ActionSpec.from_dict(d)
    return str(e.value)


def test_spec_validation_messages():
    import copy

    def aloha(edit):
        d = copy.deepcopy(ALOHA)
        edit(d)
        return spec_error(d)

    assert "action index 2 is already used by arms[0].action.position" in aloha(
        lambda d: d["arms"][0]["action"].update(rotation=[2, 6])
    )
    assert "a rotation slice needs its repr" in aloha(lambda d: d["arms"][0]["action"].pop("repr"))
    assert "open (1) and closed (1) must be finite and differ" in aloha(
        lambda d: d["arms"][1]["gripper"].update(closed=1.0)
    )
    assert "goes beyond the action vector of 16 values" in aloha(
        lambda d: d["arms"][1]["action"].update(position=[14, 17])
    )
    assert "action index 15 is described by no arm" in aloha(lambda d: d["arms"][1].pop("gripper"))
    assert "both arms are on the" in aloha(lambda d: d["arms"][0].update(side="right"))
    assert 'has 3 values but repr "quat_wxyz" needs 4' in aloha(
        lambda d: d["arms"][0]["state"].update(rotation=[3, 6])
    )
    assert "orientation is unknown" in aloha(lambda d: d["arms"][0]["state"].pop("rotation"))
    assert "unknown field" in aloha(lambda d: d["arms"][0].update(elbow=1))
    assert "expected one or two arms, got 0" in aloha(lambda d: d.update(arms=[]))


def test_conversion_errors(tmp_path):
    spec = ActionSpec.from_toml(LIBERO)
    with pytest.raises(ValueError, match=r"actions: expected shape \(T, 7\)"):
        to_unified(np.zeros((5, 6)), np.zeros((5, 8)), spec)
    with pytest.raises(ValueError, match="states: 4 rows but actions has 5"):
        to_unified(np.zeros((5, 7)), np.zeros((4, 8)), spec)
    bad = np.zeros((5, 7))
    bad[3, 4] = np.nan
    with pytest.raises(ValueError, match=r"actions\[3, 4\] is NaN"):
        to_unified(bad, np.zeros((5, 8)), spec)
    broken = tmp_path / "broken.toml"
    broken.write_text("action_dim = [")
    with pytest.raises(ValueError, match=r"broken\.toml: invalid spec"):
        ActionSpec.load(broken)
    (tmp_path / "spec.yaml").write_text("action_dim: 7")
    with pytest.raises(ValueError, match=r"expected a \.toml or \.json file"):
        ActionSpec.load(tmp_path / "spec.yaml")


def test_spec_pickles():
    import pickle

    spec = ActionSpec.from_toml(LIBERO)
    assert pickle.loads(pickle.dumps(spec)).to_dict() == spec.to_dict()
