"""GenerateConfig: the single source of truth for a data-generation run (CLI, run folder, resume).

Also `ShowConfig`, the flags of `deformernet data show` (here, not in `data.show`, so that its
`--help` loads neither torch nor matplotlib).

Reading of docs/design.md 6 used here (documented in docs/data.md):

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
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tyro

from deformernet.config import (
    COUNT,
    FRACTION,
    OUT_DIR,
    OUT_FILE,
    SEED,
    STIFFNESS_KPA,
    THREADS,
    Range,
    Scale,
    scale_preset,
    to_dict,
)
from deformernet.sim.arms import GRASP_SEPARATION
from deformernet.sim.objects import (
    DEFAULT_DIMS,
    FAMILIES,
    ObjectChoice,
    ObjectChoiceArgs,
    ObjectSpec,
    target_offset_range,
)
from deformernet.sim.scene import SimConfig
from deformernet.sim.world import WorldConfig

SCALES: dict[Scale, tuple[int, int]] = {"default": (6, 5), "paper": (300, 10)}
"""(pairs N, targets G) per scale: the default runs in a few CPU-minutes; paper is 300 x 10."""

TISSUE_BOUND = (0.12, 0.12, 0.10)

RUNTIME_FIELDS = frozenset(
    {"out", "workers", "ray", "progress", "max_pool_restarts", "scale", "max_pair_attempts"}
)
"""Fields that change how a run executes but not what it produces (ignored by the resume check).
`scale` only supplies defaults for `pairs`/`targets`, whose resolved values are compared; pair
attempts are numbered the same whatever the limit, so raising `max_pair_attempts` to finish a
stubborn pair leaves every other pair's data unchanged."""


ROTATION_GRASP_MIN_VERTICES = 6
"""Held vertices a dataset with tool rotations needs at least: on coarse meshes fewer can lie
on one line, which holds the patch's position but not its roll (docs/simulation.md, "Tool
pose")."""

_DEFAULT_GRASP_MIN_VERTICES = SimConfig().grasp_min_vertices


MIX_ALL = "all"
"""`--mix.families all`: every procedural family (FAMILIES)."""


