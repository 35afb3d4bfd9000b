"""`deformernet calibrate`: the camera-to-robot transform from tool-tip pairs and the table
plane, written as a calibration JSON."""

from __future__ import annotations

import numpy as np

from deformernet.config import parse_command
from deformernet.robots.calibration import CalibrateConfig, run_calibrate


def main(argv: list[str] | None = None) -> None:
    cfg = parse_command(CalibrateConfig, argv, "calibrate")
    cal = run_calibrate(cfg)
    r = cal.residual_mm
    print(
        f"camera_to_robot from {cal.pairs} pairs: residual mean {r['mean']:.2f} mm, "
        f"max {r['max']:.2f} mm, rms {r['rms']:.2f} mm"
    )
    if cal.table_plane is not None:
        print(f"table plane (robot frame): {np.round(cal.table_plane, 5).tolist()}")
    print(f"wrote {cfg.out}")
