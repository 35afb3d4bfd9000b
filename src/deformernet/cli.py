"""The `deformernet` command: one subcommand per stage, each generated from its config dataclass.

Subcommands are imported lazily so that `deformernet --help` is instant and a stage's heavy
dependencies load only when it runs. A command whose config dataclass lives in a light module
names it (`Command.config`): its `--help` is printed from that class alone, the very parser the
command's `main` builds (`deformernet.config.parse_command`), without importing the code that
runs the command (torch, open3d, matplotlib).
"""

from __future__ import annotations

import importlib
import sys
from typing import NamedTuple


class Command(NamedTuple):
    """One subcommand: where its entry point is, its one-line help and its config class."""

    module: str
    func: str
    """called with the remaining arguments"""
    help: str
    config: str | None = None
    """`module:Class` of the config dataclass `func` parses with `parse_command`, in a module
    that does not import the command's heavy dependencies; None: `--help` imports `module`"""
    parsed: str | None = None
    """`module:Class` of the config dataclass when it lives with the command's code (so
    `config` is None): every command's options are known (`command_config`)."""


COMMANDS: dict[str, Command] = {
    "demo": Command(
        "deformernet.commands.demo",
        "main",
        "the main job: servo an object to unseen goal shapes with a shipped model",
        parsed="deformernet.commands.demo:DemoConfig",
    ),
    "adapt": Command(
        "deformernet.commands.adapt",
        "main",
        "fine-tune the shipped models to your object and camera pose; before/after table",
        parsed="deformernet.commands.adapt:AdaptConfig",
    ),
    "show-object": Command(
        "deformernet.commands.show_object",
        "main",
        "render an object: RGB view, depth image and extracted cloud (PNG)",
        parsed="deformernet.commands.show_object:ShowObjectConfig",
    ),
    "generate": Command(
        "deformernet.commands.generate",
        "main",
        "record random manipulation trajectories as a training dataset (resumable, parallel)",
        parsed="deformernet.data.config:GenerateConfig",
    ),
    "data show": Command(
        "deformernet.commands.data_show",
        "main",
        "picture of a few training pairs and a histogram of label magnitudes (PNG)",
        "deformernet.data.config:ShowConfig",
    ),
    "train": Command(
        "deformernet.commands.train",
        "main",
        "train DeformerNet on a generated dataset (CPU, GPU, torchrun); safetensors checkpoints",
        "deformernet.training.config:TrainConfig",
    ),
    "evaluate model": Command(
        "deformernet.commands.evaluate_model",
        "main",
        "a checkpoint's displacement error on held-out data vs predicting the mean",
        "deformernet.evaluation.config:ModelErrorConfig",
    ),
    "train-keypoints": Command(
        "deformernet.commands.train_keypoints",
        "main",
        "train the Transporter keypoint network (manipulation-point selection)",
        "deformernet.training.config:KeypointTrainConfig",
    ),
    "train-mp-regressor": Command(
        "deformernet.commands.train_mp_regressor",
        "main",
        "train the (initial, goal) -> manipulation point regressor baseline",
        "deformernet.training.config:MPRegressorTrainConfig",
    ),
    "train-mp-predictor": Command(
        "deformernet.commands.train_mp_predictor",
        "main",
        "train the dense manipulation-point predictor (a score per initial point, given the goal)",
        "deformernet.training.config:MPPredictorTrainConfig",
    ),
    "select-mp": Command(
        "deformernet.commands.select_mp",
        "main",
        "where to grasp, from an initial and a goal cloud file (JSON + PNG)",
        "deformernet.evaluation.config:SelectMPConfig",
    ),
    "evaluate mp": Command(
        "deformernet.commands.evaluate_mp",
        "main",
        "oracle vs keypoint vs regression vs random grasp selection on the same goals",
        "deformernet.evaluation.config:MPEvalConfig",
    ),
    "train-fpfh": Command(
        "deformernet.commands.train_fpfh",
        "main",
        "train the Hu et al. 2019 FPFH + PCA + MLP baseline on a DeformerNet dataset",
        "deformernet.baselines.config:FpfhTrainConfig",
    ),
    "train-rl": Command(
        "deformernet.commands.train_rl",
        "main",
        "train the PPO + hindsight-relabelling baseline (DeformerNet-encoder actor/critic)",
        "deformernet.baselines.config:TrainRLConfig",
    ),
    "evaluate baselines": Command(
        "deformernet.commands.evaluate_baselines",
        "main",
        "DeformerNet vs RRT vs PPO+HER vs FPFH on the same goals: success vs tolerance, compute",
        parsed="deformernet.evaluation.baselines:BaselinesConfig",
    ),
    "evaluate generalization": Command(
        "deformernet.commands.evaluate_generalization",
        "main",
        "servo to unseen goals inside/outside the training range; results, box plot, curve",
        parsed="deformernet.evaluation.generalization:GeneralizationConfig",
    ),
    "servo": Command(
        "deformernet.commands.realworld",
        "main_servo",
        "servo to a goal cloud file: simulator (--robot sim) or your arm (--robot module:Class)",
        parsed="deformernet.commands.realworld:ServoCommandConfig",
    ),
    "predict": Command(
        "deformernet.commands.realworld",
        "main_predict",
        "one tool displacement from a current and a goal cloud file, printed as JSON",
        parsed="deformernet.commands.realworld:PredictConfig",
    ),
    "calibrate": Command(
        "deformernet.commands.calibrate",
        "main",
        "camera-to-robot transform from tool-tip pairs + the table plane -> calibration JSON",
        parsed="deformernet.robots.calibration:CalibrateConfig",
    ),
    "capture": Command(
        "deformernet.commands.capture",
        "main",
        "one scene cloud from a Kinect/RealSense/recording (robot frame): a goal or a table",
        parsed="deformernet.robots.cameras:CaptureConfig",
    ),
    "evaluate robustness": Command(
        "deformernet.commands.evaluate_robustness",
        "main",
        "success and final Chamfer vs simulated depth-sensor noise (noisy vs clean goals)",
        parsed="deformernet.evaluation.robustness:RobustnessConfig",
    ),
    "export-model": Command(
        "deformernet.commands.export_model",
        "main",
        "ship a trained run (float16) as a package asset with its model card",
        parsed="deformernet.commands.export_model:ExportConfig",
    ),
    "retract": Command(
        "deformernet.commands.retract",
        "main",
        "retract the tissue past a plane over the kidney; GIF/MP4 with the plane drawn",
        parsed="deformernet.evaluation.retraction:RetractConfig",
    ),
    "evaluate retraction": Command(
        "deformernet.commands.evaluate_retraction",
        "main",
        "surgical retraction on random planes: success, tissue beyond, kidney exposure",
        parsed="deformernet.evaluation.retraction:EvaluateRetractionConfig",
    ),
    "evaluate wrapping": Command(
        "deformernet.commands.evaluate_wrapping",
        "main",
        "two-arm tissue wrapping on random vessel placements: coverage, success, video",
        parsed="deformernet.evaluation.wrapping:EvaluateWrappingConfig",
    ),
    "servo-video": Command(
        "deformernet.commands.video",
        "main",
        "GIF/MP4 of one servo episode with the goal cloud in red over the camera view",
        parsed="deformernet.commands.video:ServoVideoConfig",
    ),
}


