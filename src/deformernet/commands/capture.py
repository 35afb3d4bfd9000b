"""`deformernet capture`: one scene cloud from a Kinect, a RealSense or a recording (a goal or
a table)."""

from __future__ import annotations

from deformernet.config import parse_command
from deformernet.robots.cameras import CaptureConfig, capture


def main(argv: list[str] | None = None) -> None:
    cfg = parse_command(CaptureConfig, argv, "capture")
    cloud = capture(cfg)
    frame = "robot" if cfg.calibration is not None else "camera"
    print(f"wrote {cfg.out}: {len(cloud)} points ({frame} frame)")
