import importlib
import json
import subprocess
import sys
import time

import numpy as np
import pytest

from deformernet.cli import COMMANDS, config_class, main
from deformernet.commands.video import check_animation_path, write_animation


def test_show_object_writes_picture_and_params(tmp_path, capsys):
    out = tmp_path / "show"
    rc = main(
        [
            "show-object",
            "--shape",
            "cylinder",
            "--stiffness",
            "1",
            "--out",
            str(out),
            "--target-vertices",
            "150",
        ]
    )
    assert rc == 0
    png = out / "object.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    params = json.loads((out / "object_params.json").read_text())
    assert params["family"] == "cylinder" and 600 <= params["young"] <= 1400
    resolved = json.loads((out / "resolved_config.json").read_text())
    assert resolved["config"]["object"]["shape"] == "cylinder"


def test_bad_shape_is_a_clear_error(tmp_path, capsys):
    rc = main(["show-object", "--shape", "cube", "--out", str(tmp_path)])
    assert rc == 1
    assert "unknown object type 'cube'" in capsys.readouterr().err


def test_unknown_command(capsys):
    assert main(["fly"]) == 2
    assert "unknown command" in capsys.readouterr().err


# -- one clear line, checked before any work --------------------------------------------------
def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_a_group_alone_lists_its_subcommands(capsys):
    assert main(["evaluate"]) == 0
    out = capsys.readouterr().out
    assert "evaluate mp" in out and "evaluate baselines" in out and "unknown" not in out
    assert main(["evaluate", "nonsense"]) == 2
    assert "unknown subcommand 'nonsense'" in capsys.readouterr().err


def test_subcommand_usage_names_the_command(capsys):
    with pytest.raises(SystemExit) as stop:
        main(["predict", "--help"])
    assert stop.value.code == 0
    out = capsys.readouterr().out
    assert "usage: deformernet predict" in out and ".venv" not in out and "bin/" not in out


@pytest.mark.parametrize(
    "argv",
    [
        ["demo", "--goals", "1"],
        ["show-object"],
        ["servo"],
        ["evaluate", "generalization"],
        ["evaluate", "mp"],
        ["evaluate", "robustness"],
        ["evaluate", "baselines"],
    ],
)
def test_out_naming_an_existing_file_is_refused_up_front(tmp_path, capsys, argv):
    taken = tmp_path / "taken"
    taken.write_text("not a folder")
    t = time.perf_counter()
    assert main([*argv, "--out", str(taken)]) == 1
    line = _one_line_error(capsys)
    assert str(taken) in line and "exists and is a file" in line
    assert time.perf_counter() - t < 20, "the check must come before any work"
    assert taken.read_text() == "not a folder"


def test_out_under_a_file_is_refused_up_front(tmp_path, capsys):
    (tmp_path / "f").write_text("x")
    assert main(["servo-video", "--out", str(tmp_path / "f" / "v.gif")]) == 1
    assert "is a file, not a folder" in _one_line_error(capsys)
    assert main(["servo-video", "--out", str(tmp_path / "v.avi")]) == 1
    assert "must end in .gif or .mp4" in _one_line_error(capsys)


def test_mp4_is_written_or_refused_up_front(tmp_path, monkeypatch):
    frames = [np.full((21, 33, 3), 40 * k, np.uint8) for k in range(4)]
    path = write_animation(frames, tmp_path / "v.mp4", 2.0)
    assert path.stat().st_size > 0
    import imageio.v3 as iio

    assert iio.imread(path, plugin="FFMPEG").shape[0] == 4
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # not installed
    with pytest.raises(ValueError, match=r"\.mp4 needs ffmpeg.*imageio-ffmpeg==0\.8\.1"):
        check_animation_path(tmp_path / "w.mp4")


def test_oserror_is_one_line(tmp_path, capsys, monkeypatch):
    import deformernet.commands.show_object as show

    def boom(cfg):
        raise PermissionError(13, "Permission denied", str(tmp_path / "x"))

    monkeypatch.setattr(show, "show_object", boom)
    assert main(["show-object", "--out", str(tmp_path / "o")]) == 1
    assert _one_line_error(capsys) == f"deformernet show-object: error: {tmp_path / 'x'}: " + (
        "Permission denied"
    )


