"""The simulated world: the only package that imports mujoco.

Headless CPU rendering needs a GL backend chosen before mujoco is imported; EGL is the default
(Debian: libegl1 libegl-mesa0 libgl1-mesa-dri), `MUJOCO_GL=osmesa` works too.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import logging  # noqa: E402

import mujoco  # noqa: E402

_log = logging.getLogger("deformernet.sim")


def _mujoco_warning(message: str) -> None:
    """MuJoCo's warnings go to logging instead of raw stderr; instabilities are raised by the
    world itself (SimulationDiverged), and the tet-mesh preconditioner notice at t=0 is benign."""
    text = message.strip()
    benign = "preconditioner" in text or "Inertia matrix is too close to singular" in text
    _log.log(logging.DEBUG if benign else logging.WARNING, "mujoco: %s", text)


mujoco.set_mju_user_warning(_mujoco_warning)
