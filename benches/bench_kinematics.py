"""Peer benchmarks: abot_core against scipy, vectorised numpy and Pinocchio on the same inputs,
in one process. Prints a markdown table with ns per element and the speed-up.

    .venv/bin/python benches/bench_kinematics.py [--n 1000000] [--repeat 5]

Times are the best of ``--repeat`` runs. "1 thread" rows run abot_core with parallelism off.
"""

from __future__ import annotations

import argparse
import os
import platform
from collections.abc import Callable

import numpy as np
from scipy.spatial.transform import Rotation
from timing import best

import abot_core
from abot.robots import ARMS, arm_urdf
from abot_core import rotation as R
from abot_core.kinematics import Chain, delta_eef


def numpy_quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    q = np.where(q[:, 3:] < 0, -q, q)
    s = np.linalg.norm(q[:, :3], axis=1)
    angle = 2 * np.arctan2(s, q[:, 3])
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(angle < 1e-3, 2 + angle**2 / 12, angle / s)
    return q[:, :3] * scale[:, None]


def numpy_quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = a.T
    bx, by, bz, bw = b.T
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        1,
    )


def numpy_delta_eef(pos: np.ndarray, q: np.ndarray) -> np.ndarray:
    inv = q[:-1] * np.array([-1, -1, -1, 1.0])
    dq = numpy_quat_mul(inv, q[1:])
    dp = pos[1:] - pos[:-1]
    u, w = inv[:, :3], inv[:, 3:]
    t = 2 * np.cross(u, dp)
    dp_ee = dp + w * t + np.cross(u, t)
    return np.concatenate([dp_ee, numpy_quat_to_rotvec(dq)], axis=1)


def scipy_delta_eef(pos: np.ndarray, q: np.ndarray) -> np.ndarray:
    rot = Rotation.from_quat(q)
    inv = rot[:-1].inv()
    return np.concatenate([inv.apply(pos[1:] - pos[:-1]), (inv * rot[1:]).as_rotvec()], axis=1)


def pinocchio_fk(urdf: str, tip: str, q: np.ndarray) -> None:
    import pinocchio as pin

    model = pin.buildModelFromUrdf(urdf)
    data = model.createData()
    fid = model.getFrameId(tip)
    full = np.zeros(model.nq)
    for qi in q:
        full[: len(qi)] = qi
        pin.forwardKinematics(model, data, full)
        pin.updateFramePlacement(model, data, fid)


def row(name: str, n: int, ours: float, ours1: float, peers: dict[str, float]) -> str:
    cells = [f"{name}", f"{ours / n * 1e9:.1f}", f"{ours1 / n * 1e9:.1f}"]
    for peer, t in peers.items():
        cells.append(f"{peer} {t / n * 1e9:.0f} ({t / ours:.0f}x)")
    return "| " + " | ".join(cells) + " |"


def timed_both(fn: Callable[[], object], repeat: int) -> tuple[float, float]:
    par = best(fn, repeat)
    abot_core.set_parallelism(False)
    try:
        one = best(fn, repeat)
    finally:
        abot_core.set_parallelism(True)
    return par, one


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1_000_000)
    ap.add_argument("--n-pin", type=int, default=20_000, help="configurations for Pinocchio")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    n, rep = args.n, args.repeat
    rng = np.random.default_rng(0)
    threads = os.environ.get("RAYON_NUM_THREADS", "unset")
    cpu = platform.processor() or platform.machine()
    print(f"N = {n:,}; {os.cpu_count()} cores; RAYON_NUM_THREADS={threads}; {cpu}")
    print(
        "| operation | abot_core ns/elem (all cores) | abot_core ns/elem (1 thread) "
        "| peers: ns/elem (speed-up vs ours, all cores) |"
    )
    print("|---|---|---|---|")

    q = rng.normal(size=(n, 4))
    par, one = timed_both(lambda: R.quat_to_rotvec(q), rep)
    peers = {
        "scipy": best(lambda: Rotation.from_quat(q).as_rotvec(), rep),
        "numpy": best(lambda: numpy_quat_to_rotvec(q), rep),
    }
    print(row("quat → rotvec", n, par, one, peers))

    r = Rotation.from_quat(q).as_rotvec()
    par, one = timed_both(lambda: R.rotvec_to_quat(r), rep)
    print(
        row(
            "rotvec → quat",
            n,
            par,
            one,
            {"scipy": best(lambda: Rotation.from_rotvec(r).as_quat(), rep)},
        )
    )

    m = Rotation.from_rotvec(r).as_matrix()
    par, one = timed_both(lambda: R.matrix_to_rotvec(m), rep)
    print(
        row(
            "matrix → rotvec",
            n,
            par,
            one,
            {"scipy": best(lambda: Rotation.from_matrix(m).as_rotvec(), rep)},
        )
    )

    e = rng.uniform(-np.pi, np.pi, size=(n, 3))
    par, one = timed_both(lambda: R.euler_to_rotvec(e, "xyz"), rep)
    print(
        row(
            "euler xyz → rotvec",
            n,
            par,
            one,
            {"scipy": best(lambda: Rotation.from_euler("xyz", e).as_rotvec(), rep)},
        )
    )

    par, one = timed_both(lambda: R.rotvec_to_euler(r, "ZYX"), rep)
    print(
        row(
            "rotvec → euler ZYX",
            n,
            par,
            one,
            {"scipy": best(lambda: Rotation.from_rotvec(r).as_euler("ZYX"), rep)},
        )
    )

    pos = np.cumsum(rng.normal(scale=0.01, size=(n + 1, 3)), axis=0)
    qt = Rotation.from_rotvec(np.cumsum(rng.normal(scale=0.05, size=(n + 1, 3)), axis=0)).as_quat()
    par, one = timed_both(lambda: delta_eef(pos, qt, repr="quat_xyzw"), rep)
    peers = {
        "scipy": best(lambda: scipy_delta_eef(pos, qt), rep),
        "numpy": best(lambda: numpy_delta_eef(pos, qt), rep),
    }
    print(row("delta-EEF (quat, ee frame) per pair", n, par, one, peers))

    mt = Rotation.from_quat(qt).as_matrix()
    par, one = timed_both(lambda: delta_eef(pos, mt, repr="matrix"), rep)
    print(row("delta-EEF (matrix, ee frame) per pair", n, par, one, {}))

    for arm in ["panda", "ur5"]:
        spec = ARMS[arm]
        urdf = str(arm_urdf(arm))
        chain = Chain.from_urdf(urdf, spec.base_link, spec.tip_link)
        qj = rng.uniform(-1, 1, size=(n, chain.dof))
        par, one = timed_both(lambda chain=chain, qj=qj: chain.fk(qj), rep)
        k = args.n_pin
        t_pin = best(lambda urdf=urdf, tip=spec.tip_link, qk=qj[:k]: pinocchio_fk(urdf, tip, qk), 1)
        print(
            row(
                f"FK {arm} ({chain.dof} joints) per configuration",
                n,
                par,
                one,
                {"Pinocchio (Python loop)": t_pin * n / k},
            )
        )


if __name__ == "__main__":
    main()
