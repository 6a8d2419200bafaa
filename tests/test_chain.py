"""URDF forward kinematics cross-checked against Pinocchio 4.x on example-robot-data arms.

Tolerance: position <= 1e-10 m and rotation <= 1e-10 rad on 10,000 random configurations per
arm.
"""

import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from abot.fk_demo import pinocchio_poses
from abot.robots import ARMS, arm_urdf, robots_dir
from abot_core.kinematics import Chain

N = 10_000
rng = np.random.default_rng(3)


def random_q(chain: Chain, n: int) -> np.ndarray:
    lo, hi = chain.limits.T
    lo = np.where(np.isfinite(lo), lo, -2 * np.pi)
    hi = np.where(np.isfinite(hi), hi, 2 * np.pi)
    return rng.uniform(lo, hi, size=(n, chain.dof))


def assert_close(chain, q, pos_ref, rot_ref):
    t = chain.fk(q)
    pos, quat = chain.fk_pos_quat(q)
    assert np.abs(t[:, :3, 3] - pos_ref).max() <= 1e-10
    assert np.abs(pos - pos_ref).max() <= 1e-10
    angle = (Rotation.from_matrix(rot_ref).inv() * Rotation.from_quat(quat)).magnitude()
    assert angle.max() <= 1e-10
    assert np.abs(t[:, :3, :3] - rot_ref).max() <= 1e-10
    assert np.array_equal(t[:, 3], np.tile([0.0, 0, 0, 1], (len(q), 1)))
    assert (quat[:, 3] >= 0).all()


@pytest.mark.parametrize("arm", sorted(ARMS))
def test_fk_matches_pinocchio(arm):
    spec = ARMS[arm]
    urdf = str(arm_urdf(arm))
    chain = Chain.from_urdf(urdf, spec.base_link, spec.tip_link)
    q = random_q(chain, N)
    assert_close(chain, q, *pinocchio_poses(urdf, chain, q))


def test_kinova_continuous_joints_take_one_angle():
    chain = Chain.from_urdf(arm_urdf("kinova"), ARMS["kinova"].base_link, ARMS["kinova"].tip_link)
    assert chain.dof == 6
    lim = chain.limits
    assert np.isinf(lim[[0, 3, 5]]).all() and np.isfinite(lim[[1, 2, 4]]).all()
    # One full turn of a continuous joint is the same pose.
    q = random_q(chain, 100)
    q2 = q.copy()
    q2[:, 0] += 2 * np.pi
    assert np.abs(chain.fk(q) - chain.fk(q2)).max() <= 1e-12


def test_prismatic_joint_and_base_not_at_root():
    urdf = str(arm_urdf("panda"))
    chain = Chain.from_urdf(urdf, "panda_link2", "panda_leftfinger")
    assert chain.joint_names == [f"panda_joint{i}" for i in range(3, 8)] + ["panda_finger_joint1"]
    q = random_q(chain, 2_000)
    assert_close(chain, q, *pinocchio_poses(urdf, chain, q))


def test_tcp_offset_matches_the_urdf_tcp_frame():
    urdf = str(arm_urdf("panda"))
    # panda.urdf places panda_hand_tcp 0.1034 m along z of panda_hand.
    chain = Chain.from_urdf(urdf, "panda_link0", "panda_hand", tcp=([0, 0, 0.1034], [0, 0, 0]))
    q = random_q(chain, 2_000)
    assert_close(chain, q, *pinocchio_poses(urdf, chain, q, tip_frame="panda_hand_tcp"))
    # A rotated tcp: compare with composing the offset by hand.
    rpy = np.array([0.1, -0.4, 1.3])
    rot_chain = Chain.from_urdf(urdf, "panda_link0", "panda_hand", tcp=([0.01, 0.02, 0.1], rpy))
    plain = Chain.from_urdf(urdf, "panda_link0", "panda_hand")
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()
    offset[:3, 3] = [0.01, 0.02, 0.1]
    assert np.abs(rot_chain.fk(q) - plain.fk(q) @ offset).max() <= 1e-12


def test_xml_text_path_and_pathlike_agree():
    path = arm_urdf("ur5")
    a = Chain.from_urdf(path, "base_link", "tool0")
    b = Chain.from_urdf(str(path), "base_link", "tool0")
    c = Chain.from_urdf(path.read_text(), "base_link", "tool0")
    q = random_q(a, 10)
    assert np.array_equal(a.fk(q), b.fk(q)) and np.array_equal(a.fk(q), c.fk(q))
    assert a.joint_names == c.joint_names and "tool0" in repr(a)


def test_batches_with_leading_dims_and_float32():
    chain = Chain.from_urdf(arm_urdf("panda"), "panda_link0", "panda_hand")
    q = random_q(chain, 24).reshape(2, 3, 4, 7)
    t = chain.fk(q)
    assert t.shape == (2, 3, 4, 4, 4)
    assert np.array_equal(t.reshape(-1, 4, 4), chain.fk(q.reshape(-1, 7)))
    pos, quat = chain.fk_pos_quat(q.astype(np.float32))
    assert pos.dtype == np.float32 and quat.shape == (2, 3, 4, 4)
    assert chain.fk(q[0, 0, 0]).shape == (4, 4)


def test_parallel_fk_survives_fork():
    """A forked child (a DataLoader worker) runs large batches after the parent used the pool."""
    code = f"""
import os, sys, numpy as np
sys.path[:0] = {sys.path!r}
from abot.robots import arm_urdf
from abot_core.kinematics import Chain
chain = Chain.from_urdf(arm_urdf("panda"), "panda_link0", "panda_hand")
q = np.random.default_rng(0).uniform(-1, 1, size=(200_000, 7))
ref = chain.fk(q)
pid = os.fork()
if pid == 0:
    os._exit(0 if np.array_equal(chain.fk(q), ref) else 3)
_, status = os.waitpid(pid, 0)
sys.exit(os.waitstatus_to_exitcode(status))
"""
    env = dict(os.environ, RAYON_NUM_THREADS="2")
    res = subprocess.run([sys.executable, "-c", code], env=env, timeout=120)
    assert res.returncode == 0


def test_robots_dir_is_found():
    assert (robots_dir() / ARMS["panda"].urdf).is_file()


def _runs_beside(call) -> bool:
    """Whether the main thread runs Python code while ``call`` runs in a worker thread. With
    the switch interval at 1,000 s, the interpreter never takes the GIL from a thread: the
    main thread gets it only where the worker lets go of it (or ends)."""
    import threading

    done: list[bool] = []

    def work() -> None:
        call()
        done.append(True)

    old = sys.getswitchinterval()
    sys.setswitchinterval(1000.0)
    try:
        worker = threading.Thread(target=work)
        worker.start()  # returns once the worker has started and let go of the GIL
        beside = not done
        worker.join()
    finally:
        sys.setswitchinterval(old)
    return beside


def test_fk_releases_the_gil():
    chain = Chain.from_urdf(arm_urdf("panda"), "panda_link0", "panda_hand")
    q = rng.uniform(-1, 1, size=(200_000, 7))
    assert _runs_beside(lambda: chain.fk(q))
    assert not _runs_beside(lambda: sum(range(2_000_000)))  # pure Python keeps the GIL
