"""`deformernet retract` (one plane, with a video) and `deformernet evaluate retraction` (many
random planes, results.json): surgical retraction of a tissue layer over a kidney
(docs/design.md 6).

Policies: `model` (a DeformerNet tissue checkpoint: `--checkpoint`, else the shipped
`assets/tissue/`), `oracle` (scripted: moves the tool towards the grasped point's position in the
inferred goal) and `normal` (scripted: along the plane normal, tilted up).
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np

from deformernet.config import (
    COUNT,
    OUT_DIR,
    OUT_FILE,
    SEED,
    TARGET_VERTICES,
    Range,
    atomic_write_text,
    save_resolved_config,
)
from deformernet.control.retraction import (
    PLANE_FAMILIES,
    GoalPointOracle,
    Plane,
    PlaneNormalPolicy,
    Retraction,
    RetractionConfig,
    RetractionResult,
    check_plane,
    sample_plane,
)
from deformernet.evaluation.runner import EvaluationRun, write_results_json
from deformernet.evaluation.view import ViewOptions, check_view_options, make_viewer
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.objects import ASSETS
from deformernet.sim.retraction_scene import (
    kidney_exposure,
    pinned_positions,
    plane_overlay,
    retraction_grasp_point,
    retraction_world_config,
    tissue_center,
    tissue_params,
)
from deformernet.sim.world import SimulationDiverged, SimWorld, WorldConfig

TISSUE_MODEL_DIR = ASSETS / "tissue"
"""Where the shipped tissue model lives (model.safetensors + config.json)."""

MAKE_TISSUE_MODEL = (
    "deformernet generate --shape box --stiffness 5 --density 1000 "
    "--dims width 0.15 length 0.20 thickness 0.015 --max-displacement 0.12 0.12 0.10 "
    "--world.scene-builder deformernet.sim.retraction_scene:build_retraction_scene "
    "--scale paper --workers 2 --out data/tissue\n"
    "deformernet train --data data/tissue --out runs/tissue\n"
    "cp -r runs/tissue/best src/deformernet/assets/tissue"
)

PolicyName = Literal["model", "oracle", "normal"]


def resolve_tissue_checkpoint(checkpoint: Path | None) -> Path:
    """`--checkpoint` when given (anything `resolve_pretrained` takes), else the shipped tissue
    model; says how to make one if absent."""
    if checkpoint is not None:
        from deformernet.models.checkpoint import resolve_pretrained

        return resolve_pretrained(checkpoint, "models")
    if (TISSUE_MODEL_DIR / "model.safetensors").is_file():
        return TISSUE_MODEL_DIR
    raise FileNotFoundError(
        f"no tissue model ships at {TISSUE_MODEL_DIR} yet. Make one with\n{MAKE_TISSUE_MODEL}\n"
        "or pass --checkpoint RUN/best, or use the scripted --policy oracle"
    )


def _load_model(checkpoint: Path | None) -> Any:
    from deformernet.models.policy import load_policy

    return load_policy(resolve_tissue_checkpoint(checkpoint))


def _make_policy(name: str, model: Any, robot: SimRobot, point: np.ndarray, plane: Plane) -> Any:
    if name == "model":
        return model
    if name == "oracle":
        return GoalPointOracle(robot, point)
    if name == "normal":
        return PlaneNormalPolicy(plane)
    raise ValueError(f"policy: unknown {name!r}; choose model, oracle or normal")


def _rest_world(world_cfg: WorldConfig, young: float, target_vertices: int) -> SimWorld:
    if world_cfg.scene_builder is None:
        raise ValueError("world.scene_builder: retraction needs the retraction scene builder")
    world = SimWorld(world_cfg)
    world.reset(tissue_params(young, target_vertices), seed=0)
    return world


# ----------------------------------------------------------------------------------------------
# deformernet retract
# ----------------------------------------------------------------------------------------------


@dataclass
class RetractConfig(ViewOptions):
    """Retract the tissue past one plane and record it as a GIF or MP4 (plane drawn in)."""

    plane: str = "0 1 0 -0.02"
    """'nx ny nz d' in the world frame (m): the goal side is n.x + d > 0 (any normal length)."""
    out: Annotated[Path, OUT_FILE] = Path("retraction.gif")
    """Video (.gif or .mp4); a JSON summary is written next to it."""
    policy: PolicyName = "model"
    """model (DeformerNet), oracle or normal (scripted)."""
    checkpoint: Path | None = None
    """Tissue model folder; default: the shipped src/deformernet/assets/tissue/."""
    young: Annotated[float, Range(gt=0, le=1e9)] = 5000.0
    """Tissue Young's modulus (Pa)."""
    target_vertices: Annotated[int, TARGET_VERTICES] = 500
    fps: Annotated[float, Range(gt=0, le=1000)] = 4.0
    scale: Annotated[int, Range(ge=1, le=16)] = 2
    """Video frames are the 256 x 256 camera image enlarged this many times."""
    retraction: RetractionConfig = field(default_factory=RetractionConfig)
    world: WorldConfig = field(default_factory=retraction_world_config)


