"""GenerateConfig: the single source of truth for a data-generation run (CLI, run folder, resume).

Reading of DESIGN.md 6 used here (documented in docs/data.md):

- Target offsets are drawn per trajectory as dx ~ U(-m, m), dy ~ U(0, m), dz ~ U(0, m) and
  added to the *initial* grasp position (not to the previous target), so the G targets of a
  pair are chained: trajectory g starts wherever trajectory g-1 ended.
- "Robot frame" in the original meant a frame whose +y points from the object towards the robot
  and +z up. Our world frame has the same sense (object long axis +y, fixed side at -y, robot on
  the +y side, table z = 0), so offsets are drawn directly in world axes: +y pulls away from the
  fixed side, +z lifts, x is symmetric.
- m is one bound shared by the three axes: box m = 0.8 * 0.7 * min(length, 0.3) (the product,
  0.56 * min(length, 0.3): 4-12 cm over the training boxes); cylinder m = 0.4 * length;
  hemisphere m = 0.08 * radius / 0.2 with the *sphere* radius (4-6 cm). The tissue bounds
  (0.12, 0.12, 0.10) are per axis; `max_displacement` sets any per-axis bound by hand.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from deformernet.config import to_dict
from deformernet.sim.objects import (
    ObjectParams,
    check_shape,
    check_stiffness_class,
    target_offset_range,
)
from deformernet.sim.world import WorldConfig

SCALES: dict[str, tuple[int, int]] = {"default": (6, 5), "paper": (300, 10)}
"""(pairs N, targets G) per scale: the default runs in a few CPU-minutes; paper is 300 x 10."""

TISSUE_BOUND = (0.12, 0.12, 0.10)

RUNTIME_FIELDS = frozenset(
    {"out", "workers", "ray", "progress", "max_pool_restarts", "scale", "max_pair_attempts"}
)
"""Fields that change how a run executes but not what it produces (ignored by the resume check).
`scale` only supplies defaults for `pairs`/`targets`, whose resolved values are compared; pair
attempts are numbered the same whatever the limit, so raising `max_pair_attempts` to finish a
stubborn pair leaves every other pair's data unchanged."""


