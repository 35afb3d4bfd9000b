"""The dense manipulation-point predictor: model, soft target, training, selector, roles."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from deformernet.control.config import REGRASP_RADIUS_MM, GraspModels
from deformernet.control.manipulation_point import (
    MPInputs,
    PredictorSelector,
    load_predictor_selector,
    load_regression_selector,
    resolve_selector,
    shipped_predictor_checkpoint,
)
from deformernet.models.config import MPPredictorConfig
from deformernet.models.grasp import candidates_from_cloud, fixed_side_mask
from deformernet.models.mp_predictor import MPPredictor
from deformernet.models.pointconv import PointConvEncoder
from deformernet.training.config import Compute, MPPredictorTrainConfig
from deformernet.training.mp_predictor import soft_cross_entropy, soft_target, train_mp_predictor
from tests.control._helpers import (
    TINY_ENCODER,
    box,
    one_batch_train_args,
    tiny_mp_eval_config,
    tiny_regressor,
)

torch.set_num_threads(1)
TINY = MPPredictorConfig(encoder=TINY_ENCODER, fp=((16,), (16,), (16,)), head=(16,))
TINY_1024 = dataclasses.replace(TINY, encoder=dataclasses.replace(TINY_ENCODER, num_points=1024))
ONE_STEP = {"epochs": 1, "lr": 1e-12, "max_steps_per_epoch": 1}
"""A schedule that leaves every weight where --init put it (one step at lr 1e-12)."""


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)


def _clouds(n: int, batch: int = 2, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    rng = np.random.default_rng(seed)
    initial = np.stack([box(rng, n=n)[rng.choice(n, n, replace=False)] for _ in range(batch)])
    goal = np.stack([box(rng, lift=0.03, n=n)[:n] for _ in range(batch)])
    return torch.from_numpy(initial).float(), torch.from_numpy(goal).float()


def test_scores_one_logit_per_point_whatever_the_point_order() -> None:
    torch.manual_seed(0)
    model = MPPredictor(TINY).eval()
    initial, goal = _clouds(128)
    with torch.no_grad():
        logits = model(initial, goal)
        assert logits.shape == (2, 128) and torch.isfinite(logits).all()
        perm = torch.randperm(128)
        permuted = model(initial[:, perm], goal[:, torch.randperm(128)])
    torch.testing.assert_close(permuted, logits[:, perm], rtol=0, atol=1e-4)
    assert logits.std() > 1e-3  # not a constant: the points are told apart
    # The encoder's per-layer outputs end in exactly the global feature `forward` returns.
    enc: PointConvEncoder = model.encoder
    with torch.no_grad():
        outs = enc.layer_outputs(initial)
        assert [o[1].shape[1] for o in outs] == [64, 16, 1]
        assert torch.equal(outs[-1][1].reshape(2, -1), enc(initial))
    with pytest.raises(ValueError, match="fp: need one MLP"):
        MPPredictorConfig(encoder=TINY_ENCODER, fp=((16,),))


def test_soft_target_is_a_distribution_peaked_at_the_nearest_point() -> None:
    rng = np.random.default_rng(0)
    cloud = torch.from_numpy(rng.uniform(-0.05, 0.05, (3, 200, 3)))
    point = torch.from_numpy(rng.uniform(-0.05, 0.05, (3, 3)))
    for sigma in (0.002, 0.01, 0.05):
        t = soft_target(cloud, point, sigma)
        assert t.shape == (3, 200) and (t >= 0).all()
        torch.testing.assert_close(t.sum(1), torch.ones(3, dtype=t.dtype))
        nearest = (cloud - point[:, None]).norm(dim=-1).argmin(1)
        assert torch.equal(t.argmax(1), nearest)
    sharp, wide = soft_target(cloud, point, 0.005), soft_target(cloud, point, 0.05)
    assert (sharp.max(1).values > wide.max(1).values).all()
    # Cross-entropy against itself is the entropy: KL 0.
    ce, kl = soft_cross_entropy(torch.log(sharp), sharp)
    torch.testing.assert_close(kl, torch.zeros(3), rtol=0, atol=1e-5)
    assert (ce > 0).all()
    with pytest.raises(ValueError, match="sigma"):
        soft_target(cloud, point, 0.0)
    with pytest.raises(ValueError, match="sigma"):
        MPPredictorTrainConfig(data=Path("d"), out=Path("o"), sigma=-1.0)


def _train_cfg(data: Path, out: Path, schedule: dict | None = None, **kw) -> MPPredictorTrainConfig:
    """Batches of 4, half the pairs held out, no progress bars; `schedule` sets more of the
    `Schedule` (over the predictor's own), `kw` the config's fields."""
    own = MPPredictorTrainConfig(data=data, out=out).schedule
    sch = {"batch_size": 4, "val_fraction": 0.5, **(schedule or {})}
    return MPPredictorTrainConfig(
        data=data,
        out=out,
        **{"model": TINY_1024, **kw},
        schedule=dataclasses.replace(own, **sch),
        compute=Compute(progress=False),
    )


def test_train_writes_a_predictor_checkpoint_the_selector_loads(
    tiny_box_data: Path, tmp_path: Path, monkeypatch
) -> None:
    from deformernet.commands.select_mp import main as main_select
    from deformernet.commands.train_mp_predictor import main as train_main
    from deformernet.data.dataset import TrajectoryStore
    from deformernet.geometry.io import write_cloud

    run = tmp_path / "pred"
    train_main(
        one_batch_train_args(tiny_box_data, run)
        + ["--model.encoder.num-points", "1024", "--model.encoder.npoints", "64", "16"]
        + ["--model.encoder.nsamples", "8", "8", "--model.encoder.mlps.0", "16"]
        + ["--model.encoder.mlps.1", "16", "--model.encoder.mlps.2", "32"]
        + ["--model.fp.0", "16", "--model.fp.1", "16", "--model.fp.2", "16", "--model.head", "16"]
    )
    config = json.loads((run / "best" / "config.json").read_text())
    assert config["role"] == "mp_predictor" and config["target"]["sigma_m"] == 0.01
    m = config["metrics"]
    for key in ("train_ce", "train_kl", "val_argmax_error_mm", "val_random_baseline_mm"):
        assert np.isfinite(m[key]), key
    assert m["val_nearest_point_mm"] <= m["val_argmax_error_mm"]
    assert (run / "last" / "model.safetensors").is_file() and (run / "metrics.csv").is_file()
    with pytest.raises(FileExistsError, match="--out"):
        train_main(["--data", str(tiny_box_data), "--out", str(run)])

    sel = load_predictor_selector(run)
    assert isinstance(sel, PredictorSelector)
    t = TrajectoryStore(tiny_box_data).trajectory(0)
    initial, goal = t.cloud[0].astype(np.float64), t.cloud[-1].astype(np.float64)
    candidates = candidates_from_cloud(initial, "ymin:40%")
    y_cut = initial[fixed_side_mask(initial, "ymin:40%"), 1].max()
    res = sel.select(MPInputs(initial_cloud=initial, goal_cloud=goal, candidates=candidates))
    assert np.array_equal(res.point, candidates[res.candidate_index])
    assert res.point[1] > y_cut  # never on the fixed side
    assert 0 < res.to_dict()["probability"] <= 1 and res.method == "predictor"
    # Sparse candidates (simulation's graspable vertices): still one of them.
    sparse = candidates[::37]
    res = sel.select(MPInputs(initial_cloud=initial, goal_cloud=goal, candidates=sparse))
    assert np.array_equal(res.point, sparse[res.candidate_index])

    write_cloud(tmp_path / "a.ply", initial)
    write_cloud(tmp_path / "b.ply", goal)
    out = main_select(
        ["--initial", str(tmp_path / "a.ply"), "--goal", str(tmp_path / "b.ply")]
        + ["--method", "predictor", "--checkpoint", str(run), "--fixed-side", "ymin:40%"]
        + ["--picture", str(tmp_path / "p.png")]
    )
    assert out["method"] == "predictor" and out["manipulation_point"][1] > y_cut
    # After a miss there: the next-best point, the re-grasp radius away at least.
    args = ["--initial", str(tmp_path / "a.ply"), "--goal", str(tmp_path / "b.ply"),
            "--checkpoint", str(run), "--fixed-side", "ymin:40%", "--picture", "None"]  # fmt: skip
    again = main_select([*args, "--exclude", *map(str, out["manipulation_point"])])
    gap = np.linalg.norm(np.subtract(again["raw_point"], out["manipulation_point"]))
    assert gap >= REGRASP_RADIUS_MM / 1e3 and again["excluded"] == [out["manipulation_point"]]
    with pytest.raises(ValueError, match="--exclude: needs finite x y z triples"):
        main_select([*args, "--exclude", "0.1", "0.2"])
    with pytest.raises(ValueError, match="mp_method regression: gives one point"):
        main_select([*args, "--method", "regression", "--checkpoint", str(tiny_regressor(tmp_path)),
                     "--exclude", *map(str, out["manipulation_point"])])  # fmt: skip
    sel, method, note = resolve_selector("predictor", "box", 5, predictor_checkpoint=run)
    assert method == "predictor" and isinstance(sel, PredictorSelector) and str(run) in note
    # auto takes a given predictor first, for any object type.
    _, method, _ = resolve_selector("auto", "cylinder", 5, predictor_checkpoint=run)
    assert method == "predictor"

    # Exported as the generalist (float16), it is what every object type finds shipped.
    from deformernet.commands.export_model import ExportConfig, export_model
    from deformernet.models import zoo

    assets = tmp_path / "assets"
    monkeypatch.setattr(zoo, "assets_dir", lambda: assets)
    dest = export_model(ExportConfig(run=run, object_type="generalist"))
    assert dest == assets / "mp_predictor" / "generalist"
    exported = json.loads((dest / "config.json").read_text())
    assert exported["role"] == "mp_predictor" and exported["model"] == "MPPredictor"
    assert exported["model_card"]["object_type"] == "generalist"
    assert shipped_predictor_checkpoint("hemisphere", 10) == dest
    sel, method, note = resolve_selector("auto", "hemisphere", 10)
    assert method == "predictor" and str(dest) in note
    half = sel.select(MPInputs(initial_cloud=initial, goal_cloud=goal, candidates=candidates))
    assert np.linalg.norm(half.point - res.point) < 0.05  # float16 copy of the same model


def test_overfitting_a_handful_of_examples_halves_the_loss(
    tiny_box_data: Path, tmp_path: Path
) -> None:
    import csv

    cfg = _train_cfg(
        tiny_box_data, tmp_path / "fit", schedule={"val_fraction": 0.0, "epochs": 12, "lr": 3e-3}
    )
    run = train_mp_predictor(cfg)
    rows = list(csv.DictReader(open(run / "metrics.csv")))
    kl = [float(r["train_kl"]) for r in rows]
    assert kl[-1] < 0.5 * kl[0], kl


def test_other_roles_are_refused(tiny_box_data: Path, tmp_path: Path, monkeypatch) -> None:
    from deformernet.models.deformernet import DEFORMERNET_ROLES, DeformerNet
    from deformernet.models.policy import load_policy

    reg = tiny_regressor(tmp_path)
    with pytest.raises(ValueError, match="role is 'mp_regressor'.*'mp_predictor' folder"):
        load_predictor_selector(reg)
    pred = MPPredictor(TINY).save_pretrained(tmp_path / "p")
    with pytest.raises(ValueError, match="role is 'mp_predictor'.*'mp_regressor' folder"):
        load_regression_selector(pred)
    with pytest.raises(ValueError, match="role is 'mp_predictor'.*'deformernet' folder"):
        load_policy(pred)
    with pytest.raises(ValueError, match="role is 'mp_predictor'"):
        DeformerNet.from_pretrained(pred, roles=DEFORMERNET_ROLES)  # what --init of train takes
    from deformernet.models import zoo

    monkeypatch.setattr(zoo, "assets_dir", lambda: tmp_path / "no_assets")
    assert shipped_predictor_checkpoint("box", 5) is None  # nothing shipped there
    with pytest.raises(FileNotFoundError, match="--mp-predictor"):
        resolve_selector("predictor", "box", 5)
    with pytest.raises(FileNotFoundError, match="nowhere: no such"):
        train_mp_predictor(_train_cfg(tiny_box_data, tmp_path / "r", init="nowhere"))


def test_evaluate_mp_runs_the_predictor_method(tmp_path: Path, monkeypatch) -> None:
    from deformernet.evaluation.manipulation_point import run_mp_evaluation, unavailable_methods

    torch.manual_seed(0)
    pred = MPPredictor(TINY).save_pretrained(tmp_path / "p")
    cfg = tiny_mp_eval_config(
        tmp_path, 1, grasp=GraspModels(mp_predictor=pred), methods=("oracle", "predictor")
    )
    res = run_mp_evaluation(cfg)
    assert list(res["methods"]) == ["oracle", "predictor"]
    assert res["methods"]["predictor"]["episodes"] == 1
    assert str(pred) in res["method_notes"]["predictor"]
    ep = next(e for e in res["episodes"] if e["method"] == "predictor")
    assert np.isfinite(ep["mp_error_mm"])
    # Without a model the default method list leaves the predictor out and says how to add one.
    from deformernet.models import zoo

    monkeypatch.setattr(zoo, "assets_dir", lambda: tmp_path / "no_assets")
    left = unavailable_methods(dataclasses.replace(cfg, grasp=GraspModels(), methods=None), {})
    assert "train-mp-predictor" in left["predictor"] and "--mp-predictor" in left["predictor"]


def test_init_takes_the_encoder_of_a_displacement_model(
    tiny_box_data: Path, tmp_path: Path
) -> None:
    from deformernet.models.config import DeformerNetConfig
    from deformernet.models.deformernet import DeformerNet

    torch.manual_seed(3)
    enc = dataclasses.replace(TINY_ENCODER, num_points=1024, mlps=((16,), (24,), (40,)))
    source = DeformerNet(DeformerNetConfig(encoder=enc, head=(16,)))
    src = source.save_pretrained(tmp_path / "displacement_model")
    cfg = _train_cfg(tiny_box_data, tmp_path / "init", init=str(src), schedule=ONE_STEP)
    run = train_mp_predictor(cfg)
    model = MPPredictor.from_pretrained(run / "last")
    config = model.info
    assert model.cfg.encoder == enc and config["architecture"]["encoder"]["mlps"][2] == [40]
    for name, value in source.encoder.state_dict().items():  # lr 1e-12: one step leaves them
        torch.testing.assert_close(model.encoder.state_dict()[name], value, rtol=0, atol=1e-6)


def _one_step_predictor(data: Path, tmp_path: Path) -> tuple[Path, MPPredictor]:
    """(a one-arm predictor run trained one step on `data`, its last/ loaded)."""
    first = train_mp_predictor(
        _train_cfg(data, tmp_path / "first", schedule={"epochs": 1, "max_steps_per_epoch": 1})
    )
    return first, MPPredictor.from_pretrained(first / "last")


def test_init_from_a_predictor_fine_tunes_the_whole_model(
    tiny_box_data: Path, tmp_path: Path
) -> None:
    first, source = _one_step_predictor(tiny_box_data, tmp_path)
    cfg = _train_cfg(tiny_box_data, tmp_path / "tuned", init=str(first), schedule=ONE_STEP)
    run = train_mp_predictor(cfg)
    model = MPPredictor.from_pretrained(run / "last")
    assert model.cfg == source.cfg
    for name, value in source.state_dict().items():  # lr 1e-12: one step leaves every weight
        torch.testing.assert_close(model.state_dict()[name], value, rtol=0, atol=1e-6)


def test_several_datasets_are_read_as_one(tiny_box_data: Path, tmp_path: Path) -> None:
    from deformernet.training.mp_regressor import open_mp_datasets

    one_train, one_val, _ = open_mp_datasets(tiny_box_data, 0.5, 0)
    train, val, summary = open_mp_datasets([tiny_box_data, tiny_box_data], 0.5, 0)
    assert len(train) == 2 * len(one_train) and len(val) == 2 * len(one_val)
    assert summary["examples"] == {"train": len(train), "val": len(val)}
    assert len(summary["datasets"]) == 2
    torch.testing.assert_close(train[len(one_train)]["goal"], one_train[0]["goal"])
    cfg = _train_cfg(tiny_box_data, tmp_path / "two")
    assert MPPredictorTrainConfig(data=(tiny_box_data, tiny_box_data), out=tmp_path / "x").data == (
        tiny_box_data,
        tiny_box_data,
    )
    assert cfg.data == (tiny_box_data,)
    with pytest.raises(ValueError, match="data"):
        MPPredictorTrainConfig(data=(), out=tmp_path / "x")


def test_a_mixed_dataset_is_summarised_by_its_families() -> None:
    from deformernet.training.mp_regressor import _object_summary

    mixed = {"shape": "box", "stiffness": 5, "mix": {"families": ["cylinder"]}}
    assert _object_summary(mixed) == {
        "families": ["cylinder"],
        "shape": None,
        "stiffness_kpa": None,
    }
    one = {"shape": "hemisphere", "stiffness": 10, "mix": {"families": []}}
    assert _object_summary(one) == {"shape": "hemisphere", "stiffness_kpa": 10}
    assert _object_summary({"shape": "box", "stiffness": 1}) == {"shape": "box", "stiffness_kpa": 1}


def test_the_predictor_names_the_next_best_point_away_from_those_tried() -> None:
    """A re-grasp after a miss: the best-scoring graspable point at least `exclude_radius`
    from every tried one, the scores unchanged; nothing left -> NoPointLeft, not a repeat."""
    from deformernet.control.manipulation_point import MPInputs, NoPointLeft

    torch.manual_seed(0)
    sel = PredictorSelector(MPPredictor(TINY))
    assert sel.ranks
    rng = np.random.default_rng(4)
    initial, goal = box(rng)[::8], box(rng, lift=0.04)[::8]
    inputs = MPInputs(initial_cloud=initial, goal_cloud=goal, candidates=initial[initial[:, 1] > 0])
    first = sel.select(inputs)
    second = sel.select(dataclasses.replace(inputs, exclude=first.point[None], exclude_radius=0.02))
    assert np.linalg.norm(second.raw_point - first.point) >= 0.02
    assert second.details["excluded_points"] > 0
    assert second.details["score"] <= first.details["score"]
    third = sel.select(
        dataclasses.replace(
            inputs, exclude=np.stack([first.point, second.point]), exclude_radius=0.02
        )
    )
    assert min(np.linalg.norm(third.raw_point - p) for p in (first.point, second.point)) >= 0.02
    # The same scores: the second choice is the best graspable point outside the first's disc.
    from scipy.spatial import cKDTree

    pts, logits = sel.scores(initial, goal)
    graspable = np.zeros(len(pts), dtype=bool)
    graspable[cKDTree(pts).query(inputs.candidates)[1]] = True
    far = np.linalg.norm(pts - first.point, axis=1) >= 0.02
    assert second.details["score"] == pytest.approx(float(logits[graspable & far].max()))
    assert first.details["score"] == pytest.approx(float(logits[graspable].max()))
    with pytest.raises(NoPointLeft, match="within 1000 mm"):
        sel.select(dataclasses.replace(inputs, exclude=first.point[None], exclude_radius=1.0))


TINY_TWO = dataclasses.replace(TINY_1024, arms=2)


@pytest.fixture(scope="module")
def two_arm_data(tmp_path_factory) -> Path:
    """2 pairs x 2 targets of 150-vertex boxes, grasped and moved by two arms."""
    from deformernet.sim.world import WorldConfig
    from tests.training._helpers import tiny_dataset

    world = WorldConfig(hold_time=0.2, settle_time=0.5, arms=2)
    return tiny_dataset(tmp_path_factory, "two", world=world)


def test_a_two_arm_predictor_gives_two_logits_per_point() -> None:
    torch.manual_seed(0)
    model = MPPredictor(dataclasses.replace(TINY, arms=2)).eval()
    initial, goal = _clouds(128)
    with torch.no_grad():
        out = model(initial, goal)
    assert out.shape == (2, 128, 2) and torch.isfinite(out).all()
    with pytest.raises(ValueError, match="arms"):
        dataclasses.replace(TINY, arms=3)


def test_the_pair_loss_takes_the_better_assignment_of_channels_to_points() -> None:
    from deformernet.training.mp_predictor import argmax_errors, predictor_loss

    cloud = torch.linspace(0, 0.2, 21).view(1, 21, 1).expand(1, 21, 3).clone()  # 10 mm steps
    points = cloud[:, [3, 15]]  # [1, 2, 3]
    logits = torch.full((1, 21, 2), -20.0)
    logits[0, 15, 0] = logits[0, 3, 1] = 20.0  # channel 0 on the second point, 1 on the first
    ce, kl = predictor_loss(logits, cloud, points, 0.01)
    ce_swapped, _ = predictor_loss(logits, cloud, points.flip(1), 0.01)
    torch.testing.assert_close(ce, ce_swapped)
    straight = [
        soft_cross_entropy(logits[..., c], soft_target(cloud, points[:, 1 - c], 0.01))[0]
        for c in range(2)
    ]
    torch.testing.assert_close(ce, (straight[0] + straight[1]) / 2)
    assert float(kl) >= -1e-6
    arg, rnd, near = argmax_errors(logits, cloud, points)
    assert float(arg) == pytest.approx(0.0) and float(near) == pytest.approx(0.0)
    logits[0, 15, 0], logits[0, 16, 0] = -20.0, 20.0  # one point off by one step
    assert float(argmax_errors(logits, cloud, points)[0]) == pytest.approx(np.sqrt(3) * 0.01 / 2)
    one, _ = predictor_loss(logits[..., 1], cloud, points[:, 0], 0.01)
    torch.testing.assert_close(
        one, soft_cross_entropy(logits[..., 1], soft_target(cloud, points[:, 0], 0.01))[0]
    )


def test_a_two_arm_predictor_trains_from_a_one_arm_one(
    tiny_box_data: Path, two_arm_data: Path, tmp_path: Path
) -> None:
    first, source = _one_step_predictor(tiny_box_data, tmp_path)
    cfg = _train_cfg(
        two_arm_data, tmp_path / "two", init=str(first), schedule=ONE_STEP, model=TINY_TWO
    )
    run = train_mp_predictor(cfg)
    model = MPPredictor.from_pretrained(run / "last").eval()
    assert model.cfg.arms == 2 and model.cfg.encoder == source.cfg.encoder
    config = json.loads((run / "last" / "config.json").read_text())
    assert "two logits per initial point" in config["outputs"]
    assert "manipulation_point2" in config["data"]["label"]
    for key in ("train_ce", "val_argmax_error_mm", "val_random_baseline_mm"):
        assert np.isfinite(config["metrics"][key]), key
    initial, goal = _clouds(1024, batch=1)
    with torch.no_grad():
        one, two = source.eval()(initial, goal), model(initial, goal)
    for c in range(2):  # lr 1e-12: both channels are still the one-arm scores
        torch.testing.assert_close(two[..., c], one, rtol=0, atol=1e-4)
    # a two-arm predictor given to --init fine-tunes as two-arm without --model.arms
    again = train_mp_predictor(
        _train_cfg(two_arm_data, tmp_path / "again", init=str(run), schedule=ONE_STEP)
    )
    tuned = MPPredictor.from_pretrained(again / "last")
    assert tuned.cfg == model.cfg
    for name, value in model.state_dict().items():
        torch.testing.assert_close(tuned.state_dict()[name], value, rtol=0, atol=1e-6)


def test_a_two_arm_predictor_refuses_one_arm_data(tiny_box_data: Path, tmp_path: Path) -> None:
    cfg = _train_cfg(tiny_box_data, tmp_path / "two", model=TINY_TWO)
    with pytest.raises(ValueError, match="manipulation_point2: one-arm data"):
        train_mp_predictor(cfg)
