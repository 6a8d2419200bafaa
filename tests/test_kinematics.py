"""abot_core.kinematics pose deltas, cross-checked against scipy's Rotation algebra.

Tolerance: 1e-12 absolute for deltas; 1e-9 for re-integrating 1,000 steps.
"""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from abot_core import rotation as R
from abot_core.kinematics import delta_eef, integrate_deltas, rebase_deltas

TOL = 1e-12
rng = np.random.default_rng(7)


def random_walk(batch: int, t: int) -> tuple[np.ndarray, np.ndarray]:
    """Smooth-ish end-effector trajectories: positions (B, T, 3), quaternions (B, T, 4)."""
    pos = np.cumsum(rng.normal(scale=0.01, size=(batch, t, 3)), axis=1)
    step = Rotation.from_rotvec(rng.normal(scale=0.05, size=(batch * t, 3)))
    quats = np.empty((batch, t, 4))
    for b in range(batch):
        cur = Rotation.from_rotvec(rng.normal(size=3))
        for i in range(t):
            cur = cur * step[b * t + i]
            quats[b, i] = cur.as_quat()
    return pos, quats


def scipy_deltas(pos, quat, frame, mode):
    out = np.empty(pos.shape[:-2] + (pos.shape[-2] - 1, 6))
    for b in np.ndindex(pos.shape[:-2]):
        rots = Rotation.from_quat(quat[b])
        a = np.zeros(len(rots) - 1, dtype=int) if mode == "chunk" else np.arange(len(rots) - 1)
        c = np.arange(1, len(rots))
        dp = pos[b][c] - pos[b][a]
        if frame == "ee":
            out[b][..., :3] = rots[a].inv().apply(dp)
            out[b][..., 3:] = (rots[a].inv() * rots[c]).as_rotvec()
        else:
            out[b][..., :3] = dp
            out[b][..., 3:] = (rots[c] * rots[a].inv()).as_rotvec()
    return out


@pytest.mark.parametrize("frame", ["ee", "base"])
@pytest.mark.parametrize("mode", ["step", "chunk"])
@pytest.mark.parametrize(
    "repr_", ["quat_xyzw", "quat_wxyz", "rotvec", "matrix", "rot6d", "euler_xyz", "euler_ZYX"]
)
def test_delta_eef_matches_scipy(frame, mode, repr_):
    pos, quat = random_walk(3, 40)
    rot = R.from_rotvec(Rotation.from_quat(quat.reshape(-1, 4)).as_rotvec(), repr_)
    rot = rot.reshape((3, 40) + rot.shape[1:])
    ours = delta_eef(pos, rot, repr=repr_, frame=frame, mode=mode)
    assert ours.shape == (3, 39, 6)
    assert np.abs(ours - scipy_deltas(pos, quat, frame, mode)).max() <= TOL


@pytest.mark.parametrize("frame", ["ee", "base"])
@pytest.mark.parametrize("mode", ["step", "chunk"])
def test_integrate_inverts_delta_eef_over_1000_steps(frame, mode):
    pos, quat = random_walk(4, 1000)
    deltas = delta_eef(pos, quat, repr="quat_xyzw", frame=frame, mode=mode)
    back_pos, back_rv = integrate_deltas(
        pos[:, 0], quat[:, 0], deltas, repr="quat_xyzw", frame=frame, mode=mode
    )
    assert back_pos.shape == (4, 1000, 3) and back_rv.shape == (4, 1000, 3)
    assert np.abs(back_pos - pos).max() <= 1e-9
    truth = Rotation.from_quat(quat.reshape(-1, 4)).as_matrix()
    assert np.abs(R.rotvec_to_matrix(back_rv).reshape(-1, 3, 3) - truth).max() <= 1e-9


def test_rebase_deltas_between_frames():
    pos, quat = random_walk(2, 100)
    base = delta_eef(pos, quat, repr="quat_xyzw", frame="base")
    ee = delta_eef(pos, quat, repr="quat_xyzw", frame="ee")
    start = quat[:, :-1]
    assert np.abs(rebase_deltas(base, start, repr="quat_xyzw") - ee).max() <= TOL
    back = rebase_deltas(ee, start, repr="quat_xyzw", src="ee", dst="base")
    assert np.abs(back - base).max() <= TOL
    assert np.array_equal(rebase_deltas(ee, start, repr="quat_xyzw", src="ee", dst="ee"), ee)


def test_osc_style_base_deltas_become_ee_deltas():
    """An OSC arm commands base-frame deltas; the unified space wants them in the ee frame."""
    r0 = Rotation.from_rotvec(rng.normal(size=(500, 3)))
    cmd = np.concatenate(
        [rng.normal(scale=0.01, size=(500, 3)), rng.normal(scale=0.05, size=(500, 3))], axis=1
    )
    ee = rebase_deltas(cmd, r0.as_matrix(), repr="matrix")
    # The commanded motion, applied in the base frame, equals the ee delta applied in the ee frame.
    after_base = Rotation.from_rotvec(cmd[:, 3:]) * r0
    after_ee = r0 * Rotation.from_rotvec(ee[:, 3:])
    assert np.abs(after_base.as_matrix() - after_ee.as_matrix()).max() <= TOL
    assert np.abs(r0.apply(ee[:, :3]) - cmd[:, :3]).max() <= TOL


def test_shapes_dtypes_and_degenerate_lengths():
    pos, quat = random_walk(1, 5)
    one = delta_eef(pos[0], quat[0], repr="quat_xyzw")
    assert one.shape == (4, 6)
    assert delta_eef(pos[:, :1], quat[:, :1], repr="quat_xyzw").shape == (1, 0, 6)
    f32 = delta_eef(pos.astype(np.float32), quat.astype(np.float32), repr="quat_xyzw")
    assert f32.dtype == np.float32
    mixed = delta_eef(pos.astype(np.float32), quat, repr="quat_xyzw")
    assert mixed.dtype == np.float64
    p, rv = integrate_deltas(pos[0, 0], quat[0, 0], one, repr="quat_xyzw")
    assert p.shape == (5, 3) and rv.shape == (5, 3)