def caption_frame(frame: np.ndarray, text: str, scale: int) -> np.ndarray:
    """`frame` scaled up `scale` times with `text` on a black band along its top."""
    from PIL import Image, ImageDraw

    img = Image.fromarray(np.repeat(np.repeat(frame, scale, 0), scale, 1))
    draw = ImageDraw.Draw(img)
    draw.rectangle((0, 0, img.width, 14 * scale // 2 + 6), fill=(0, 0, 0))
    draw.text((4, 3), text, fill=(255, 255, 255))
    return np.asarray(img)


class _FilmingCamera(SimCamera):
    """The sim camera, also saving a plane-overlay frame at every observation the loop makes."""

    def __init__(self, world: SimWorld, plane: Plane, scale: int) -> None:
        super().__init__(world)
        self.plane = plane
        self.scale = scale
        self.frames: list[np.ndarray] = []

    def object_cloud(self) -> np.ndarray:
        raw = super().object_cloud()
        frac = float(np.mean(self.plane.signed_distance(raw) > 0))
        text = f"obs {len(self.frames)}: {100 * frac:.1f}% beyond plane (blue); red: wrong side"
        self.frames.append(
            caption_frame(plane_overlay(self.world, self.plane.n, self.plane.d), text, self.scale)
        )
        return raw


def write_video(frames: list[np.ndarray], path: Path, fps: float) -> Path:
    """GIF (imageio + pillow) or MP4 (needs imageio-ffmpeg)."""
    import imageio.v3 as iio

    if not frames:
        raise ValueError("video: no frames to write")
    path.parent.mkdir(parents=True, exist_ok=True)
    suffix = path.suffix.lower()
    if suffix == ".gif":
        iio.imwrite(path, np.stack(frames), duration=1000.0 / fps, loop=0)
    elif suffix == ".mp4":
        try:
            iio.imwrite(path, np.stack(frames), fps=fps, codec="libx264")
        except Exception as exc:  # the ffmpeg plugin is optional
            raise RuntimeError(
                f"out: cannot write MP4 {path} ({exc}); `pip install imageio-ffmpeg` or use .gif"
            ) from exc
    else:
        raise ValueError(f"out: {path} must end in .gif or .mp4")
    return path


def retract(cfg: RetractConfig, policy: Any | None = None) -> dict[str, Any]:
    """Run one retraction in the simulator, write the video and a JSON summary."""
    if cfg.out.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"out: {cfg.out} must end in .gif or .mp4")
    plane = Plane.from_coefficients(cfg.plane)
    check_view_options(cfg)
    model = _load_model(cfg.checkpoint) if cfg.policy == "model" and policy is None else policy
    world = _rest_world(cfg.world, cfg.young, cfg.target_vertices)
    viewer = None
    try:
        viewer = make_viewer(cfg, "retract")
        plane = check_plane(
            plane, cfg.retraction.workspace, cfg.retraction.offset, pinned_positions(world)
        )
        exposure0 = kidney_exposure(world)
        point = retraction_grasp_point(world, plane.n, plane.d)
        world.grasp(point)
        robot = SimRobot(world)
        camera = _FilmingCamera(world, plane, cfg.scale)
        pol = _make_policy(cfg.policy, model, robot, point, plane)
        res = Retraction(pol, robot, camera, cfg.retraction, observer=viewer).run(
            plane, fixed_points=pinned_positions(world)
        )
        summary = _episode(res, point, exposure0, kidney_exposure(world))
        frames = camera.frames
    finally:
        world.close()
        if viewer is not None:
            viewer.close()
    write_video(frames + frames[-1:] * 3, cfg.out, cfg.fps)
    summary["video"] = str(cfg.out)
    atomic_write_text(cfg.out.with_suffix(".json"), json.dumps(summary, indent=2) + "\n")
    save_resolved_config(cfg.out.parent, cfg)
    return summary


def _episode(
    res: RetractionResult, point: np.ndarray, exposure0: float, exposure1: float
) -> dict[str, Any]:
    s = res.summary()
    s.update(
        manipulation_point=np.asarray(point).tolist(),
        initial_kidney_exposure=exposure0,
        kidney_exposure=exposure1,
    )
    return s


# ----------------------------------------------------------------------------------------------
# deformernet evaluate retraction
# ----------------------------------------------------------------------------------------------


@dataclass
class EvaluateRetractionConfig:
    """Retract past random planes of the original's three families; writes results.json."""

    planes: Annotated[int, COUNT] = 3
    """How many planes (the paper: 100); plane i uses family i mod len(families)."""
    out: Annotated[Path, OUT_DIR] = Path("eval_retraction")
    policy: PolicyName = "model"
    """model (DeformerNet), oracle or normal (scripted)."""
    checkpoint: Path | None = None
    """Tissue model folder; default: the shipped src/deformernet/assets/tissue/."""
    families: tuple[str, ...] = tuple(PLANE_FAMILIES)
    """Plane families: y = [0,1,0], x+y = [1,1,0], -x+y = [-1,1,0] (normalised)."""
    seed: Annotated[int, SEED] = 0
    """Plane i is drawn from SeedSequence(seed, spawn_key=(i,))."""
    young: Annotated[float, Range(gt=0, le=1e9)] = 5000.0
    """Tissue Young's modulus (Pa)."""
    target_vertices: Annotated[int, TARGET_VERTICES] = 500
    progress: bool = True
    """A progress bar over the planes, with a line per plane."""
    retraction: RetractionConfig = field(default_factory=RetractionConfig)
    world: WorldConfig = field(default_factory=retraction_world_config)

    def validate(self) -> None:
        if self.planes < 1:
            raise ValueError(f"planes: must be >= 1, got {self.planes}")
        bad = [f for f in self.families if f not in PLANE_FAMILIES]
        if bad or not self.families:
            raise ValueError(
                f"families: unknown {bad or 'none given'}; choose from {', '.join(PLANE_FAMILIES)}"
            )


def evaluate_retraction(cfg: EvaluateRetractionConfig, policy: Any | None = None) -> dict:
    """Run every plane from the same settled tissue; returns (and writes) the results."""
    cfg.validate()
    model = _load_model(cfg.checkpoint) if cfg.policy == "model" and policy is None else policy
    plan = [str(i) for i in range(cfg.planes)]
    with EvaluationRun(
        "evaluate retraction",
        cfg,
        cfg.out,
        plan,
        progress=cfg.progress,
        desc="planes",
        unit="plane",
    ) as run:
        world = run.closing(_rest_world(cfg.world, cfg.young, cfg.target_vertices))
        rest = world.get_state()
        centre = tissue_center(world)
        pinned = pinned_positions(world)
        exposure0 = kidney_exposure(world)
        for i in range(cfg.planes):
            if run.done(str(i)):
                continue
            rng = np.random.default_rng(np.random.SeedSequence(cfg.seed, spawn_key=(i,)))
            family = cfg.families[i % len(cfg.families)]
            plane = check_plane(
                sample_plane(family, rng, centre),
                cfg.retraction.workspace,
                cfg.retraction.offset,
                pinned,
            )
            world.set_state(rest)
            t0 = time.perf_counter()
            point = retraction_grasp_point(world, plane.n, plane.d)
            world.grasp(point)
            robot = SimRobot(world)
            pol = _make_policy(cfg.policy, model, robot, point, plane)
            rcfg = copy.deepcopy(cfg.retraction)
            try:
                res = Retraction(pol, robot, SimCamera(world), rcfg).run(plane, pinned)
                ep = _episode(res, point, exposure0, kidney_exposure(world))
            except SimulationDiverged as exc:
                ep = {
                    "plane": plane.coefficients(),
                    "success": False,
                    "rounds": None,
                    "fraction_beyond": None,
                    "seconds": time.perf_counter() - t0,
                    "stop_reason": f"diverged: {exc}",
                    "manipulation_point": point.tolist(),
                }
            ep.update(index=i, family=family)
            ep["seconds"] = time.perf_counter() - t0
            run.add(str(i), ep)
            coeffs = np.round(plane.coefficients(), 4).tolist()
            run.note(
                f"plane {i + 1}/{cfg.planes} [{family}] {coeffs}: "
                f"{'success' if ep['success'] else 'failure'}, rounds {ep['rounds']}, "
                f"beyond {ep['fraction_beyond']}, {ep['seconds']:.1f} s"
            )
    results = run.results(
        {
            **summarise(run.rows),
            "policy": cfg.policy,
            "checkpoint": None
            if cfg.policy != "model"
            else str(cfg.checkpoint or TISSUE_MODEL_DIR),
            "tissue_centre": centre.tolist(),
            "initial_kidney_exposure": exposure0,
            "metric_notes": {
                "fraction_beyond": "share of the 1024-point FPS'd camera cloud on the goal side "
                "(n.x + d > 0) of the un-offset plane at the end",
                "kidney_exposure": "kidney pixels the camera sees with the tissue (tool hidden) "
                "/ kidney pixels it sees with the tissue hidden too",
                "rounds": "goals inferred (offset 3 cm, +2 cm each); 0 = already past the plane",
                "seconds": "wall-clock per plane, grasp to end, on this machine",
            },
        }
    )
    write_results_json(cfg.out, results)
    return results


def summarise(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """Success rate, fraction beyond on failures, exposure and time over the episodes."""
    n = len(episodes)
    ok = [e for e in episodes if e["success"]]
    failed = [e for e in episodes if not e["success"] and e.get("fraction_beyond") is not None]
    exp = [e["kidney_exposure"] for e in episodes if e.get("kidney_exposure") is not None]
    by_family: dict[str, dict[str, float]] = {}
    for fam in sorted({e.get("family", "") for e in episodes}):
        es = [e for e in episodes if e.get("family", "") == fam]
        by_family[fam] = {
            "planes": len(es),
            "success_rate": float(np.mean([e["success"] for e in es])),
        }
    return {
        "planes": n,
        "success_rate": len(ok) / n if n else 0.0,
        "mean_fraction_beyond_on_failures": float(np.mean([e["fraction_beyond"] for e in failed]))
        if failed
        else None,
        "mean_kidney_exposure": float(np.mean(exp)) if exp else None,
        "mean_rounds_on_success": float(np.mean([e["rounds"] for e in ok])) if ok else None,
        "mean_seconds_per_plane": float(np.mean([e["seconds"] for e in episodes])) if n else None,
        "by_family": by_family,
    }