@dataclass
class MixConfig:
    """Mixed training data (one run over several object types, docs/data.md "Mixed data").

    Pair i gets its family from a seeded permutation of the families per block of len(families)
    pairs (so the counts differ by at most one), its size and Young's modulus from its own
    attempt seed; all three are stored with the pair's object parameters.
    """

    families: tuple[str, ...] | None = None
    """Families to mix (box cylinder hemisphere ellipsoid capsule blob, or 'all'); None = off:
    one object type from --shape/--object and --stiffness."""
    exclude: tuple[str, ...] = ()
    """Families held out of the data entirely (e.g. blob, for a held-out test)."""
    stiffness_kpa_range: Annotated[tuple[float, float], STIFFNESS_KPA] = (1.0, 10.0)
    """Young's modulus range (kPa), drawn continuously per pair (replaces --stiffness)."""
    stiffness_distribution: Literal["log-uniform", "uniform"] = "log-uniform"
    """log-uniform: as many pairs per factor of stiffness (1-2 kPa as many as 5-10 kPa)."""
    inside_fraction: Annotated[float, FRACTION] = 1.0
    """Probability that a pair's sizes come from its family's training (inside) ranges; the
    rest are drawn outside them (replaces --inside)."""

    @property
    def enabled(self) -> bool:
        return self.families is not None

    def active_families(self) -> tuple[str, ...]:
        """The families pairs are drawn from: `families` ('all' expanded) minus `exclude`."""
        if self.families is None:
            return ()
        names = FAMILIES if tuple(self.families) == (MIX_ALL,) else tuple(self.families)
        return tuple(f for f in names if f not in self.exclude)

    def validate(self) -> None:
        """One-line errors naming the option."""
        if self.families is None:
            if self.exclude:
                raise ValueError("mix.exclude: needs --mix.families (the families to mix)")
            return
        fams = tuple(self.families)
        if not fams:
            raise ValueError("mix.families: give at least one family (or 'all')")
        if MIX_ALL in fams and len(fams) > 1:
            raise ValueError("mix.families: 'all' stands alone; use --mix.exclude to drop some")
        for name, group in (("families", fams), ("exclude", tuple(self.exclude))):
            for f in group:
                if f == MIX_ALL and name == "families":
                    continue
                if f not in FAMILIES:
                    raise ValueError(
                        f"mix.{name}: unknown family {f!r}; choose from {', '.join(FAMILIES)}"
                    )
            dup = sorted({f for f in group if group.count(f) > 1})
            if dup:
                raise ValueError(f"mix.{name}: {', '.join(dup)} given more than once")
        listed = FAMILIES if fams == (MIX_ALL,) else fams
        stray = [f for f in self.exclude if f not in listed]
        if stray:
            raise ValueError(f"mix.exclude: {', '.join(stray)} is not in mix.families")
        if not self.active_families():
            raise ValueError("mix.exclude: excludes every family of mix.families")
        r = np.asarray(self.stiffness_kpa_range, dtype=float)
        if r.shape != (2,) or not np.isfinite(r).all() or r[0] <= 0 or r[0] > r[1]:
            raise ValueError(
                "mix.stiffness_kpa_range: need two positive kPa values, low <= high, got "
                f"{self.stiffness_kpa_range}"
            )
        if self.stiffness_distribution not in ("log-uniform", "uniform"):
            raise ValueError(
                f"mix.stiffness_distribution: unknown {self.stiffness_distribution!r}; "
                "choose log-uniform or uniform"
            )
        if not (0.0 <= self.inside_fraction <= 1.0):
            raise ValueError(f"mix.inside_fraction: must be in [0, 1], got {self.inside_fraction}")

    def sample_young(self, rng: np.random.Generator) -> float:
        """Young's modulus (Pa) from `stiffness_kpa_range` and `stiffness_distribution`."""
        lo, hi = (float(v) for v in self.stiffness_kpa_range)
        if self.stiffness_distribution == "uniform":
            kpa = rng.uniform(lo, hi)
        else:
            kpa = math.exp(rng.uniform(math.log(lo), math.log(hi)))
        return float(kpa * 1000.0)


