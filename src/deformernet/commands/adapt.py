"""`deformernet adapt`: fit the shipped models to your bench (your object, your camera) in one go.

    deformernet adapt --object my_organ.stl --calibration calibration.json --out runs/my_bench

Five resumable stages, each in its own folder under `--out` (a rerun of the same command skips
what is finished and continues what was interrupted):

1. `data/`: `generate` with your object and your camera pose (the calibration's
   `camera_to_robot`, read as the camera's pose in the simulated workspace frame) and, when
   given, your camera's intrinsics (`--camera-preset`);
2. `deformernet/`: the shipped generalist DeformerNet fine-tuned on that data (`train --init`);
3. `mp_predictor/`: the shipped generalist grasp predictor fine-tuned on it (`train-mp-predictor
   --init`);
4. `eval_before/`, `eval_after/`: the shipped models and the adapted ones servo the same fresh
   goals (seeds the data did not use) from that camera, the grasp chosen by the predictor;
5. `adapt.json` and `card.md`: the before/after table, the commands, sizes and hours.

`servo`, `demo` and `evaluate generalization` take the results with `--checkpoint
OUT/deformernet --mp-predictor OUT/mp_predictor`.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated

from deformernet.config import (
    COUNT,
    EPOCHS,
    OUT_DIR,
    SEED,
    Range,
    atomic_write_text,
    check_output_dir,
    parse_command,
    save_resolved_config,
    to_dict,
)
from deformernet.control.config import GraspChoice
from deformernet.control.servo import ServoConfig
from deformernet.data.config import GenerateConfig
from deformernet.data.generate import run_generate
from deformernet.evaluation.generalization import (
    GeneralizationConfig,
    format_table,
    run_generalization,
)
from deformernet.models.zoo import shipped_generalist
from deformernet.robots.calibration import Calibration
from deformernet.sim.objects import ObjectChoice, ObjectChoiceArgs
from deformernet.sim.scene import CAMERA_PRESETS, CameraConfig
from deformernet.sim.world import WorldConfig
from deformernet.training.config import Compute, MPPredictorTrainConfig, Schedule, TrainConfig
from deformernet.training.mp_predictor import train_mp_predictor
from deformernet.training.train import run_training


@dataclass
class AdaptConfig:
    """Fine-tune the shipped DeformerNet and grasp predictor to your object and camera pose,
    then compare them with the shipped ones on fresh goals from that pose (resumable)."""

    out: Annotated[Path, OUT_DIR]
    """Run folder: data/, deformernet/, mp_predictor/, eval_before/, eval_after/, adapt.json,
    card.md."""
    object: ObjectChoiceArgs = field(default_factory=ObjectChoice)
    """What your bench holds: `--object MESH` (or a family; default the `--shape` primitive),
    `--fixed` its pinned region, `--stiffness` the material's stiffness class (kPa: 1, 5, 10),
    `--no-inside` sizes and moduli outside the training ranges."""
    calibration: Path | None = None
    """Your camera's calibration (`deformernet calibrate`): its `camera_to_robot` is the camera
    pose in the workspace frame (object on the table at the origin, long axis +y, fixed end
    -y); None keeps the default simulated camera."""
    camera_preset: str | None = None
    """Your camera's intrinsics and resolution (azure-kinect-nfov, realsense-d435,
    realsense-d405); None: the simulated default."""
    preset_scale: Annotated[float, Range(gt=0, le=1)] = 0.25
    """Renders the preset at this resolution scale (data generation cost grows with pixels)."""
    pairs: Annotated[int, COUNT] = 150
    """(object, grasp) pairs of the data; each brings `targets` trajectories."""
    targets: Annotated[int, COUNT] = 2
    epochs: Annotated[int, EPOCHS] = 6
    """Fine-tuning epochs of DeformerNet."""
    mp_epochs: Annotated[int, EPOCHS] = 6
    """Fine-tuning epochs of the grasp predictor."""
    lr: Annotated[float, Range(gt=0, le=1)] = 3e-4
    """Fine-tuning learning rate (both models)."""
    eval_objects: Annotated[int, COUNT] = 4
    """Objects of the before/after evaluation (each with `eval_goals` goals)."""
    eval_goals: Annotated[int, COUNT] = 2
    seed: Annotated[int, SEED] = 0
    """Data seed; the evaluation's goals use seeds derived from it that the data does not."""
    workers: Annotated[int, Range(ge=1, le=1024)] = 1
    """Data-generation worker processes (`generate --workers`); Ray and GPUs: see docs/data.md
    and docs/model.md for the stage commands run by hand at scale."""
    device: str = "cpu"
    """Training device (`cuda` on a GPU machine)."""
    max_steps_per_epoch: Annotated[int | None, Range(ge=1, le=1_000_000_000)] = None
    """Cap on optimizer steps per fine-tuning epoch (quick trials); None: the whole data."""
    progress: bool = True