def test_ctrl_c_on_generate_is_one_line_and_resumable(tmp_path, capsys, monkeypatch):
    import deformernet.data.generate as gen

    real = gen.generate_pair
    calls = []

    def interrupted_after_one(cfg, i):
        if calls:
            raise KeyboardInterrupt
        calls.append(i)
        return real(cfg, i)

    argv = [
        "generate", "--out", str(tmp_path / "ds"), "--pairs", "2", "--targets", "1",
        "--target-vertices", "150", "--displacement-scale", "0.3", "--organized-size", "0",
        "--no-progress", "--world.hold-time", "0.2", "--world.settle-time", "0.5",
    ]  # fmt: skip
    monkeypatch.setattr(gen, "generate_pair", interrupted_after_one)
    assert main(argv) == 130
    line = _one_line_error(capsys)
    assert "interrupted" in line and "run the same command again to resume" in line
    monkeypatch.setattr(gen, "generate_pair", real)
    assert main(argv) == 0
    meta = json.loads((tmp_path / "ds" / "meta.json").read_text())
    assert meta["status"] == "complete" and meta["runs"][-1]["resumed_with_pairs"] == 1


def _fresh_python_stdout(code: str) -> str:
    """What `code` prints in a fresh interpreter (only what it imports is loaded), stripped."""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return out.stdout.strip()


@pytest.mark.parametrize(
    "module",
    [
        "deformernet.commands.realworld",  # predict, servo
        "deformernet.commands.generate",
        "deformernet.commands.show_object",
        "deformernet.commands.evaluate_robustness",
        "deformernet.commands.video",  # servo-video
    ],
)
def test_help_of_these_commands_loads_no_heavy_library(module):
    """--help imports the command's module for its config: open3d, scipy, torch and matplotlib
    (~3 s together) load only when the command runs."""
    heavy = "{'open3d', 'scipy', 'torch', 'matplotlib'}"
    code = f"import sys, {module}; print(sorted(set(sys.modules) & {heavy}))"
    assert _fresh_python_stdout(code) == "[]"


# -- --help from the config class alone ---------------------------------------------------------
LIGHT_HELP = [name for name, cmd in COMMANDS.items() if cmd.config is not None]


def _help_text(call, capsys) -> str:
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:
        call()
    assert stop.value.code == 0
    return capsys.readouterr().out


def test_the_torch_commands_have_light_help():
    assert {"train", "train-rl", "train-fpfh", "evaluate mp", "data show"} <= set(LIGHT_HELP)


@pytest.mark.parametrize("name", LIGHT_HELP)
def test_light_help_is_the_commands_own_help(name, capsys):
    """The CLI's --help (config class only) is byte for byte what the command's main prints."""
    cmd = COMMANDS[name]
    cls = config_class(name)
    light = _help_text(lambda: main([*name.split(), "--help"]), capsys)
    module = importlib.import_module(cmd.module)
    assert getattr(module, cls.__name__) is cls  # the old name still imports, the same class
    own = _help_text(lambda: getattr(module, cmd.func)(["--help"]), capsys)
    assert light == own
    assert light.startswith(f"usage: deformernet {name} ")
    assert cls.__doc__.splitlines()[0] in light


def test_light_help_loads_no_heavy_library():
    """`deformernet CMD --help` of the torch-backed commands imports neither torch nor open3d,
    scipy or matplotlib, and not the module that runs the command."""
    code = (
        "import contextlib, io, sys\n"
        "from deformernet.cli import COMMANDS, main\n"
        "for name in COMMANDS:\n"
        "    if COMMANDS[name].config is not None:\n"
        "        with contextlib.redirect_stdout(io.StringIO()):\n"
        "            try:\n"
        "                main([*name.split(), '--help'])\n"
        "            except SystemExit:\n"
        "                pass\n"
        "heavy = {'torch', 'open3d', 'scipy', 'matplotlib'}\n"
        "heavy |= {COMMANDS[n].module for n in COMMANDS if COMMANDS[n].config is not None}\n"
        "print(sorted(set(sys.modules) & heavy))"
    )
    assert _fresh_python_stdout(code) == "[]"


def test_top_level_help_imports_no_command():
    code = (
        "import contextlib, io, sys\n"
        "from deformernet.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()):\n"
        "    assert main(['--help']) == 0\n"
        "print(sorted(m for m in sys.modules if m.startswith(('deformernet.', 'tyro', 'numpy'))))"
    )
    assert _fresh_python_stdout(code) == "['deformernet.cli']"
