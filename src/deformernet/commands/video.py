"""`deformernet servo-video`: a GIF/MP4 of one servo episode, the goal cloud drawn in red over the
camera view, like the paper's figures."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np

from deformernet.config import (
    OUT_FILE,
    SEED,
    Range,
    check_output_file,
    parse_command,
    save_json,
    save_resolved_config,
)
from deformernet.control.config import GraspArgs, GraspChoice
from deformernet.control.servo import EpisodeRecord, ServoConfig, ShapeServo, policy_arms
from deformernet.evaluation.episodes import (
    goal_episodes,
    pair_method_for,
    resolve_pair_method,
    two_arm_goal_episodes,
)
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim.objects import ObjectChoice, ObjectChoiceArgs
from deformernet.sim.world import SimWorld, WorldConfig


@dataclass
class ServoVideoConfig:
    """Record one closed-loop episode on an unseen goal as an animation."""

    object: ObjectChoiceArgs = field(default_factory=ObjectChoice)
    """The object type whose model servoes; `--object`: another family or a mesh file to servo
    with the `--shape` model."""
    checkpoint: Path | None = None
    """Model folder or `shipped:NAME`; default: the shipped model for the object type. A two-arm
    model (`shipped:generalist_two_arm`) servoes a two-arm goal with both arms."""
    grasp: GraspArgs = field(default_factory=GraspChoice)
    """Where the tool grasps (`--mp-method`, default auto: chosen from the clouds, never the
    oracle); with a two-arm model the pair is chosen together (auto) or is the goal's (oracle)."""
    out: Annotated[Path, OUT_FILE] = Path("servo.gif")
    """.gif or .mp4"""
    seed: Annotated[int, SEED] = 7
    fps: Annotated[float, Range(gt=0, le=1000)] = 2.0
    servo: ServoConfig = field(default_factory=ServoConfig)
    world: WorldConfig = field(default_factory=WorldConfig)


def overlay_frame(rgb: np.ndarray, goal_uv: np.ndarray, text: str) -> np.ndarray:
    """The camera image with goal points in red and a caption, as an RGB array."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = rgb.shape[:2]
    fig = plt.figure(figsize=(w / 50, h / 50 + 0.5), dpi=100)
    ax = fig.add_axes((0, 0, 1, h / (h + 25)))
    ax.imshow(rgb)
    ok = np.isfinite(goal_uv).all(axis=1)
    ax.scatter(goal_uv[ok, 0], goal_uv[ok, 1], s=1.5, c="red", alpha=0.7, linewidths=0)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.axis("off")
    fig.text(0.02, 0.985, text, va="top", fontsize=9)
    fig.canvas.draw()
    frame = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    plt.close(fig)
    return frame


def record_episode(
    world: SimWorld, servo: ShapeServo, goal_cloud: np.ndarray
) -> tuple[EpisodeRecord, list[np.ndarray]]:
    frames: list[np.ndarray] = []

    def grab(rec: EpisodeRecord) -> None:
        text = (
            f"step {len(rec.chamfer_mm) - 1}: chamfer {rec.chamfer_mm[-1]:.1f} mm "
            f"(paper {rec.chamfer_paper[-1]:.3f})  red: goal"
        )
        frames.append(overlay_frame(world.render_rgb(), world.project_to_image(goal_cloud), text))

    rec = servo.run(goal_cloud, on_observation=grab)
    return rec, frames


ANIMATION_SUFFIXES = (".gif", ".mp4")


def check_animation_path(path: Path, option: str = "--out") -> Path:
    """Refuse, before any work, an animation path that cannot be written: wrong suffix, an
    unwritable folder, or .mp4 without the ffmpeg binary that `imageio-ffmpeg` ships."""
    check_output_file(path, option, ANIMATION_SUFFIXES)
    if path.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg

            imageio_ffmpeg.get_ffmpeg_exe()
        except (ImportError, RuntimeError) as exc:
            raise ValueError(
                f"{option}: {path}: writing .mp4 needs ffmpeg (`pip install imageio-ffmpeg==0.8.1`"
                f" ships one) and none was found ({exc}); or write a .gif"
            ) from exc
    return path


def write_animation(frames: list[np.ndarray], path: Path, fps: float) -> Path:
    import imageio.v3 as iio

    check_animation_path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".gif":
        iio.imwrite(path, np.stack(frames), duration=1000.0 / fps, loop=0)
    else:  # H.264 needs even sides: pad instead of imageio's resize to 16-pixel blocks
        iio.imwrite(
            path,
            np.stack(frames),
            plugin="FFMPEG",
            fps=fps,
            codec="libx264",
            pixelformat="yuv420p",
            macro_block_size=1,
            output_params=["-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2"],
        )
    return path


def _episodes(cfg: ServoVideoConfig, world: SimWorld, two: bool) -> tuple[Iterator, str]:
    """The episode to record and what chose its grasp: `--mp-method` for one arm (auto: the
    shipped models, from the clouds), for two arms the pair chosen together
    (`DEFAULT_PAIR_METHOD`) or with `oracle` the goal's own pair."""
    o = cfg.object
    args = (world, o.shape, o.stiffness, o.inside, 1, 1, cfg.seed, o.target_vertices)
    if two:
        pair = pair_method_for(cfg.grasp.mp_method)
        selector = resolve_pair_method(pair)
        return two_arm_goal_episodes(*args, pair_selector=selector, objects=o.obj), pair
    from deformernet.control.manipulation_point import resolve_grasp  # torch: lazy

    selector, method, _ = resolve_grasp(
        cfg.grasp, o.shape, o.stiffness, cfg.seed, generic=o.obj.object is not None
    )
    return goal_episodes(*args, mp_selector=selector, objects=o.obj), method


def servo_video(cfg: ServoVideoConfig, policy: object | None = None) -> dict:
    cfg.object.validate()
    check_animation_path(cfg.out)
    if policy is None:
        from deformernet.models.policy import load_policy
        from deformernet.models.zoo import resolve_checkpoint

        policy = load_policy(
            resolve_checkpoint(cfg.checkpoint, cfg.object.shape, cfg.object.stiffness)
        )
    two = policy_arms(policy) == 2
    world = SimWorld(dataclasses.replace(cfg.world, arms=2) if two else cfg.world)
    episodes, method = _episodes(cfg, world, two)
    ep = next(episodes)
    servo = ShapeServo(policy, SimRobot(world), SimCamera(world), cfg.servo)
    rec, frames = record_episode(world, servo, ep.goal_cloud)
    world.close()
    write_animation(frames + frames[-1:] * 2, cfg.out, cfg.fps)
    summary = {**rec.summary(), "arms": 2 if two else 1, "mp_method": method}
    save_json(cfg.out.with_suffix(".json"), summary)
    save_resolved_config(cfg.out.parent, cfg)
    return summary


def main(argv: list[str] | None = None) -> None:
    cfg = parse_command(ServoVideoConfig, argv, "servo-video")
    s = servo_video(cfg)
    print(
        f"wrote {cfg.out}: chamfer_mm {s['initial_chamfer_mm']:.2f} -> {s['final_chamfer_mm']:.2f} "
        f"in {s['steps']} steps ({s['stop_reason']})"
    )