def bench_world(cfg: AdaptConfig) -> WorldConfig:
    """The simulated world with the user's camera: pose from the calibration, intrinsics from
    the preset (each checked here, before any work)."""
    cam = CameraConfig()
    if cfg.calibration is not None:
        if not Path(cfg.calibration).is_file():
            raise FileNotFoundError(f"--calibration {cfg.calibration}: no such file")
        m = Calibration.load(cfg.calibration).camera_to_robot
        cam = replace(cam, matrix=tuple(float(v) for v in m.ravel()), frame="opencv")
    if cfg.camera_preset is not None:
        if cfg.camera_preset not in CAMERA_PRESETS:
            raise ValueError(
                f"--camera-preset: unknown {cfg.camera_preset!r}; choose one of "
                f"{', '.join(CAMERA_PRESETS)}"
            )
        cam = replace(cam, preset=cfg.camera_preset, preset_scale=cfg.preset_scale)
    cam.validate()
    return WorldConfig(scene=replace(WorldConfig().scene, camera=cam), hold_until_still=True)


def run_adapt(cfg: AdaptConfig) -> dict:
    """Run (or resume) the five stages; returns adapt.json's content."""
    cfg.object.validate()
    check_output_dir(cfg.out)
    world = bench_world(cfg)
    base_model = shipped_generalist("models")
    base_predictor = shipped_generalist("mp_predictor")
    if base_model is None or base_predictor is None:
        raise FileNotFoundError("adapt: the shipped generalist models are missing from the package")
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    save_resolved_config(out, cfg)
    hours: dict[str, float] = {}

    def timed(name: str, fn):  # type: ignore[no-untyped-def]
        t = time.perf_counter()
        print(f"adapt: {name} ...", flush=True)
        result = fn()
        hours[name] = (time.perf_counter() - t) / 3600
        return result

    data_dir = out / "data"
    gen = GenerateConfig(
        out=data_dir,
        object=cfg.object,
        pairs=cfg.pairs,
        targets=cfg.targets,
        seed=cfg.seed,
        organized_size=0,
        workers=cfg.workers,
        world=world,
        progress=cfg.progress,
    )
    gen.validate()
    timed("data", lambda: run_generate(gen))

    compute = Compute(device=cfg.device, progress=cfg.progress)

    def fine_tuning(schedule: Schedule, epochs: int) -> Schedule:
        """The trainer's own schedule, fine-tuning for `epochs` at `--lr` with one step size."""
        return replace(
            schedule,
            epochs=epochs,
            lr=cfg.lr,
            lr_step_epochs=max(epochs, 1),
            seed=cfg.seed,
            max_steps_per_epoch=cfg.max_steps_per_epoch,
        )

    model_dir = out / "deformernet"
    resume = (model_dir / "last").is_dir()
    train = TrainConfig(
        data=str(data_dir), out=model_dir, init=None if resume else str(base_model), compute=compute
    )
    train = replace(
        train,
        schedule=fine_tuning(train.schedule, cfg.epochs),
        loop=replace(train.loop, resume=resume, tensorboard=False),
    )
    if not (model_dir / "finished").is_file():
        timed("deformernet", lambda: run_training(train, command="deformernet adapt"))
        atomic_write_text(model_dir / "finished", "")

    mp_dir = out / "mp_predictor"
    mp = MPPredictorTrainConfig(
        data=(data_dir,),
        out=mp_dir,
        init=str(base_predictor),  # an interrupted fine-tune starts again from the shipped one
        compute=compute,
    )
    mp = replace(mp, schedule=fine_tuning(mp.schedule, cfg.mp_epochs))
    if not (mp_dir / "finished").is_file():
        timed("mp_predictor", lambda: train_mp_predictor(mp, command="deformernet adapt"))
        atomic_write_text(mp_dir / "finished", "")

    def evaluation(name: str, checkpoint: Path, predictor: Path) -> dict:
        inside = cfg.object.inside  # fresh objects of the data's distribution
        ev = GeneralizationConfig(
            out=out / name,
            checkpoint=(checkpoint,),
            objects_inside=cfg.eval_objects if inside else 0,
            objects_outside=0 if inside else cfg.eval_objects,
            goals_per_object=cfg.eval_goals,
            seed=cfg.seed + 1_000_003,  # goals the data never saw
            target_vertices=cfg.object.target_vertices,
            obj=cfg.object.obj,
            shape=(cfg.object.shape,),
            stiffness=(cfg.object.stiffness,),
            grasp=GraspChoice(mp_method="predictor", mp_predictor=predictor),
            servo=ServoConfig(),
            world=world,
            oracle_beside=True,
            progress=cfg.progress,
        )
        return run_generalization(ev)

    before = timed("eval_before", lambda: evaluation("eval_before", base_model, base_predictor))
    after = timed("eval_after", lambda: evaluation("eval_after", model_dir, mp_dir))
    table = {
        name: {
            key: {
                "success_0.2": v["success"]["0.2"],
                "median_final_chamfer_paper": v["median_final_chamfer_paper"],
                "median_final_chamfer_mm": v["median_final_chamfer_mm"],
            }
            for key, v in res["summary"].items()
        }
        for name, res in (("before", before), ("after", after))
    }
    result = {
        "out": str(out),
        "models": {"deformernet": str(model_dir), "mp_predictor": str(mp_dir)},
        "started_from": {"deformernet": str(base_model), "mp_predictor": str(base_predictor)},
        "table": table,
        "oracle_beside": {"before": before["oracle_beside"], "after": after["oracle_beside"]},
        "hours_this_run": hours,
        "config": to_dict(cfg),
    }
    atomic_write_text(out / "adapt.json", json.dumps(result, indent=2) + "\n")
    atomic_write_text(out / "card.md", _card(cfg, result, before, after))
    return result


