"""The `deformernet` command: one subcommand per stage, each generated from its config dataclass.

Subcommands are imported lazily so that `deformernet --help` is instant and a stage's heavy
dependencies load only when it runs.
"""

from __future__ import annotations

import importlib
import sys

# name -> (module, function, one-line help)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "demo": (
        "deformernet.evaluation.demo",
        "main",
        "the main job: servo an object to unseen goal shapes with a shipped model",
    ),
    "show-object": (
        "deformernet.evaluation.show_object",
        "main",
        "render an object: RGB view, depth image and extracted cloud (PNG)",
    ),
    "generate": (
        "deformernet.data.generate",
        "main_generate",
        "record random manipulation trajectories as a training dataset (resumable, parallel)",
    ),
    "data show": (
        "deformernet.data.show",
        "main_data_show",
        "picture of a few training pairs and a histogram of label magnitudes (PNG)",
    ),
    "train": (
        "deformernet.training.train",
        "main_train",
        "train DeformerNet on a generated dataset (CPU, GPU, torchrun); safetensors checkpoints",
    ),
    "evaluate model": (
        "deformernet.evaluation.model_error",
        "main",
        "a checkpoint's displacement error on held-out data vs predicting the mean",
    ),
    "train-keypoints": (
        "deformernet.training.keypoints",
        "main",
        "train the Transporter keypoint network (manipulation-point selection)",
    ),
    "train-mp-regressor": (
        "deformernet.training.mp_regressor",
        "main",
        "train the (initial, goal) -> manipulation point regressor baseline",
    ),
    "select-mp": (
        "deformernet.evaluation.manipulation_point",
        "main_select",
        "where to grasp, from an initial and a goal cloud file (JSON + PNG)",
    ),
    "evaluate mp": (
        "deformernet.evaluation.manipulation_point",
        "main_evaluate",
        "oracle vs keypoint vs regression vs random grasp selection on the same goals",
    ),
    "train-fpfh": (
        "deformernet.baselines.fpfh",
        "main_train_fpfh",
        "train the Hu et al. 2019 FPFH + PCA + MLP baseline on a DeformerNet dataset",
    ),
    "train-rl": (
        "deformernet.baselines.rl",
        "main_train_rl",
        "train the PPO + hindsight-relabelling baseline (DeformerNet-encoder actor/critic)",
    ),
    "evaluate baselines": (
        "deformernet.baselines.evaluate",
        "main",
        "DeformerNet vs RRT vs PPO+HER vs FPFH on the same goals: success vs tolerance, compute",
    ),
    "evaluate generalization": (
        "deformernet.evaluation.generalization",
        "main",
        "servo to unseen goals inside/outside the training range; results, box plot, curve",
    ),
    "servo": (
        "deformernet.evaluation.realworld",
        "main_servo",
        "servo to a goal cloud file: simulator (--robot sim) or your arm (--robot module:Class)",
    ),
    "predict": (
        "deformernet.evaluation.realworld",
        "main_predict",
        "one tool displacement from a current and a goal cloud file, printed as JSON",
    ),
    "calibrate": (
        "deformernet.robots.calibration",
        "main_calibrate",
        "camera-to-robot transform from tool-tip pairs + the table plane -> calibration JSON",
    ),
    "capture": (
        "deformernet.robots.cameras",
        "main_capture",
        "one scene cloud from a Kinect/RealSense/recording (robot frame): a goal or a table",
    ),
    "evaluate robustness": (
        "deformernet.evaluation.robustness",
        "main",
        "success and final Chamfer vs simulated depth-sensor noise (noisy vs clean goals)",
    ),
    "export-model": (
        "deformernet.evaluation.export_model",
        "main",
        "ship a trained run (float16) as a package asset with its model card",
    ),
    "retract": (
        "deformernet.evaluation.retraction",
        "main_retract",
        "retract the tissue past a plane over the kidney; GIF/MP4 with the plane drawn",
    ),
    "evaluate retraction": (
        "deformernet.evaluation.retraction",
        "main_evaluate",
        "surgical retraction on random planes: success, tissue beyond, kidney exposure",
    ),
    "servo-video": (
        "deformernet.evaluation.video",
        "main",
        "GIF/MP4 of one servo episode with the goal cloud in red over the camera view",
    ),
}


def usage() -> str:
    lines = ["usage: deformernet COMMAND [options]   (deformernet COMMAND --help for options)", ""]
    lines.append("commands:")
    width = max(len(k) for k in COMMANDS)
    for name, (_, _, help_) in COMMANDS.items():
        lines.append(f"  {name.ljust(width)}  {help_}")
    return "\n".join(lines)


def _group_usage(group: str) -> str:
    """The subcommands of a two-word group ("evaluate", "data") with their help lines."""
    subs = {k: v for k, v in COMMANDS.items() if k.startswith(group + " ")}
    width = max(len(k) for k in subs)
    lines = [f"usage: deformernet {group} SUBCOMMAND [options]", "", f"{group} subcommands:"]
    lines += [f"  {k.ljust(width)}  {h}" for k, (_, _, h) in subs.items()]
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
    module, func, _ = COMMANDS[name]
    prog = f"deformernet {name}"
    saved = sys.argv[0]
    sys.argv[0] = prog  # argparse/tyro name the program after argv[0] in usage lines
    try:
        getattr(importlib.import_module(module), func)(rest)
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
