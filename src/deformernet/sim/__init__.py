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

# What the numeric options of the scene and world configs accept (`config.check_options`),
# declared by name so that this package's `__init__` (run before any of its modules) holds
# them for every command that nests these configs.
from deformernet.config import (  # noqa: E402
    COORDINATE,
    COUNT,
    FRACTION,
    POSITIVE,
    SEED,
    TIME_S,
    Range,
    option_checks,
    unbounded,
)

option_checks(
    "deformernet.sim.scene.SimConfig",
    timestep=Range(gt=0, le=1),
    tolerance=Range(ge=0, le=1),
    iterations=Range(ge=1, le=1_000_000),
    gravity=Range(ge=-1000, le=1000),
    flex_radius=Range(ge=0, le=0.1),
    damping=Range(ge=0, le=100),
    grasp_radius=Range(gt=0, le=1),
    grasp_min_vertices=Range(ge=1, le=10_000),
    grasp_solref=unbounded(
        "MuJoCo solref: (time constant, damping ratio) or negative (stiffness, damping)"
    ),
    grasp_solimp=Range(gt=0, le=1),
    friction=Range(ge=0, le=10),
)
option_checks("deformernet.sim.scene.SceneConfig", cameras=Range(ge=1, le=2))
option_checks(
    "deformernet.sim.scene.CameraConfig",
    position=COORDINATE,
    target=COORDINATE,
    fovy=Range(gt=0, lt=180),
    width=Range(ge=8, le=4096),
    height=Range(ge=8, le=4096),
    table_margin=Range(ge=0, le=1),
    up=unbounded("a direction; its length does not matter"),
    roll_deg=Range(ge=-360, le=360),
    quaternion=unbounded("an orientation (w x y z), normalised where it is used"),
    matrix=unbounded("the entries of a 4x4 pose; its rotation is checked where it is used"),
    preset_scale=Range(gt=0, le=16),
    fx=POSITIVE,
    fy=POSITIVE,
    cx=Range(ge=0, le=16384),
    cy=Range(ge=0, le=16384),
    jitter_mm=Range(ge=0, le=1000),
    jitter_deg=Range(ge=0, le=180),
)
option_checks(
    "deformernet.sim.world.WorldConfig",
    settle_time=Range(ge=0, le=1e6),
    settle_speed=POSITIVE,
    move_tolerance=Range(gt=0, le=1),
    fine_move_tolerance=Range(gt=0, le=1),
    move_time_limit=TIME_S,
    hold_time=Range(ge=0, le=1e6),
    control_period=Range(gt=0, le=10),
    max_vertex_speed=POSITIVE,
    cloud_points=Range(ge=8, le=1_000_000),
    max_grasp_distance=Range(gt=0, le=1),
    viewpoint_seed=SEED,
)
option_checks(
    "deformernet.sim.viewpoints.CameraEnvelope",
    azimuth_deg=Range(ge=-360, le=360),
    elevation_deg=Range(ge=-90, le=90),
    distance=Range(gt=0, le=20),
    target_offset_mm=Range(ge=0, le=1000),
    roll_deg=Range(ge=-360, le=360),
    preset_scale=Range(gt=0, le=16),
    fovy_deg=Range(gt=0, lt=180),
    plain_size=Range(ge=8, le=4096),
    preset_fraction=FRACTION,
    min_object_pixels=Range(ge=0, le=100_000_000),
    min_visible_length=FRACTION,
    max_draws=COUNT,
)
