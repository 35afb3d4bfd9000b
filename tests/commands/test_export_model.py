"""`deformernet export-model`: float16 copy plus a model card that keeps only its own type."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from deformernet.commands.export_model import ExportConfig, export_model
from deformernet.models.config import DeformerNetConfig, EncoderConfig
from deformernet.models.deformernet import DeformerNet
from deformernet.sim.objects import ObjectType
from deformernet.training.config import Compute, LoopOptions, Schedule, TrainConfig
from deformernet.training.train import run_training

TINY = DeformerNetConfig(
    encoder=EncoderConfig(
        num_points=128, npoints=(32, 8), nsamples=(8, 8), mlps=((16,), (32,), (64,))
    ),
    head=(32, 16, 8),
)


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("export") / "run"
    cfg = TrainConfig(
        data="synthetic:16", out=out, schedule=Schedule(epochs=1, batch_size=8), model=TINY,
        compute=Compute(progress=False),
        loop=LoopOptions(precompute_geometry=True, tune_malloc=True),
    )  # fmt: skip
    return run_training(cfg)


def _summary() -> dict:
    return {"episodes": 2, "median_final_chamfer_mm": 3.0}


def test_card_keeps_only_its_own_object_type(run: Path, tmp_path: Path) -> None:
    results = {
        "manipulation_point": "box_5kpa: oracle: A; cylinder_5kpa: oracle: B",
        "summary": {
            "box_5kpa/inside": _summary(),
            "cylinder_5kpa/inside": _summary(),
            "cylinder_5kpa/outside": _summary(),
        },
    }
    (tmp_path / "results.json").write_text(json.dumps(results))
    dest = export_model(
        ExportConfig(run=run, object=ObjectType("cylinder", 5),
                     evaluation=tmp_path / "results.json", data_command="gen",
                     train_command="train", dest=tmp_path / "model")
    )  # fmt: skip
    card = json.loads((dest / "config.json").read_text())["model_card"]
    assert card["object_type"] == "cylinder_5kpa"
    assert set(card["evaluation"]["summary"]) == {"cylinder_5kpa/inside", "cylinder_5kpa/outside"}
    assert card["evaluation"]["manipulation_point"] == "oracle: B"
    assert card["training"]["initialised_from"] is None
    a = DeformerNet.from_pretrained(run / "best")
    b = DeformerNet.from_pretrained(dest)
    config = b.info
    assert config["dtype"] == "float16"
    for va, vb in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
        if va.is_floating_point():
            assert torch.allclose(va.half().float(), vb)


def test_retraction_results_and_bad_files(run: Path, tmp_path: Path) -> None:
    (tmp_path / "r.json").write_text(json.dumps({"planes": 20, "success_rate": 0.95}))
    dest = export_model(
        ExportConfig(run=run, object_type="tissue", evaluation=tmp_path / "r.json",
                     dest=tmp_path / "tissue")
    )  # fmt: skip
    card = json.loads((dest / "config.json").read_text())["model_card"]
    assert card["object_type"] == "tissue"
    assert card["evaluation"]["planes"] == 20 and card["evaluation"]["success_rate"] == 0.95
    # An `evaluate mp` results.json is a card too (for a shipped regressor).
    mp = {"methods": {"regression": {"success_rate": 0.9}}, "objects": 2, "goals_per_object": 3}
    (tmp_path / "mp.json").write_text(json.dumps({**mp, "seed": 5}))
    dest = export_model(ExportConfig(run=run, evaluation=tmp_path / "mp.json", dest=tmp_path / "m"))
    card = json.loads((dest / "config.json").read_text())["model_card"]
    assert card["evaluation"]["goals"] == 6 and card["evaluation"]["seed"] == 5
    assert card["evaluation"]["methods"]["regression"]["success_rate"] == 0.9
    assert card["role"] == "deformernet"
    (tmp_path / "bad.json").write_text(json.dumps({"hello": 1}))
    with pytest.raises(ValueError, match="evaluation"):
        export_model(ExportConfig(run=run, evaluation=tmp_path / "bad.json", dest=tmp_path / "x"))


def test_card_states_the_recorded_command_hardware_and_data_command(tmp_path: Path) -> None:
    from deformernet.commands.train import main as main_train

    data = tmp_path / "ds"
    data.mkdir()
    gen = "deformernet generate --shape box --pairs 3 --out ds"
    hw = {"cpu": "Test CPU", "machine": "x86_64", "cpu_cores": 4, "python": "3.11"}
    (data / "meta.json").write_text(json.dumps({"runs": [{"command": gen, "hardware": hw}]}))
    argv = ["--data", "synthetic:16", "--out", str(tmp_path / "run"), "--epochs", "1",
            "--batch-size", "8", "--no-progress", "--no-tensorboard",
            "--model.encoder.num-points", "128", "--model.encoder.npoints", "32", "8",
            "--model.encoder.nsamples", "8", "8", "--model.head", "16", "8"]  # fmt: skip
    run = main_train(argv)
    resolved = json.loads((run / "resolved_config.json").read_text())
    prov = resolved["provenance"]
    assert prov["finished_utc"] and prov["wall_hours"] >= 0 and prov["world_size"] == 1
    resolved["provenance"]["data"] = [{"path": str(data)}]  # as if trained on that folder
    (run / "resolved_config.json").write_text(json.dumps(resolved))
    dest = export_model(ExportConfig(run=run, dest=tmp_path / "model"))
    card = json.loads((dest / "config.json").read_text())["model_card"]
    training = card["training"]
    assert training["command"] == "deformernet train " + " ".join(argv)
    assert "CPU cores" in training["hardware"] and "torch " in training["hardware"]
    assert "GPU: " in training["hardware"]
    assert training["started_utc"] == prov["started_utc"]
    assert card["training_data"]["command"] == gen
    assert card["training_data"]["hardware"].startswith("Test CPU (x86_64), 4 CPU cores")
    # A command given by hand still wins, and says so.
    dest = export_model(
        ExportConfig(run=run, train_command="my train", data_command="my gen", dest=tmp_path / "h")
    )
    card = json.loads((dest / "config.json").read_text())["model_card"]
    assert card["training"]["command"] == "my train (given by hand)"
    assert card["training_data"]["command"] == "my gen (given by hand)"


def test_old_runs_without_provenance_say_not_recorded(run: Path, tmp_path: Path) -> None:
    import shutil

    old = tmp_path / "old"
    shutil.copytree(run, old)
    for path in (old / "resolved_config.json", old / "best" / "config.json",
                 old / "last" / "config.json"):  # fmt: skip
        config = json.loads(path.read_text())
        config.pop("provenance", None)
        path.write_text(json.dumps(config))
    card = json.loads(
        (export_model(ExportConfig(run=old, dest=tmp_path / "m")) / "config.json").read_text()
    )["model_card"]
    assert card["training"]["command"] == "not recorded"
    assert card["training"]["hardware"] == "not recorded"
    assert card["training_data"]["command"] == "not recorded"


def test_a_run_stopped_before_it_finished_takes_its_hours_from_its_checkpoints(
    run: Path, tmp_path: Path
) -> None:
    """Killed in a later epoch, a run's resolved_config.json still holds its start record; the
    card's wall hours are then the latest checkpoint's, not that record's near-zero."""
    import shutil

    stopped = tmp_path / "stopped"
    shutil.copytree(run, stopped)
    resolved = json.loads((stopped / "resolved_config.json").read_text())
    resolved["provenance"].update(finished_utc=None, wall_hours=3e-06)
    (stopped / "resolved_config.json").write_text(json.dumps(resolved))
    for sub, hours in (("best", 1.25), ("last", 1.5)):
        path = stopped / sub / "config.json"
        config = json.loads(path.read_text())
        config["provenance"].update(finished_utc=None, wall_hours=hours)
        path.write_text(json.dumps(config))
    card = json.loads(
        (export_model(ExportConfig(run=stopped, dest=tmp_path / "m")) / "config.json").read_text()
    )["model_card"]
    assert card["training"]["wall_hours"] == 1.5
    assert card["training"]["finished_utc"] == "not recorded"
    finished = json.loads(
        (export_model(ExportConfig(run=run, dest=tmp_path / "f")) / "config.json").read_text()
    )["model_card"]
    assert finished["training"]["finished_utc"] != "not recorded"  # a finished run: its own


