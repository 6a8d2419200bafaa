"""Peer benchmarks for abot_core.codec, in one process on the same inputs.

    .venv/bin/python benches/bench_codec.py

NormStats over 10 M x 14 values (ours: one pass with mergeable sketches; numpy: mean, std and
exact quantiles over the pooled array) and to_unified over a 1,000-step quaternion trajectory
(ours vs the same computation with scipy's Rotation). Best of a few runs.
"""

from __future__ import annotations

import os

# Neither side calls BLAS, but idle OpenBLAS workers that numpy starts spin after any BLAS call
# and take a core from our pool on a 2-core machine (as in bench_fast.py).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation
from timing import best

from abot_core.codec import ActionSpec, NormStats, to_unified

SPEC = {
    "action_dim": 8,
    "state_dim": 8,
    "arms": [
        {
            "side": "right",
            "action": {
                "type": "absolute",
                "position": [0, 3],
                "rotation": [3, 7],
                "repr": "quat_xyzw",
            },
            "state": {"type": "pose", "position": [0, 3], "rotation": [3, 7], "repr": "quat_xyzw"},
            "gripper": {"action": 7, "state": 7, "open": 0.0, "closed": 1.0},
        }
    ],
}


def scipy_to_unified(a, s):
    rs, ra = Rotation.from_quat(s[:, 3:7]), Rotation.from_quat(a[:, 3:7])
    inv = rs.inv()
    return np.column_stack([inv.apply(a[:, :3] - s[:, :3]), (inv * ra).as_rotvec(), a[:, 7]])


def main() -> None:
    rng = np.random.default_rng(0)
    x = rng.normal(size=(10_000_000, 14))
    ours = best(lambda: NormStats(14).update(x).to_dict(), 3)
    peer = best(lambda: (x.mean(0), x.std(0), np.quantile(x, [0.01, 0.99], axis=0)), 1)
    print("| operation | abot_core | peer | speed-up |")
    print("|---|---|---|---|")
    name = "NormStats 10 M x 14 (mean, std, min, max, q01, q99)"
    print(f"| {name} | {ours:.2f} s | numpy {peer:.2f} s | {peer / ours:.1f}x |")
    spec = ActionSpec.from_dict(SPEC)
    t = 1000
    s = np.column_stack(
        [rng.normal(size=(t, 3)), Rotation.random(t, rng=1).as_quat(), rng.random(t)]
    )
    a = np.column_stack(
        [rng.normal(size=(t, 3)), Rotation.random(t, rng=2).as_quat(), rng.random(t)]
    )
    ours = best(lambda: to_unified(a, s, spec), 200)
    peer = best(lambda: scipy_to_unified(a, s), 200)
    name = "to_unified, 1,000-step quaternion trajectory"
    print(f"| {name} | {ours * 1e6:.0f} µs | scipy {peer * 1e6:.0f} µs | {peer / ours:.1f}x |")


if __name__ == "__main__":
    main()
