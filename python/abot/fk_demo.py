"""`abot demo`: a real arm's joint trajectory → end-effector poses → UniACT-style deltas,
each step checked against Pinocchio, an independent implementation."""

from __future__ import annotations

import time

import numpy as np

from abot.robots import ARMS, arm_urdf
from abot_core.kinematics import Chain, delta_eef, integrate_deltas
from abot_core.rotation import rotvec_to_matrix


def smooth_trajectory(chain: Chain, steps: int, seed: int) -> np.ndarray:
    """A smooth joint trajectory (steps, dof) inside the joint limits: a few random sinusoids
    per joint, as a teleoperated arm would move at 50 Hz."""
    rng = np.random.default_rng(seed)
    lo, hi = chain.limits.T
    lo = np.where(np.isfinite(lo), lo, -np.pi)
    hi = np.where(np.isfinite(hi), hi, np.pi)
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * 0.9
    t = np.arange(steps)[:, None] / 50.0
    freq = rng.uniform(0.02, 0.1, size=(3, chain.dof))
    phase = rng.uniform(0, 2 * np.pi, size=(3, chain.dof))
    wave = sum(np.sin(2 * np.pi * freq[k] * t + phase[k]) for k in range(3)) / 3
    return mid + half * wave


def pinocchio_poses(
    urdf: str, chain: Chain, q: np.ndarray, tip_frame: str | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Tip positions (T, 3) and rotation matrices (T, 3, 3) relative to the chain's base link,
    computed by Pinocchio for joint vectors ``q`` (T, dof) in the chain's joint order.

    Args:
        tip_frame: a Pinocchio frame to use instead of the chain's tip link.

    Raises:
        ValueError: a frame or joint the Pinocchio model does not have.
    """
    import pinocchio as pin

    model = pin.buildModelFromUrdf(urdf)
    data = model.createData()
    tip_name = tip_frame or chain.tip_link
    for name in (tip_name, chain.base_link):
        if not model.existFrame(name):
            raise ValueError(f"Pinocchio's model of {urdf} has no frame {name!r}")
    tip = model.getFrameId(tip_name)
    base = model.getFrameId(chain.base_link)
    # Continuous joints have nq = 2 (cos, sin) in Pinocchio: build q through integrate().
    idx_v = [model.joints[model.getJointId(n)].idx_v for n in chain.joint_names]
    if len(set(idx_v)) != chain.dof:
        raise ValueError(f"Pinocchio's model of {urdf} lacks some of {chain.joint_names}")
    pos, rot = np.empty((len(q), 3)), np.empty((len(q), 3, 3))
    v = np.zeros(model.nv)
    for i, qi in enumerate(q):
        v[idx_v] = qi
        pin.framesForwardKinematics(model, data, pin.integrate(model, pin.neutral(model), v))
        m = data.oMf[base].inverse() * data.oMf[tip]
        pos[i], rot[i] = m.translation, m.rotation
    return pos, rot


def pinocchio_deltas(pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """End-effector-frame step deltas (T-1, 6) with Pinocchio's own SE(3) algebra."""
    import pinocchio as pin

    out = np.empty((len(pos) - 1, 6))
    for t in range(len(pos) - 1):
        rel = pin.SE3(rot[t], pos[t]).inverse() * pin.SE3(rot[t + 1], pos[t + 1])
        out[t, :3] = rel.translation
        out[t, 3:] = pin.log3(pin.Quaternion(rel.rotation).toRotationMatrix())
    return out


def run(arm: str = "panda", steps: int = 2000, seed: int = 0) -> int:
    """Runs the demo and prints the agreement; returns 0 when it is within tolerance.

    The re-integrated rows rebuild the whole trajectory from its first pose and the deltas
    (``integrate_deltas``), so they show how round-off accumulates over ``steps`` steps.
    """
    if arm not in ARMS:
        raise FileNotFoundError(f"no arm {arm!r}; choose one of {sorted(ARMS)}")
    spec = ARMS[arm]
    urdf = str(arm_urdf(arm))
    chain = Chain.from_urdf(urdf, spec.base_link, spec.tip_link)
    print(f"{arm}: {chain}")
    q = smooth_trajectory(chain, steps, seed)

    t0 = time.perf_counter()
    pos, quat = chain.fk_pos_quat(q)
    deltas = delta_eef(pos, quat, repr="quat_xyzw", frame="ee")
    ours_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    pin_pos, pin_rot = pinocchio_poses(urdf, chain, q)
    pin_deltas = pinocchio_deltas(pin_pos, pin_rot)
    pin_s = time.perf_counter() - t0

    back_pos, back_rv = integrate_deltas(pos[0], quat[0], deltas, repr="quat_xyzw", frame="ee")
    errors = {
        "FK position (m)": np.abs(pos - pin_pos).max(),
        "FK rotation (max |ΔR|)": np.abs(chain.fk(q)[:, :3, :3] - pin_rot).max(),
        "delta position (m)": np.abs(deltas[:, :3] - pin_deltas[:, :3]).max(),
        "delta rotation (rad)": np.abs(deltas[:, 3:] - pin_deltas[:, 3:]).max(),
        "re-integrated position (m)": np.abs(back_pos - pin_pos).max(),
        "re-integrated rotation (max |ΔR|)": np.abs(rotvec_to_matrix(back_rv) - pin_rot).max(),
    }
    tolerance = 1e-9
    print(
        f"{steps} steps, {chain.dof} joints; step length up to "
        f"{np.linalg.norm(deltas[:, :3], axis=1).max() * 1000:.2f} mm, "
        f"{np.linalg.norm(deltas[:, 3:], axis=1).max():.4f} rad"
    )
    print(f"{'vs Pinocchio':36s} {'max abs error':>14s}")
    for name, err in errors.items():
        print(f"{name:36s} {err:14.2e}")
    print(
        f"time: abot_core FK + deltas {ours_s * 1e3:.2f} ms, Pinocchio from Python "
        f"{pin_s * 1e3:.1f} ms ({pin_s / ours_s:.0f}x)"
    )
    worst = max(errors.values())
    verdict = "agree" if worst <= tolerance else "DISAGREE"
    print(f"abot_core and Pinocchio {verdict} to {worst:.1e} (tolerance {tolerance:.0e})")
    return 0 if worst <= tolerance else 1