def _card(cfg: AdaptConfig, result: dict, before: dict, after: dict) -> str:
    """The model card of the adapted pair: data, commands, hours and the before/after table."""
    meta = json.loads((Path(cfg.out) / "data" / "meta.json").read_text())
    counts = meta.get("counts", {})
    hrs = ", ".join(f"{k} {v:.3f} h" for k, v in result["hours_this_run"].items())
    runs = (("b", before), ("a", after))
    tables = {n: format_table(r["summary"], r["tolerances"]) for n, r in runs}
    return (
        f"# Adapted models: {cfg.object.family}\n\n"
        f"Made by `deformernet adapt` (resolved config: `resolved_config.json`).\n\n"
        f"- data: {counts.get('trajectories')} trajectories, {counts.get('training_pairs')} "
        f"training pairs, {counts.get('pairs')} (object, grasp) pairs, seed {cfg.seed}\n"
        f"- DeformerNet: the shipped generalist fine-tuned {cfg.epochs} epochs at lr {cfg.lr} "
        f"-> `deformernet/`\n"
        f"- grasp predictor: the shipped generalist fine-tuned {cfg.mp_epochs} epochs -> "
        f"`mp_predictor/`\n"
        f"- wall time of this run: {hrs}\n\n"
        f"## Before (shipped)\n\n```\n{tables['b']}\n```\n\n"
        f"## After (adapted)\n\n```\n{tables['a']}\n```\n\n"
        "Use: `deformernet servo ... --checkpoint OUT/deformernet --mp-predictor "
        "OUT/mp_predictor`\n"
    )


def main(argv: list[str] | None = None) -> dict:
    cfg = parse_command(AdaptConfig, argv, "adapt")
    res = run_adapt(cfg)
    for name in ("before", "after"):
        for group, row in res["table"][name].items():
            s = row["success_0.2"]
            print(
                f"{name:6s} {group:34s} success@0.2 {s['successes']}/{s['evaluated']}  median "
                f"final chamfer_paper {row['median_final_chamfer_paper']:.3f}"
            )
    print(f"wrote {cfg.out}/adapt.json, card.md; models {res['models']}")
    return res
