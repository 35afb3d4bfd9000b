"""The scripts in examples/ run as a user would run them, with small sizes (one goal, few steps)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def run_example(name: str, *args: str, cwd: Path) -> str:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env.setdefault("PYOPENGL_PLATFORM", "egl")
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    done = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        cwd=cwd,  # MuJoCo's MUJOCO_LOG.TXT lands here
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout


def test_servo_box(tmp_path: Path) -> None:
    out = run_example("servo_box.py", "--goals", "1", "--steps", "3", cwd=tmp_path)
    assert out.startswith("goal 0: chamfer ") and " mm in " in out


def test_gym_rollout(tmp_path: Path) -> None:
    out = run_example("gym_rollout.py", "--episodes", "1", "--steps", "2", cwd=tmp_path)
    assert out.startswith("episode 0: start chamfer_paper ") and "success: " in out


def test_own_mesh(tmp_path: Path) -> None:
    out = run_example("own_mesh.py", "--out", str(tmp_path / "mesh"), "--steps", "2", cwd=tmp_path)
    assert (tmp_path / "mesh" / "slab.stl").is_file()
    assert "vertices after tetrahedralization" in out and "chamfer " in out


def test_turn_visibility(tmp_path: Path) -> None:
    out = run_example(
        "turn_visibility.py", "--objects", "1", "--degrees", "0", "60",
        "--target-vertices", "200", cwd=tmp_path,
    )  # fmt: skip
    lines = dict(line.split(": median ", 1) for line in out.splitlines() if ": median " in line)
    assert lines.keys() == {"turn 0 deg", "turn 60 deg"}
    floor = float(lines["turn 0 deg"].split()[1].rstrip(","))
    turned = float(lines["turn 60 deg"].split()[1].rstrip(","))
    assert floor < 0.01 < turned  # the same moves without a turn give the same shape
