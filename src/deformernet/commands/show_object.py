"""`deformernet show-object`: a picture of an object as the camera sees it (RGB, depth, cloud)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated

import numpy as np

from deformernet.config import (
    OUT_DIR,
    SEED,
    Range,
    check_output_dir,
    parse_command,
    save_json,
    save_resolved_config,
)
from deformernet.sim.objects import ObjectChoice, ObjectChoiceArgs
from deformernet.sim.world import SimWorld, WorldConfig


@dataclass
class ShowObjectConfig:
    """Render one sampled object: RGB view, depth image and the extracted object cloud."""

    object: ObjectChoiceArgs = field(default_factory=ObjectChoice)
    """The object to show (`--object`: a family such as ellipsoid, capsule, blob, or a mesh file
    instead of the `--shape` primitive)."""
    out: Annotated[Path, OUT_DIR] = Path("show_object_out")
    seed: Annotated[int, SEED] = 0
    lift: Annotated[float, Range(ge=0, le=1)] = 0.06
    """Grasp the free part and lift it by this much (m) before the picture; 0 for at rest."""
    world: WorldConfig = field(default_factory=WorldConfig)


def show_object(cfg: ShowObjectConfig) -> Path:
    """Write `object.png` (and the object's parameters) into `cfg.out`; returns the PNG path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg.object.validate()
    if cfg.lift < 0:
        raise ValueError(f"lift: must be >= 0 m, got {cfg.lift}")
    check_output_dir(cfg.out)
    rng = np.random.default_rng(cfg.seed)
    params = cfg.object.sample(rng)
    world = SimWorld(cfg.world)
    world.reset(params, seed=cfg.seed)
    if cfg.lift > 0:
        world.grasp(world.sample_manipulation_point(rng))
        world.move_tool(np.array([0.0, 0.3 * cfg.lift, cfg.lift]))
    obs = world.observe()
    rgb = world.render_rgb()
    depth = world.camera.capture(world.data).depth
    world.close()

    cfg.out.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(13, 4.2))
    ax = fig.add_subplot(1, 3, 1)
    ax.imshow(rgb)
    ax.set_title("camera RGB")
    ax.axis("off")
    ax = fig.add_subplot(1, 3, 2)
    d = np.where(depth > 5.0, np.nan, depth)
    im = ax.imshow(d, cmap="viridis")
    ax.contour(obs.mask, levels=[0.5], colors="r", linewidths=0.6)
    fig.colorbar(im, ax=ax, fraction=0.046, label="depth (m)")
    ax.set_title("depth (red: object mask)")
    ax.axis("off")
    ax = fig.add_subplot(1, 3, 3, projection="3d")
    c = obs.cloud
    ax.scatter(c[:, 0], c[:, 1], c[:, 2], s=2, c=c[:, 2], cmap="copper")
    if world.grasp_point is not None:
        t = obs.tool_position
        ax.scatter([t[0]], [t[1]], [t[2]], s=40, c="b", marker="x", label="tool tip")
        ax.legend(loc="upper left")
    ax.set_title(f"object cloud ({len(c)} pts, FPS)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    span = (c.max(0) - c.min(0)).max() / 2
    mid = (c.max(0) + c.min(0)) / 2
    ax.set_xlim(mid[0] - span, mid[0] + span)
    ax.set_ylim(mid[1] - span, mid[1] + span)
    ax.set_zlim(max(0.0, mid[2] - span), mid[2] + span)
    if params.dims:
        dims = ", ".join(f"{k} {v * 100:.1f} cm" for k, v in params.dims.items())
    else:
        v = world.scene.mesh.vertices
        ext = np.ptp(v, axis=0) * 100
        dims = f"{ext[0]:.1f} x {ext[1]:.1f} x {ext[2]:.1f} cm, {len(v)} vertices"
    where = {True: "inside the training range", False: "outside the training range"}.get(
        params.inside, "fixed size"
    )
    fig.suptitle(f"{params.label} ({where}): {dims}; E = {params.young / 1000:.2f} kPa")
    fig.tight_layout()
    png = cfg.out / "object.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    save_json(cfg.out / "object_params.json", params)
    save_resolved_config(cfg.out, cfg)
    return png


def main(argv: list[str] | None = None) -> None:
    cfg = parse_command(ShowObjectConfig, argv, "show-object")
    png = show_object(cfg)
    print(f"wrote {png}")