def test_no_fixed_hardware_text_in_the_exporter() -> None:
    import deformernet.commands.export_model as module

    assert "no GPU" not in Path(module.__file__).read_text()


def test_card_takes_the_evaluation_command_from_its_results(run: Path, tmp_path: Path) -> None:
    summary = {"box_5kpa/inside": {"episodes": 1}}
    cmd = "deformernet evaluate generalization --seed 7"
    (tmp_path / "r.json").write_text(json.dumps({"command": cmd, "summary": summary}))
    dest = export_model(ExportConfig(run=run, evaluation=tmp_path / "r.json", dest=tmp_path / "m"))
    assert (
        json.loads((dest / "config.json").read_text())["model_card"]["evaluation"]["command"] == cmd
    )
    (tmp_path / "old.json").write_text(json.dumps({"summary": summary}))  # written before it
    dest = export_model(
        ExportConfig(run=run, evaluation=tmp_path / "old.json", dest=tmp_path / "o")
    )
    card = json.loads((dest / "config.json").read_text())["model_card"]
    assert card["evaluation"]["command"] == "not recorded"
    dest = export_model(
        ExportConfig(
            run=run, evaluation=tmp_path / "old.json", evaluation_command="ev", dest=tmp_path / "h"
        )
    )
    card = json.loads((dest / "config.json").read_text())["model_card"]
    assert card["evaluation"]["command"] == "ev (given by hand)"


