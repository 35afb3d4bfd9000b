"""`--view rerun`: watch servo episodes in 3D with Rerun, live or as an `.rrd` recording.

`StepViewer` is the servo loop's observer (`ShapeServo(..., observer=viewer)`): `start(goal)` at
every episode, `step(i, cloud, action, tool, chamfer)` at every observation, `close()` once at
the end. It logs, on the timelines `frame` (every observation of the command), `episode` and
`step`:

* `world/goal` the goal cloud (red), `world/current` the observed cloud (blue),
* `world/tool` and `world/tool_path` the tool tip and its path in the episode,
* `world/action` the displacement that led to this observation, as an arrow,
* `chamfer_mm` the symmetric Chamfer distance to the goal (mm) over time.

Commands take the two options of `ViewOptions` (`--view rerun`, `--view-out run.rrd`; without
`--view-out` a viewer is spawned). rerun-sdk is imported only when `--view rerun` is given:
`pip install 'deformernet[view]'`. Open a recording later with `rerun run.rrd`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np

from deformernet.config import OUT_FILE

GOAL_RGB = (230, 40, 40)
CURRENT_RGB = (40, 130, 230)
TOOL_RGB = (250, 190, 0)
ENTITIES = ("world/goal", "world/current", "world/tool", "world/tool_path", "world/action")


@dataclass
class ViewOptions:
    """The live-view block shared by `servo`, `demo`, `evaluate generalization`, `retract`."""

    view: Literal["none", "rerun"] = "none"
    """rerun: log every servo step to Rerun (3D clouds, goal in red, tool path, action arrow,
    Chamfer over time); needs `pip install 'deformernet[view]'`."""
    view_out: Annotated[Path | None, OUT_FILE] = None
    """With --view rerun: save the recording to this .rrd file instead of spawning a viewer."""


class StepViewer:
    """Logs servo steps to one Rerun recording (an .rrd file, or a spawned live viewer)."""

    def __init__(
        self, out: Path | None = None, name: str = "servo", scalar: str = "chamfer_mm"
    ) -> None:
        from deformernet.robots.cameras import require_extra

        rr = require_extra("rerun", "view")
        self.rr = rr
        self.scalar = scalar
        """The entity each step's number is logged under (the servo loop's Chamfer in mm)."""
        self.out = None if out is None else Path(out)
        self.rec = rr.RecordingStream(application_id=f"deformernet_{name}")
        if self.out is not None:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            self.rec.save(str(self.out))
        else:
            self.rec.spawn()
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.episode = -1
        self.frame = 0
        self.path: list[np.ndarray] = []
        """This episode's tool positions, one (arms, 3) array per step."""
        self.closed = False

    def _time(self, step: int) -> None:
        self.rec.set_time("frame", sequence=self.frame)
        self.rec.set_time("episode", sequence=self.episode)
        self.rec.set_time("step", sequence=step)

    def start(self, goal: np.ndarray) -> None:
        rr = self.rr
        self.episode += 1
        self.path = []
        self._time(0)
        self.rec.log("world/goal", rr.Points3D(np.asarray(goal), colors=GOAL_RGB, radii=0.0015))
        self.rec.log("world/action", rr.Clear(recursive=False))

    def step(
        self,
        i: int,
        cloud: np.ndarray,
        action: np.ndarray | None,
        tool: np.ndarray,
        chamfer: float,
    ) -> None:
        rr = self.rr
        if self.episode < 0:
            raise RuntimeError("StepViewer: step() before start(goal)")
        self._time(int(i))
        tools = np.asarray(tool, dtype=np.float64).reshape(-1, 3)  # one row per arm
        self.path.append(tools)
        self.rec.log(
            "world/current", rr.Points3D(np.asarray(cloud), colors=CURRENT_RGB, radii=0.0015)
        )
        self.rec.log("world/tool", rr.Points3D(tools, colors=TOOL_RGB, radii=0.004))
        if len(self.path) > 1:
            strips = list(np.stack(self.path, axis=1))  # each arm's path
            self.rec.log("world/tool_path", rr.LineStrips3D(strips, colors=TOOL_RGB))
        if action is not None:
            a = np.asarray(action, dtype=np.float64).reshape(tools.shape)
            origin = self.path[-2] if len(self.path) > 1 else tools - a
            self.rec.log(
                "world/action", rr.Arrows3D(origins=origin, vectors=a, colors=(30, 200, 90))
            )
        self.rec.log(self.scalar, rr.Scalars(float(chamfer)))
        self.frame += 1

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self.rec.flush()
        self.rec.disconnect()


def check_view_options(opts: Any) -> None:
    """Fail early, with one line, on --view/--view-out values that cannot work."""
    view, out = getattr(opts, "view", "none"), getattr(opts, "view_out", None)
    if view not in ("none", "rerun"):
        raise ValueError(f"view: unknown {view!r}; choose none or rerun")
    if view == "none" and out is not None:
        raise ValueError("view_out: --view-out needs --view rerun")
    if out is not None and Path(out).suffix.lower() != ".rrd":
        raise ValueError(f"view_out: {out} must end in .rrd")


def make_viewer(opts: Any, name: str, scalar: str = "chamfer_mm") -> StepViewer | None:
    """The viewer a command's `ViewOptions` ask for (None for --view none); `scalar` names the
    number logged at each step."""
    check_view_options(opts)
    if opts.view == "none":
        return None
    return StepViewer(opts.view_out, name, scalar)


def read_recording(path: Path) -> dict[str, dict[str, Any]]:
    """What a recording holds, with Rerun's own reader: entity -> {rows, steps, frames,
    columns, sizes (points, strips or arrows per row), scalars}."""
    from deformernet.robots.cameras import require_extra

    chunk = require_extra("rerun.chunk", "view")
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no such recording")
    out: dict[str, dict[str, Any]] = {}
    for ch in chunk.RrdReader(p).stream():
        entry = out.setdefault(
            ch.entity_path, {"rows": 0, "steps": [], "frames": [], "columns": set()}
        )
        batch = ch.to_record_batch()
        entry["rows"] += ch.num_rows
        entry["columns"].update(batch.schema.names)
        for timeline, key in (("step", "steps"), ("frame", "frames")):
            if timeline in batch.schema.names:
                entry[key].extend(int(v) for v in batch.column(timeline).cast("int64").to_pylist())
        for column in ("Points3D:positions", "LineStrips3D:strips", "Arrows3D:vectors"):
            if column in batch.schema.names:  # how many points, strips or arrows each row logs
                sizes = [len(v) if v else 0 for v in batch.column(column).to_pylist()]
                entry.setdefault("sizes", []).extend(sizes)
        if "Scalars:scalars" in batch.schema.names:
            vals = batch.column("Scalars:scalars").to_pylist()
            entry.setdefault("scalars", []).extend(float(v[0]) for v in vals if v)
    return out


__all__ = [
    "ENTITIES",
    "StepViewer",
    "ViewOptions",
    "check_view_options",
    "make_viewer",
    "read_recording",
]
