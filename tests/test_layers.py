"""One direction of imports: the import-linter contracts of pyproject.toml hold.

The layers (bottom to top: geometry, sim, perception, robots, models, data, training | control,
envs, baselines, evaluation, cli) and "only deformernet.sim imports mujoco" are checked by
`lint-imports`, which reads every import statement, the ones inside functions included; the
second test pins that on a throw-away package.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _lint(config: Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(LINT_IMPORTS), "--config", str(config), "--no-cache"],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_import_contracts_are_kept() -> None:
    out = _lint(ROOT / "pyproject.toml", ROOT)
    assert out.returncode == 0, f"an import points the wrong way:\n{out.stdout}\n{out.stderr}"
    assert "broken" in out.stdout and "0 broken" in out.stdout


def test_an_upward_import_inside_a_function_breaks_the_layers(tmp_path: Path) -> None:
    pkg = tmp_path / "layered"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "high.py").write_text("from layered import low\n")
    (pkg / "low.py").write_text("def late():\n    from layered import high\n\n    return high\n")
    config = tmp_path / "contracts.toml"
    config.write_text(
        '[tool.importlinter]\nroot_package = "layered"\n\n'
        '[[tool.importlinter.contracts]]\nname = "low below high"\ntype = "layers"\n'
        'layers = ["layered.high", "layered.low"]\n'
    )
    out = _lint(config, tmp_path)
    assert out.returncode != 0, out.stdout
    assert "layered.low -> layered.high" in out.stdout