@dataclass
class GenerateConfig:
    """Training data for one object type (primitive x stiffness class), resumable and parallel."""

    out: Path
    """Dataset folder; created if missing, resumed if it holds a run of the same config."""
    shape: str = "box"
    """Primitive: box, cylinder or hemisphere."""
    stiffness: int = 5
    """Stiffness class in kPa: 1, 5 or 10 (E ~ N(1, 0.2), N(5, 1), N(10, 1) kPa)."""
    scale: Literal["default", "paper"] = "default"
    """Sets pairs x targets when they are not given: default 6 x 5, paper 300 x 10."""
    pairs: int | None = None
    """N (initial configuration, manipulation point) pairs; overrides the scale."""
    targets: int | None = None
    """G random targets chained from each pair's grasp; overrides the scale."""
    seed: int = 0
    """Base seed; pair i uses SeedSequence(seed, spawn_key=(i, attempt))."""
    inside: bool = True
    """Sample objects from the type's training (inside) distribution, else from outside it."""
    target_vertices: int = 500
    """Mesh resolution (vertices); DESIGN.md 3 measured ~500 as the speed/accuracy default."""
    density: float = 100.0
    """kg/m^3 (the original's 100; tissue-like is 1000)."""
    dims: dict[str, float] | None = None
    """Fixed object dimensions (m) instead of sampled ones, e.g. the retraction tissue's
    `--dims width 0.15 length 0.20 thickness 0.015`; None samples them (inside/outside)."""
    displacement_scale: float = 1.0
    """Multiplies the per-primitive bound m (tests use small moves)."""
    max_displacement: tuple[float, float, float] | None = None
    """Per-axis bound (m) instead of the primitive's m, e.g. the tissue's 0.12 0.12 0.10."""
    record_every: float = 0.25
    """Seconds of motion between checkpoints."""
    max_checkpoints: int = 15
    """Most checkpoints kept per trajectory, the final (goal) one included."""
    organized_size: int = 64
    """Side of the stored organized cloud (area-pooled from the camera's); 0 stores none."""
    material: bool = False
    """Also store, per organized pixel, the rest-state position of the object point it shows:
    the simulator's ground-truth correspondence, which `train-keypoints` uses to teach keypoints
    to stay on the same material point (`--correspondence-weight`)."""
    grasp_free_fraction: float = 0.25
    """Manipulation points lie beyond the fixed end + this fraction of the object's length."""
    grasp_min_normal_z: float = 0.5
    """Manipulation points are surface vertices whose outward normal has z above this."""
    grasp_tries: int = 30
    """Candidate manipulation points tried (grasp must succeed) before redrawing the object."""
    max_pair_attempts: int = 5
    """Redraws of a pair's object after a failure (divergence, no reachable grasp)."""
    max_trajectory_attempts: int = 3
    """Redraws of one trajectory's target after a divergence before the pair is redrawn."""
    workers: int = 1
    """Local worker processes (1 runs in this process)."""
    ray: str | None = None
    """Ray cluster address ('auto', 'ray://host:port', or 'local' for a new local instance)."""
    max_pool_restarts: int = 10
    """How often a broken worker pool is restarted before the run gives up."""
    progress: bool = True
    """Show a tqdm progress bar."""
    world: WorldConfig = field(default_factory=WorldConfig)
    """Simulator settings (physics, camera, robot, move tolerance and hold time)."""

    def resolved(self) -> GenerateConfig:
        """A copy with pairs/targets filled in from the scale and every field validated."""
        n, g = SCALES[self.scale] if self.scale in SCALES else (None, None)
        cfg = dataclasses.replace(
            self,
            out=Path(self.out),
            pairs=self.pairs if self.pairs is not None else n,
            targets=self.targets if self.targets is not None else g,
        )
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """Reject bad values with messages that name the option."""
        check_shape(self.shape)
        check_stiffness_class(self.stiffness)
        if self.scale not in SCALES:
            raise ValueError(f"scale: unknown {self.scale!r}; choose one of {sorted(SCALES)}")
        for name in ("pairs", "targets"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, int) or v < 1):
                raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")
        ints_min = {
            "max_checkpoints": 2,
            "grasp_tries": 1,
            "max_pair_attempts": 1,
            "max_trajectory_attempts": 1,
            "workers": 1,
            "max_pool_restarts": 0,
        }
        for name, lo in ints_min.items():
            v = getattr(self, name)
            if not isinstance(v, int) or v < lo:
                raise ValueError(f"{name}: must be an integer >= {lo}, got {v!r}")
        if not (self.record_every > 0):
            raise ValueError(f"record_every: must be positive seconds, got {self.record_every}")
        if not (self.displacement_scale > 0):
            raise ValueError(f"displacement_scale: must be positive, got {self.displacement_scale}")
        if self.max_displacement is not None:
            md = np.asarray(self.max_displacement, dtype=float)
            if md.shape != (3,) or not np.isfinite(md).all() or (md <= 0).any():
                raise ValueError(
                    f"max_displacement: need three positive bounds (m), got {self.max_displacement}"
                )
        if not (0.0 <= self.grasp_free_fraction < 1.0):
            raise ValueError(
                f"grasp_free_fraction: must be in [0, 1), got {self.grasp_free_fraction}"
            )
        if not (-1.0 <= self.grasp_min_normal_z < 1.0):
            raise ValueError(
                f"grasp_min_normal_z: must be in [-1, 1), got {self.grasp_min_normal_z}"
            )
        cam = self.world.scene.camera
        if self.organized_size < 0 or (
            self.organized_size
            and (cam.width % self.organized_size or cam.height % self.organized_size)
        ):
            raise ValueError(
                f"organized_size: must be 0 or divide the camera's {cam.width}x{cam.height} "
                f"pixels, got {self.organized_size}"
            )
        if self.material and not self.organized_size:
            raise ValueError("material: needs organized clouds (organized_size > 0)")
        if cam.width != cam.height and self.organized_size:
            raise ValueError("organized_size: pooling needs a square camera image")
        # ObjectParams validates density and the mesh resolution with its own messages.
        ObjectParams(
            shape=self.shape,
            dims=dict(self.dims) if self.dims is not None else _example_dims(self.shape),
            density=self.density,
            target_vertices=self.target_vertices,
        )
        if self.ray is not None and not str(self.ray).strip():
            raise ValueError("ray: give a cluster address, 'auto' or 'local'")

    @property
    def n_trajectories(self) -> int:
        assert self.pairs is not None and self.targets is not None, "call resolved() first"
        return self.pairs * self.targets


def _example_dims(shape: str) -> dict[str, float]:
    return {
        "box": {"width": 0.1, "length": 0.16, "thickness": 0.035},
        "cylinder": {"radius": 0.02, "length": 0.15},
        "hemisphere": {"radius": 0.12},
    }[shape]


def data_fields(cfg: GenerateConfig) -> dict[str, Any]:
    """The part of a resolved config that determines the data (compared on resume)."""
    d = to_dict(cfg)
    return {k: v for k, v in d.items() if k not in RUNTIME_FIELDS}


def config_differences(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """Human-readable 'field: old -> new' lines between two (nested) config dicts.

    A field the old config did not have yet and the new one leaves at None or False (how new
    options arrive: off, i.e. the old behaviour) is not a difference, so datasets outlive new
    options.
    """
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k, "<absent>"), new.get(k, "<absent>")
        if a == "<absent>" and (b is None or b is False):
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: {a!r} -> {b!r}")
    return out


def displacement_bound(params: ObjectParams, cfg: GenerateConfig) -> np.ndarray:
    """Per-axis bound m (metres) of the target offsets for this object (DESIGN.md 6)."""
    if cfg.max_displacement is not None:
        m = np.asarray(cfg.max_displacement, dtype=float)
    else:
        m = np.full(3, target_offset_range(params))
    return m * cfg.displacement_scale