@dataclass
class GenerateConfig:
    """Training data for one object type (family x stiffness class), or for several mixed
    (`--mix.families`), resumable and parallel."""

    out: Annotated[Path, OUT_DIR]
    """Dataset folder; created if missing, resumed if it holds a run of the same config."""
    object: ObjectChoiceArgs = field(default_factory=ObjectChoice)
    """The object type and how its objects are drawn (`--shape`, `--stiffness`, `--inside`,
    `--target-vertices`, `--object` ...)."""
    mix: MixConfig = field(default_factory=MixConfig)
    """`--mix.families ...`: many object types in one dataset (replaces --shape/--object,
    --stiffness and --inside); off by default."""
    scale: Scale = "default"
    """Sets pairs x targets when they are not given: default 6 x 5, paper 300 x 10."""
    pairs: Annotated[int | None, COUNT] = None
    """N (initial configuration, manipulation point) pairs; overrides the scale."""
    targets: Annotated[int | None, COUNT] = None
    """G random targets chained from each pair's grasp; overrides the scale."""
    seed: Annotated[int, SEED] = 0
    """Base seed; pair i uses SeedSequence(seed, spawn_key=(i, attempt))."""
    density: Annotated[float, Range(gt=0, le=1e5)] = 100.0
    """kg/m^3 (the original's 100; tissue-like is 1000)."""
    dims: dict[str, float] | None = None
    """Fixed object dimensions (m) instead of sampled ones, e.g. the retraction tissue's
    `--dims width 0.15 length 0.20 thickness 0.015`; None samples them (inside/outside)."""
    displacement_scale: Annotated[float, Range(gt=0, le=100)] = 1.0
    """Multiplies the per-primitive bound m (tests use small moves)."""
    max_displacement: Annotated[tuple[float, float, float] | None, Range(ge=0, le=1)] = None
    """Per-axis bound (m) instead of the primitive's m, e.g. the tissue's 0.12 0.12 0.10."""
    rotation_max_deg: Annotated[float, Range(ge=0, le=180)] = 0.0
    """Largest turn of the tool per trajectory (degrees): each target also turns the tool's
    grasp-time rotation by an angle drawn uniformly from [0, this] about a uniformly random axis,
    and every checkpoint records the tool rotation. The world then runs with
    `--world.full-tool-pose` and at least 6 held vertices. 0: translation only."""
    arm_separation: Annotated[float, Range(ge=0, le=1)] = GRASP_SEPARATION
    """Two arms (`--world.arms 2`): the two manipulation points of a pair lie at least this far
    apart (m, straight-line distance). Ignored with one arm."""
    record_every: Annotated[float, Range(gt=0, le=1e6)] = 0.25
    """Seconds of motion between checkpoints."""
    max_checkpoints: Annotated[int, Range(ge=1, le=1_000_000)] = 15
    """Most checkpoints kept per trajectory, the final (goal) one included."""
    organized_size: Annotated[int, Range(ge=0, le=4096)] = 64
    """Side of the stored organized cloud (area-pooled from the camera's); 0 stores none."""
    material: bool = False
    """Also store, per organized pixel, the rest-state position of the object point it shows:
    the simulator's ground-truth correspondence, which `train-keypoints` uses to teach keypoints
    to stay on the same material point (`--correspondence-weight`)."""
    grasp_free_fraction: Annotated[float, FRACTION] = 0.25
    """Manipulation points lie beyond the fixed end + this fraction of the object's length."""
    grasp_min_normal_z: Annotated[float, Range(ge=-1, le=1)] = 0.5
    """Manipulation points are surface vertices whose outward normal has z above this."""
    grasp_tries: Annotated[int, COUNT] = 30
    """Candidate manipulation points tried (grasp must succeed) before redrawing the object."""
    max_pair_attempts: Annotated[int, COUNT] = 5
    """Redraws of a pair's object after a failure (divergence, no reachable grasp)."""
    max_trajectory_attempts: Annotated[int, COUNT] = 3
    """Redraws of one trajectory's target after a divergence before the pair is redrawn."""
    workers: Annotated[int, THREADS] = 1
    """Local worker processes (1 runs in this process)."""
    ray: str | None = None
    """Ray cluster address ('auto', 'ray://host:port', or 'local' for a new local instance)."""
    max_pool_restarts: Annotated[int, Range(ge=0, le=1_000_000)] = 10
    """How often a broken worker pool is restarted before the run gives up."""
    progress: bool = True
    """Show a tqdm progress bar."""
    world: WorldConfig = field(default_factory=WorldConfig)
    """Simulator settings (physics, camera, robot, move tolerance and hold time)."""

    def resolved(self) -> GenerateConfig:
        """A copy with pairs/targets filled in from the scale and every field validated."""
        n, g = scale_preset(SCALES, self.scale)
        cfg = dataclasses.replace(
            self,
            out=Path(self.out),
            pairs=self.pairs if self.pairs is not None else n,
            targets=self.targets if self.targets is not None else g,
        )
        if cfg.rotation_max_deg > 0:
            cfg = dataclasses.replace(cfg, world=pose_world(cfg.world))
        cfg.validate()
        return cfg

    def validate(self) -> None:
        """Reject bad values with messages that name the option."""
        self.object.validate()
        scale_preset(SCALES, self.scale)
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
        rot = self.rotation_max_deg
        if isinstance(rot, bool) or not (isinstance(rot, (int, float)) and 0.0 <= rot <= 180.0):
            raise ValueError(f"rotation_max_deg: must be in [0, 180] degrees, got {rot!r}")
        if rot > 0 and self.world.arms != 1:
            raise ValueError(
                f"rotation_max_deg: tool rotations are generated for one arm; got --world.arms "
                f"{self.world.arms}"
            )
        sep = self.arm_separation
        if isinstance(sep, bool) or not (isinstance(sep, (int, float)) and 0.0 <= sep <= 1.0):
            raise ValueError(f"arm_separation: must be in [0, 1] m, got {sep!r}")
        k = self.world.scene.sim.grasp_min_vertices
        if rot > 0 and k != _DEFAULT_GRASP_MIN_VERTICES and k < ROTATION_GRASP_MIN_VERTICES:
            raise ValueError(
                f"rotation_max_deg: turning the tool needs at least {ROTATION_GRASP_MIN_VERTICES} "
                f"held vertices, got --world.scene.sim.grasp-min-vertices {k}; leave it at its "
                f"default (raised to {ROTATION_GRASP_MIN_VERTICES}) or give more"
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
        cam.validate()
        if self.world.viewpoints != "fixed" and self.organized_size:
            raise ValueError(
                f"--organized-size: drawn cameras (--world.viewpoints {self.world.viewpoints}) "
                "change the image size per pair, so organized clouds cannot be pooled to one "
                "size; pass --organized-size 0"
            )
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
        self.mix.validate()
        if self.mix.enabled and self.object.obj.object is not None:
            raise ValueError("mix.families: draws the objects itself; drop --object")
        if self.mix.enabled and self.dims is not None:
            raise ValueError("mix.families: draws each object's size; drop --dims")
        family = self.object.family
        if self.dims is not None and family not in FAMILIES:
            raise ValueError(f"dims: {family} has a fixed size; drop --dims")
        # ObjectSpec validates density and the mesh resolution with its own messages.
        ObjectSpec(
            family=family if family in FAMILIES else "box",
            dims=dict(self.dims) if self.dims is not None else _example_dims(family),
            density=self.density,
            target_vertices=self.object.target_vertices,
            fixed=self.object.obj.fixed,
        )
        if self.ray is not None and not str(self.ray).strip():
            raise ValueError("ray: give a cluster address, 'auto' or 'local'")

    @property
    def n_trajectories(self) -> int:
        assert self.pairs is not None and self.targets is not None, "call resolved() first"
        return self.pairs * self.targets


def pose_world(world: WorldConfig) -> WorldConfig:
    """`world` for tool rotations (data with turns, turned evaluation goals): the tool takes the
    PSM's full pose, and the default grasp patch is widened to `ROTATION_GRASP_MIN_VERTICES` so
    that it turns with the tool; a grasp patch set by the user is kept."""
    sim = world.scene.sim
    k = sim.grasp_min_vertices
    if k == _DEFAULT_GRASP_MIN_VERTICES:
        k = ROTATION_GRASP_MIN_VERTICES
    scene = dataclasses.replace(world.scene, sim=dataclasses.replace(sim, grasp_min_vertices=k))
    return dataclasses.replace(world, full_tool_pose=True, scene=scene)


def _example_dims(family: str) -> dict[str, float]:
    return dict(DEFAULT_DIMS.get(family, DEFAULT_DIMS["box"]))


def stored_config(cfg: GenerateConfig) -> dict[str, Any]:
    """`cfg` as a dataset's meta.json keeps it (`config`, and `data_config` from it): the object
    block's fields at the top level (`shape`, `stiffness`, `inside`, `target_vertices`, `obj`),
    the one layout of every dataset folder, whatever code wrote it; `from_dict(GenerateConfig,
    ...)` reads it back."""
    d = to_dict(cfg)
    return {**{k: v for k, v in d.items() if k != "object"}, **d["object"]}


def data_fields(cfg: GenerateConfig) -> dict[str, Any]:
    """The part of a resolved config that determines the data (compared on resume), in the
    stored layout (`stored_config`). The `mix` block is left out while it is off (it then
    changes nothing), and so are the drawn-camera settings with a fixed camera and the second
    camera's with one camera, `rotation_max_deg` while it is 0 and `arm_separation` with one
    arm, so datasets written before they existed resume unchanged."""
    d = stored_config(cfg)
    if not cfg.rotation_max_deg:
        d.pop("rotation_max_deg", None)
    if cfg.world.arms == 1:
        d.pop("arm_separation", None)
    world = d.get("world", {})
    if cfg.world.viewpoints == "fixed":  # the configured camera: the envelope changes nothing
        for k in ("viewpoints", "envelope", "viewpoint_seed"):
            world.pop(k, None)
    if cfg.world.scene.cameras == 1:  # one camera: the second's settings change nothing
        for k in ("cameras", "camera2"):
            world.get("scene", {}).pop(k, None)
    return {
        k: v
        for k, v in d.items()
        if k not in RUNTIME_FIELDS and not (k == "mix" and not cfg.mix.enabled)
    }


def config_differences(old: dict[str, Any], new: dict[str, Any], prefix: str = "") -> list[str]:
    """Human-readable 'field: old -> new' lines between two (nested) config dicts.

    A field the old config did not have yet and the new one leaves at None or False (how new
    options arrive: off, i.e. the old behaviour) is not a difference, nor is a field that was
    off in the old config and no longer exists, so datasets outlive added and removed options.
    """
    out = []
    for k in sorted(set(old) | set(new)):
        a, b = old.get(k, "<absent>"), new.get(k, "<absent>")
        if (a == "<absent>" and _is_off(b)) or (b == "<absent>" and _is_off(a)):
            continue  # an option added since, or removed since, left off
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: {a!r} -> {b!r}")
    return out


_SECOND_ARM_WORLD_KEYS = ("arms", "robot2", "arm_clearance", "jaw_radius")


def resume_differences(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """`config_differences` between a folder's stored `data_config` and this run's, where the
    second arm's world settings count only when either side has two arms: with one arm they
    change nothing, so folders written before the second arm existed resume."""

    def one_arm(d: dict[str, Any]) -> dict[str, Any]:
        world = d.get("world")
        if not isinstance(world, dict) or world.get("arms", 1) != 1:
            return d
        kept = {k: v for k, v in world.items() if k not in _SECOND_ARM_WORLD_KEYS}
        return {**d, "world": kept}

    if one_arm(old) is not old and one_arm(new) is not new:
        return config_differences(one_arm(old), one_arm(new))
    return config_differences(old, new)


def _is_off(value: Any) -> bool:
    """None, False, or a group of options that are all off (a new nested option group)."""
    if isinstance(value, dict):
        return all(_is_off(v) for v in value.values())
    return value is None or value is False


def displacement_bound(params: ObjectSpec, cfg: GenerateConfig) -> np.ndarray:
    """Per-axis bound m (metres) of the target offsets for this object (docs/design.md 6)."""
    if cfg.max_displacement is not None:
        m = np.asarray(cfg.max_displacement, dtype=float)
    else:
        m = np.full(3, target_offset_range(params))
    return m * cfg.displacement_scale


@dataclass
class ShowConfig:
    """Plot a few pairs of a generated dataset and a histogram of label magnitudes."""

    path: Annotated[Path, tyro.conf.Positional]
    """Dataset folder written by `deformernet generate`."""
    out: Annotated[Path, OUT_FILE] = Path("data_show.png")
    """PNG to write."""
    pairs: Annotated[int, COUNT] = 4
    """How many pairs to draw."""
    seed: Annotated[int, SEED] = 0
    """Which pairs: a seeded random choice."""