def usage() -> str:
    lines = ["usage: deformernet COMMAND [options]   (deformernet COMMAND --help for options)", ""]
    lines.append("commands:")
    width = max(len(k) for k in COMMANDS)
    for name, cmd in COMMANDS.items():
        lines.append(f"  {name.ljust(width)}  {cmd.help}")
    return "\n".join(lines)


def _group_usage(group: str) -> str:
    """The subcommands of a two-word group ("evaluate", "data") with their help lines."""
    subs = {k: v for k, v in COMMANDS.items() if k.startswith(group + " ")}
    width = max(len(k) for k in subs)
    lines = [f"usage: deformernet {group} SUBCOMMAND [options]", "", f"{group} subcommands:"]
    lines += [f"  {k.ljust(width)}  {cmd.help}" for k, cmd in subs.items()]
    return "\n".join(lines)


def _groups() -> set[str]:
    return {k.split()[0] for k in COMMANDS if " " in k}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0
    name, rest = argv[0], argv[1:]
    # Two-word commands ("data show", "evaluate generalization") join into one key.
    if rest and f"{name} {rest[0]}" in COMMANDS:
        name, rest = f"{name} {rest[0]}", rest[1:]
    if name not in COMMANDS:
        if name in _groups():
            asked = not rest or rest[0] in ("-h", "--help")
            if asked:
                print(_group_usage(name))
                return 0
            print(
                f"deformernet {name}: unknown subcommand {rest[0]!r}\n\n{_group_usage(name)}",
                file=sys.stderr,
            )
            return 2
        print(f"deformernet: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    cmd = COMMANDS[name]
    prog = f"deformernet {name}"
    saved = sys.argv[0]
    sys.argv[0] = prog  # argparse/tyro name the program after argv[0] in usage lines
    try:
        if cmd.config is not None and _asks_help(rest):
            command_help(name, rest)  # prints the help and exits, as the command's main would
        getattr(importlib.import_module(cmd.module), cmd.func)(rest)
    except (ValueError, OSError, RuntimeError) as exc:
        # OSError covers FileNotFoundError, FileExistsError, PermissionError, disk full ...
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(
            f"{prog}: interrupted; {_RESUME_HINT.get(name, 'nothing was left half-written')}",
            file=sys.stderr,
        )
        return 130
    finally:
        sys.argv[0] = saved
    return 0


def _asks_help(argv: list[str]) -> bool:
    """Whether -h/--help is among the options (not after a `--`)."""
    options = argv[: argv.index("--")] if "--" in argv else argv
    return "-h" in options or "--help" in options


def config_class(name: str) -> type:
    """The config dataclass of command `name`, imported from its (light) module."""
    spec = COMMANDS[name].config
    if spec is None:
        raise KeyError(f"{name}: its config class is not listed (it is parsed by its module)")
    module, _, cls = spec.partition(":")
    return getattr(importlib.import_module(module), cls)


def command_config(name: str) -> type:
    """The config dataclass of command `name` (its option checks are in its fields' types)."""
    cmd = COMMANDS[name]
    spec = cmd.config or cmd.parsed
    if spec is None:
        raise KeyError(f"{name}: no config class is listed")
    module, _, cls = spec.partition(":")
    return getattr(importlib.import_module(module), cls)


def command_help(name: str, argv: list[str]) -> None:
    """Parse `argv` for command `name` from its config class alone: with --help, tyro prints
    the help and exits (SystemExit 0) exactly as the command's own main does, since both go
    through `parse_command` with the same class and name."""
    from deformernet.config import parse_command  # on use: `deformernet --help` stays instant

    parse_command(config_class(name), argv, name)


_RESUME_HINT = {
    "generate": "finished pairs are kept, run the same command again to resume",
    "train": "run the same command with --resume to continue from the last epoch",
}


def _one_line(exc: BaseException) -> str:
    """An exception as one line: OSErrors as 'PATH: reason', others by their message."""
    if isinstance(exc, OSError) and exc.strerror and not str(exc).startswith(str(exc.filename)):
        where = f"{exc.filename}: " if exc.filename is not None else ""
        return f"{where}{exc.strerror}"
    return " ".join(str(exc).split()) or type(exc).__name__


if __name__ == "__main__":
    sys.exit(main())


def entry() -> None:
    """Console-script entry point: exit with `main`'s status."""
    sys.exit(main())