def test_baseline_runs_export_with_cards_and_load_with_their_roles(tmp_path: Path) -> None:
    """A train-fpfh run (best/) and a train-rl run (last/) export like a servo model: float16,
    under their own asset kind, with a card that records how they were trained."""
    from deformernet.baselines.config import (
        ActorCriticConfig,
        FpfhTrainConfig,
        PPOConfig,
        TrainRLConfig,
    )
    from deformernet.baselines.fpfh import FpfhModel, train_fpfh
    from deformernet.baselines.rl import ActorCritic, train_rl
    from tests.baselines._helpers import TINY as RL_TINY
    from tests.baselines._helpers import ToyShiftEnv

    fpfh_run = tmp_path / "fpfh"
    train_fpfh(
        FpfhTrainConfig(
            data="synthetic:12", out=fpfh_run, schedule=Schedule(epochs=2, batch_size=4), pca_dim=5,
            compute=Compute(threads=1, progress=False),
        )
    )  # fmt: skip
    rl_run = tmp_path / "rl"
    train_rl(
        TrainRLConfig(
            out=rl_run,
            ppo=PPOConfig(total_steps=8, steps_per_update=4, minibatch=4, epochs=1),
            model=ActorCriticConfig(encoder=RL_TINY, head=(16,), shared_encoder=True),
            progress=False,
        ),
        env=ToyShiftEnv(),
    )
    dest = export_model(ExportConfig(run=fpfh_run, dest=tmp_path / "assets" / "fpfh"))
    fpfh = FpfhModel.from_pretrained(dest)
    assert fpfh.info["role"] == "fpfh" and fpfh.info["dtype"] == "float16"
    card = fpfh.info["model_card"]
    assert card["training"]["epochs_run"] == 2 and card["training"]["wall_seconds"] > 0
    assert card["training"]["hardware"] != "not recorded"
    assert card["validation"]["train_pairs"] == fpfh.info["metrics"]["train_pairs"]
    dest = export_model(ExportConfig(run=rl_run, dest=tmp_path / "assets" / "rl"))
    agent = ActorCritic.from_pretrained(dest)
    assert agent.info["role"] == "rl" and agent.info["max_action"] == pytest.approx(0.02)
    card = agent.info["model_card"]
    assert card["training_data"]["env_steps"] == 8 and card["training_data"]["environment"]
    assert card["training"]["updates_run"] == 2
    assert 0.0 <= card["validation"]["success_last_4_episodes"] <= 1.0
    with pytest.raises(ValueError, match="role"):
        FpfhModel.from_pretrained(dest)
