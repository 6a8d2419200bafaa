"""Robot descriptions that ship offline in the ``example-robot-data`` wheel."""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

_ROBOTS_SUBDIR = Path("cmeel.prefix/share/example-robot-data/robots")


@dataclass(frozen=True)
class Arm:
    """A serial arm inside example-robot-data: its URDF and the chain's end links."""

    urdf: str  # relative to the robots folder
    base_link: str
    tip_link: str


ARMS: dict[str, Arm] = {
    "panda": Arm("panda_description/urdf/panda.urdf", "panda_link0", "panda_hand"),
    "ur5": Arm("ur_description/urdf/ur5_robot.urdf", "base_link", "tool0"),
    "so101": Arm("so_arm_description/urdf/so101.urdf", "base_link", "gripper_frame_link"),
    "kinova": Arm("kinova_description/robots/kinova.urdf", "base", "j2s6s200_end_effector"),
}


def robots_dir() -> Path:
    """The ``robots`` folder of the installed example-robot-data wheel.

    Raises:
        FileNotFoundError: the wheel is not installed in this environment.
    """
    for entry in sys.path:
        candidate = Path(entry) / _ROBOTS_SUBDIR
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError(
        "example-robot-data is not installed: run `pip install example-robot-data==6.0.0` "
        "(it ships the URDFs under site-packages/cmeel.prefix/share/example-robot-data/robots)"
    )


def arm_urdf(name: str) -> Path:
    """Path of the URDF of one of :data:`ARMS`.

    Raises:
        KeyError: ``name`` is not one of :data:`ARMS`.
        FileNotFoundError: example-robot-data is not installed.
    """
    if name not in ARMS:
        raise KeyError(f"arm {name!r} is not one of {sorted(ARMS)}")
    return robots_dir() / ARMS[name].urdf
