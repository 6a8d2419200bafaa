"""Offscreen rendering of MuJoCo scenes, and a check that says what to install when it fails."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

BACKENDS = ("egl", "osmesa", "glfw")
# MetaWorld's corner cameras render upside down; flipped on both axes.
_FLIPPED = {"corner", "corner2", "corner3", "corner4"}
# LIBERO's images as its published datasets store them: robosuite's (upside-down) frame rotated
# by 180 degrees, i.e. the camera's image mirrored left-right.
_MIRRORED = {"agentview", "robot0_eye_in_hand"}


def _hint(why: str) -> str:
    return (
        f"offscreen rendering is unavailable ({why}). Set MUJOCO_GL=egl (needs libegl1, "
        "present on most machines with a GPU driver or Mesa) or MUJOCO_GL=osmesa "
        "(apt-get install -y libosmesa6); make demo and make test export MUJOCO_GL=egl"
    )


def check_rendering() -> None:
    """Raises RuntimeError with what to set or install when MuJoCo cannot render offscreen."""
    backend = os.environ.setdefault("MUJOCO_GL", "egl")
    if backend not in BACKENDS:
        raise RuntimeError(_hint(f"MUJOCO_GL={backend!r} is not one of {', '.join(BACKENDS)}"))
    try:
        import mujoco

        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
        r = mujoco.Renderer(model, 8, 8)
        r.close()
    except Exception as e:  # mujoco raises plain Exceptions for GL failures
        raise RuntimeError(_hint(f"{type(e).__name__}: {e}")) from e


class Renderer:
    """Camera images of a MuJoCo model at a fixed square size, fast settings (no multisample
    anti-aliasing, shadows or reflections: ~10x the default frame rate, facts § 6)."""

    def __init__(self, model: Any, size: int) -> None:
        import mujoco

        os.environ.setdefault("MUJOCO_GL", "egl")
        model.vis.quality.offsamples = 0
        try:
            self._r = mujoco.Renderer(model, size, size)
        except Exception as e:  # mujoco raises plain Exceptions for GL failures
            raise RuntimeError(_hint(f"{type(e).__name__}: {e}")) from e
        self._flags = (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION)

    def render(self, data: Any, camera: str) -> np.ndarray:
        self._r.update_scene(data, camera=camera)
        for f in self._flags:
            self._r.scene.flags[f] = False
        img = self._r.render()
        if camera in _FLIPPED:
            return img[::-1, ::-1].copy()
        return img[:, ::-1].copy() if camera in _MIRRORED else img

    def close(self) -> None:
        self._r.close()
