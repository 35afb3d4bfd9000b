"""Manipulation-point selection: the keypoint heuristic, snapping, fixed side, the regressor,
`select-mp`, the servo evaluation's `mp_method` and `evaluate mp` at tiny scale."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from deformernet.config import to_dict
from deformernet.control.config import REGRASP_RADIUS_MM, GraspChoice, GraspModels
from deformernet.control.manipulation_point import (
    KeypointSelector,
    MPInputs,
    OracleSelector,
    RandomSelector,
    RegressionSelector,
    load_keypoint_selector,
    load_regression_selector,
    resolve_selector,
    shipped_regressor_checkpoint,
)
from deformernet.models.config import DeformerNetConfig, KeypointConfig
from deformernet.models.deformernet import DeformerNet, MPRegressor
from deformernet.models.grasp import (
    candidates_from_cloud,
    fixed_side_mask,
    keypoint_heuristic,
    snap_to_candidates,
)
from deformernet.models.keypoints import KeypointNet, PinholeView, organize_cloud
from tests.control._helpers import (
    FREE_Y,
    TINY_ENCODER,
    box,
    one_batch_train_args,
    tiny_mp_eval_config,
    tiny_regressor,
)

torch.set_num_threads(1)
VIEW = PinholeView()


@pytest.fixture(autouse=True)
def _in_tmp_dir(tmp_path, monkeypatch):
    """MuJoCo appends its warnings to MUJOCO_LOG.TXT in the working directory: keep it there."""
    monkeypatch.chdir(tmp_path)


def tiny_keypoint_model(tmp_path: Path, seed: int = 0) -> Path:
    torch.manual_seed(seed)
    cfg = KeypointConfig(num_keypoints=8, image_size=32, widths=(8, 16), center=(0, 0, 0.03))
    return KeypointNet(cfg).save_pretrained(tmp_path / "kp", {"camera": to_dict(VIEW)})


# -- the heuristic ---------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_heuristic_returns_a_point_in_the_region_that_moved(seed: int) -> None:
    rng = np.random.default_rng(seed)
    k = 40
    kp = np.column_stack(
        [rng.uniform(-0.04, 0.04, k), rng.uniform(-0.07, 0.07, k), np.full(k, 0.035)]
    )
    t = np.clip((kp[:, 1] - FREE_Y) / (0.07 - FREE_Y), 0, 1)
    goal = kp + np.outer(t, [0.0, 0.01, 0.04]) + rng.normal(0, 3e-4, (k, 3))
    point, chosen, disp = keypoint_heuristic(kp, goal, top_m=5)
    assert point[1] > FREE_Y
    assert (kp[chosen, 1] > FREE_Y).all()
    mag = np.linalg.norm(disp, axis=1)
    rest = np.setdiff1d(np.arange(k), chosen)
    assert mag[chosen].min() >= mag[rest].max()  # the M that moved most
    # Weighted: the keypoints that moved most pull hardest, so the point lies past their plain
    # mean towards the free end.
    assert point[1] >= kp[chosen, 1].mean() - 1e-12
    cand = box(rng)[:3000]
    cand = cand[~fixed_side_mask(cand, "ymin:25%")]
    snapped, i = snap_to_candidates(point, cand)
    assert np.array_equal(snapped, cand[i]) and snapped[1] > FREE_Y - 0.005


def test_keypoint_selector_pipeline_finds_the_moving_end(tmp_path: Path) -> None:
    """Organize -> detect -> 3D lookup -> heuristic -> snap, with a detector that reports a fixed
    pixel grid on the object (static keypoints): only the moved end changes its 3D points."""

    from deformernet.models.keypoints import keypoint_positions

    class GridNet(KeypointNet):
        uv = np.zeros((0, 2))

        def detect(self, organized):
            return self.uv, keypoint_positions(organized, self.uv)

    rng = np.random.default_rng(0)
    initial, goal = box(rng), box(rng, lift=0.04)
    inputs = MPInputs(
        initial_cloud=initial,
        goal_cloud=goal,
        candidates=candidates_from_cloud(initial, "ymin:30%"),
        initial_organized=organize_cloud(initial, VIEW, 64),
        goal_organized=organize_cloud(goal, VIEW, 64),
    )
    rows, cols = np.nonzero(np.any(inputs.initial_organized != 0, -1))
    net = GridNet(KeypointConfig(num_keypoints=200, image_size=64, widths=(4, 4)))
    net.uv = np.column_stack([cols, rows])[::2].astype(float)
    sel = KeypointSelector(net, top_m=10)
    res = sel.select(inputs)
    assert res.point[1] > FREE_Y, res.point
    assert any(np.array_equal(res.point, c) for c in inputs.candidates)
    d = res.to_dict()
    assert len(d["selected_keypoints"]) == 10 and d["snap_distance_mm"] >= 0


def test_every_selector_returns_a_candidate_never_on_the_fixed_side(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    initial, goal = box(rng)[::4], box(rng, lift=0.04)[::4]
    fixed = fixed_side_mask(initial, "ymin:40%")
    candidates = candidates_from_cloud(initial, "ymin:40%")
    assert len(candidates) == (~fixed).sum() > 0
    y_cut = initial[fixed, 1].max()
    selectors = [
        load_keypoint_selector(tiny_keypoint_model(tmp_path)),  # organizes via its camera
        load_regression_selector(tiny_regressor(tmp_path)),
        RandomSelector(seed=0),
        OracleSelector(np.array([0.0, -0.06, 0.035])),  # the oracle's point on the fixed end
    ]
    assert isinstance(selectors[1], RegressionSelector)
    inputs = MPInputs(initial_cloud=initial, goal_cloud=goal, candidates=candidates)
    for sel in selectors:
        for _ in range(3):
            res = sel.select(inputs)
            assert any(np.array_equal(res.point, c) for c in candidates), sel.method
            assert res.point[1] > y_cut, sel.method
            assert np.array_equal(res.point, candidates[res.candidate_index])
            assert np.isfinite(res.raw_point).all()


def test_only_ranking_methods_re_grasp_elsewhere(tmp_path: Path) -> None:
    """`exclude` (points already tried): random draws away from them; the methods with one
    answer refuse it rather than return the same point again."""
    from deformernet.control.manipulation_point import NoPointLeft

    rng = np.random.default_rng(2)
    initial, goal = box(rng)[::4], box(rng, lift=0.04)[::4]
    candidates = candidates_from_cloud(initial, "ymin:40%")
    tried = candidates[:3]
    inputs = MPInputs(initial, goal, candidates, exclude=tried, exclude_radius=0.01)
    random = RandomSelector(seed=0)
    assert random.ranks
    for _ in range(20):
        p = random.select(inputs).point
        assert np.linalg.norm(tried - p, axis=1).min() >= 0.01
    with pytest.raises(NoPointLeft, match="random: every candidate lies within 500 mm"):
        random.select(dataclasses.replace(inputs, exclude_radius=0.5))
    with pytest.raises(ValueError, match="exclude_radius: must be positive"):
        random.select(dataclasses.replace(inputs, exclude_radius=0.0))
    for sel in (
        load_regression_selector(tiny_regressor(tmp_path)),
        load_keypoint_selector(tiny_keypoint_model(tmp_path)),
        OracleSelector(np.array([0.0, 0.05, 0.035])),
    ):
        assert not sel.ranks
        sel.select(dataclasses.replace(inputs, exclude=None))  # one point: fine
        with pytest.raises(ValueError, match=f"mp_method {sel.method}: gives one point"):
            sel.select(inputs)


class _ScriptedPredictor:
    """A `PredictorSelector` whose scored points and logits are given (no network)."""

    def __init__(self, pts: np.ndarray, logits: np.ndarray) -> None:
        from deformernet.control.manipulation_point import PredictorSelector

        self.sel = PredictorSelector.__new__(PredictorSelector)
        self.sel.scores = lambda initial, goal: (pts, logits)


def test_a_predictor_regrasp_never_answers_near_a_tried_point() -> None:
    """The exclusion holds for the candidate answered, not only for the scored point: where
    the view covers the surface sparsely, a scored point 30 mm from the tried grasp can own
    that very candidate. The re-grasp answers one of its far candidates, then the next
    scored point's, and NoPointLeft when every candidate lies near a tried one."""
    from deformernet.control.manipulation_point import NoPointLeft

    x = lambda v: [v, 0.0, 0.0]  # noqa: E731
    pts = np.array([x(-0.05), x(0.03), x(0.2)])
    sel = _ScriptedPredictor(pts, np.array([1.0, 5.0, 0.0])).sel
    cand = np.array([x(0.0), x(0.065), x(0.2)])  # C0 and C1 belong to the best point, P1
    cloud = np.zeros((8, 3))
    tried = [sel.select(MPInputs(cloud, cloud, cand)).point]
    assert np.array_equal(tried[0], cand[0])  # P1's nearest candidate, 30 mm from P1
    for expected in (1, 2):
        got = sel.select(MPInputs(cloud, cloud, cand, exclude=np.array(tried)))
        assert got.candidate_index == expected, (expected, got)
        assert min(np.linalg.norm(got.point - t) for t in tried) >= REGRASP_RADIUS_MM / 1e3
        tried.append(got.point)
    with pytest.raises(NoPointLeft):
        sel.select(MPInputs(cloud, cloud, cand[:2], exclude=np.array(tried)))


def test_the_default_regrasp_can_try_the_neighbouring_vertex() -> None:
    """Graspable vertices 15 mm apart (a large thin box): after a grasp one vertex off, the
    default radius lets the re-grasp try the next vertex, the best-scored one left; 25 mm
    would skip it for a worse point farther away."""
    x = lambda v: [v, 0.0, 0.0]  # noqa: E731
    cand = np.array([x(0.0), x(0.015), x(0.03), x(0.045)])
    sel = _ScriptedPredictor(cand, np.array([5.0, 4.0, 1.0, 3.0])).sel
    cloud = np.zeros((8, 3))
    first = sel.select(MPInputs(cloud, cloud, cand))
    assert first.candidate_index == 0
    again = MPInputs(cloud, cloud, cand, exclude=first.point[None])
    assert again.exclude_radius == REGRASP_RADIUS_MM / 1e3 < 0.015
    assert sel.select(again).candidate_index == 1
    wide = dataclasses.replace(again, exclude_radius=0.025)
    assert sel.select(wide).candidate_index == 3


def test_fixed_side_specifications() -> None:
    pts = np.column_stack([np.linspace(0, 1, 11), np.linspace(-1, 1, 11), np.zeros(11)])
    assert fixed_side_mask(pts, "y<0").sum() == 5
    assert fixed_side_mask(pts, "x>=0.85").sum() == 2
    assert fixed_side_mask(pts, "ymin:25%").sum() == 3  # y < -0.5
    assert fixed_side_mask(pts, "xmax:5%").sum() == 1
    assert fixed_side_mask(pts, "y<-0.5, xmax:5%").sum() == 4
    assert len(candidates_from_cloud(pts, None)) == 11
    for bad in ("", "left", "q<1", "ymin:150%"):
        with pytest.raises(ValueError, match="fixed side"):
            fixed_side_mask(pts, bad)
    with pytest.raises(ValueError, match="covers the whole"):
        candidates_from_cloud(pts, "x<2")


def test_bad_inputs_fail_clearly(tmp_path: Path) -> None:
    pts = np.random.default_rng(0).uniform(-0.05, 0.05, (100, 3))
    with pytest.raises(ValueError, match="candidates"):
        snap_to_candidates(np.zeros(3), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="not finite"):
        snap_to_candidates(np.array([0.0, np.nan, 0.0]), pts)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        keypoint_heuristic(np.zeros((4, 2)), np.zeros((4, 2)), 1)
    with pytest.raises(ValueError, match="must match"):
        keypoint_heuristic(np.zeros((4, 3)), np.zeros((5, 3)), 1)
    with pytest.raises(ValueError, match="top_m"):
        keypoint_heuristic(np.zeros((4, 3)), np.zeros((4, 3)), 5)
    bad = pts.copy()
    bad[3, 1] = np.nan
    reg = load_regression_selector(tiny_regressor(tmp_path))
    with pytest.raises(ValueError, match="goal cloud: 1 of 100 points are NaN"):
        reg.select(MPInputs(pts, bad, pts))
    with pytest.raises(ValueError, match="initial cloud: has 5 distinct points.*at least 64"):
        reg.select(MPInputs(pts[:5], pts, pts))  # the same check as predict and servo
    kp = load_keypoint_selector(tiny_keypoint_model(tmp_path))
    with pytest.raises(ValueError, match="no pixel is on the object"):
        kp.select(MPInputs(pts, pts, pts, np.zeros((32, 32, 3)), np.zeros((32, 32, 3))))
    with pytest.raises(ValueError, match="top_m"):
        KeypointSelector(kp.model, top_m=99)
    with pytest.raises(FileNotFoundError, match="missing"):
        load_keypoint_selector(tmp_path / "missing")
    with pytest.raises(ValueError, match="role is 'mp_regressor'.*'keypoints' folder"):
        load_keypoint_selector(tmp_path / "reg")
    with pytest.raises(ValueError, match="role is 'keypoints'.*'mp_regressor' folder"):
        load_regression_selector(tmp_path / "kp")
    plain = DeformerNet(DeformerNetConfig(TINY_ENCODER)).save_pretrained(tmp_path / "plain")
    with pytest.raises(ValueError, match="role is 'deformernet'.*'mp_regressor' folder"):
        load_regression_selector(plain)
    with pytest.raises(ValueError, match="mp_method"):
        resolve_selector("best", "box", 5)
    with pytest.raises(FileNotFoundError, match="mp-regressor"):
        resolve_selector("regression", "hemisphere", 5)  # none given, none ships


def test_auto_uses_a_model_and_never_the_oracle(tmp_path: Path, monkeypatch) -> None:
    import deformernet.control.manipulation_point as mp_module

    kp = tiny_keypoint_model(tmp_path)
    sel, method, note = resolve_selector("auto", "box", 5, keypoint_checkpoint=kp)
    assert method == "keypoint" and isinstance(sel, KeypointSelector) and "keypoint" in note
    # With nothing shipped and nothing given, auto refuses and names the oracle as an option.
    monkeypatch.setattr(mp_module, "shipped_checkpoint", lambda shape, k, kind: None)
    monkeypatch.setattr(mp_module, "shipped_generalist", lambda kind: None)
    with pytest.raises(FileNotFoundError, match="no grasp model for cylinder 5 kPa.*--mp-method"):
        resolve_selector("auto", "cylinder", 5)
    reg = tiny_regressor(tmp_path)
    sel, method, note = resolve_selector("auto", "cylinder", 5, regressor_checkpoint=reg)
    assert method == "regression" and isinstance(sel, RegressionSelector) and str(reg) in note
    sel, method, _ = resolve_selector("auto", "cylinder", 5, kp, reg)  # keypoints come first
    assert method == "keypoint"
    sel, method, _ = resolve_selector("oracle", "cylinder", 5)  # only when named
    assert sel is None and method == "oracle"
    with pytest.raises(FileNotFoundError, match="no regressor for cylinder 5 kPa"):
        resolve_selector("regression", "cylinder", 5)


def test_auto_is_the_dense_predictor_for_every_type_and_the_generalist_for_given_objects(
    monkeypatch,
) -> None:
    import deformernet.control.manipulation_point as mp_module
    from deformernet.models.zoo import shipped_generalist

    generalist = shipped_generalist("mp_predictor")
    for shape, k in (("box", 5), ("cylinder", 1), ("hemisphere", 10)):
        # box 5 kPa ships a regressor too: auto no longer prefers it (it cannot re-grasp)
        method, req = mp_module.auto_method(mp_module.SelectorRequest(shape, k))
        assert method == "predictor" and req.predictor_checkpoint == generalist
    own = Path("/models/box_5kpa_predictor")
    monkeypatch.setattr(
        mp_module, "shipped_checkpoint", lambda s, k, kind: own if kind == "mp_predictor" else None
    )
    _, req = mp_module.auto_method(mp_module.SelectorRequest("box", 5))
    assert req.predictor_checkpoint == own  # the type's own predictor, for the primitive
    _, req = mp_module.auto_method(mp_module.SelectorRequest("box", 5, generic=True))
    assert req.predictor_checkpoint == generalist  # --object given: the generalist serves it


# -- regressor data and training, select-mp ---------------------------------------------------


def test_regressor_examples_pair_the_initial_view_with_every_later_shape(
    tiny_box_data: Path,
) -> None:
    import h5py

    from deformernet.data.dataset import TrajectoryStore
    from deformernet.training.mp_regressor import ManipulationPointPairs, open_mp_datasets

    store = TrajectoryStore(tiny_box_data)
    every = ManipulationPointPairs(store)
    final = ManipulationPointPairs(store, goals="final")
    assert len(every) == sum(c.n_checkpoints - 1 for c in store.chunks)
    assert len(final) == sum(len(c.traj_index) for c in store.chunks)
    for i in (0, len(every) - 1):
        ci, row, goal = every.examples[i]
        c = store.chunks[ci]
        assert row == c.traj_start[np.argmin(c.traj_index)] and goal != row
        with h5py.File(c.path) as f:
            mp = f["grasp/manipulation_point"][()]
        item = every[i]
        centroid = item["cloud"].double().mean(0).numpy()
        np.testing.assert_allclose(item["dx"].numpy(), mp - centroid, atol=1e-6)
        # The initial view is the grasped, un-deformed object: the grasp sits on its surface.
        assert np.linalg.norm(item["cloud"].numpy() - mp, axis=1).min() < 0.01
    train, val, summary = open_mp_datasets(tiny_box_data, 0.5, 0)
    assert summary["pairs"] == {"train": 1, "val": 1}
    assert {e[0] for e in train.examples}.isdisjoint({e[0] for e in val.examples})


def test_train_regressor_then_select_mp_from_files(
    tiny_box_data: Path, tmp_path: Path, capsys
) -> None:
    from deformernet.commands.select_mp import main as main_select
    from deformernet.commands.train_mp_regressor import main as train_main
    from deformernet.data.dataset import TrajectoryStore
    from deformernet.geometry.io import read_cloud, write_cloud

    run = tmp_path / "reg_run"
    train_main(one_batch_train_args(tiny_box_data, run))
    config = json.loads((run / "best" / "config.json").read_text())
    assert config["role"] == "mp_regressor"
    assert "val_mean_error_mm" in config["metrics"]
    assert (run / "metrics.csv").is_file()
    capsys.readouterr()

    t = TrajectoryStore(tiny_box_data).trajectory(0)
    write_cloud(tmp_path / "a.ply", t.cloud[0])
    write_cloud(tmp_path / "b.ply", t.cloud[-1])
    initial = read_cloud(tmp_path / "a.ply").points
    y_cut = initial[fixed_side_mask(initial, "ymin:30%"), 1].max()
    kp = tiny_keypoint_model(tmp_path)
    base = ["--initial", str(tmp_path / "a.ply"), "--goal", str(tmp_path / "b.ply")]
    for extra in (
        ["--method", "keypoint", "--checkpoint", str(kp)],
        ["--method", "regression", "--checkpoint", str(run)],
    ):
        pic = tmp_path / f"sel_{extra[1]}.png"
        main_select(base + extra + ["--fixed-side", "ymin:30%", "--picture", str(pic)])
        out = json.loads(capsys.readouterr().out)
        p = np.array(out["manipulation_point"])
        assert np.linalg.norm(initial - p, axis=1).min() < 1e-9  # a point of the initial cloud
        assert p[1] > y_cut  # never on the fixed side
        assert pic.stat().st_size > 10_000
    assert len(out["manipulation_point_mm"]) == 3 and out["fixed_side"] == "ymin:30%"
    with pytest.raises(FileNotFoundError, match="initial"):
        main_select(["--initial", str(tmp_path / "no.ply"), "--goal", str(tmp_path / "b.ply")])


def test_regressor_init_starts_from_a_displacement_model(
    tiny_box_data: Path, tmp_path: Path
) -> None:
    """--init adopts the checkpoint's (non-default) architecture and starts from its weights."""
    from deformernet.commands.train_mp_regressor import main as train_main

    torch.manual_seed(3)
    encoder = dataclasses.replace(TINY_ENCODER, num_points=1024)  # the dataset's clouds
    source = DeformerNet(DeformerNetConfig(encoder=encoder, head=(16,)))
    src = source.save_pretrained(tmp_path / "displacement_model")
    run = tmp_path / "reg_init"
    train_main(
        ["--data", str(tiny_box_data), "--out", str(run), "--init", str(src), "--epochs", "1"]
        + ["--batch-size", "4", "--max-steps-per-epoch", "1", "--lr", "1e-12", "--no-progress"]
    )
    resolved = json.loads((run / "resolved_config.json").read_text())["config"]
    assert resolved["init"] == str(src)
    assert resolved["model"]["head"] == [16]
    assert resolved["model"]["encoder"]["npoints"] == [64, 16]
    trained = MPRegressor.from_pretrained(run / "last")
    for name, value in source.state_dict().items():  # lr 1e-12: one step leaves the weights
        torch.testing.assert_close(trained.state_dict()[name], value, rtol=0, atol=1e-6)
    wide = DeformerNet(DeformerNetConfig(encoder=encoder, head=(16,), out_dim=6)).save_pretrained(
        tmp_path / "six_outputs"
    )
    with pytest.raises(ValueError, match="6 outputs, need 3"):
        train_main(
            ["--data", str(tiny_box_data), "--out", str(tmp_path / "r6"), "--init", str(wide)]
        )
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
        train_main(
            ["--data", str(tiny_box_data), "--out", str(tmp_path / "r7"), "--init", "nowhere"]
        )


# -- in the servo evaluations -------------------------------------------------------------------


def test_generalization_grasps_the_selected_point(tmp_path: Path) -> None:
    from deformernet.evaluation.generalization import run_generalization
    from tests.evaluation._helpers import tiny_generalization_config

    cfg = tiny_generalization_config(tmp_path / "gen", 2, grasp=GraspChoice(mp_method="random"))
    res = run_generalization(cfg, policies={"box": lambda c, g: np.zeros(3)})
    ep = res["episodes"][0]
    assert ep["mp_method"] == "random" and res["manipulation_point"].startswith("random")
    assert ep["mp_error_mm"] == pytest.approx(
        1000 * np.linalg.norm(np.subtract(ep["grasp_point"], ep["manipulation_point"]))
    )


def test_evaluate_mp_at_tiny_scale_writes_the_results(tmp_path: Path) -> None:
    from deformernet.evaluation.manipulation_point import run_mp_evaluation

    seen: list[MPInputs] = []
    kp = load_keypoint_selector(tiny_keypoint_model(tmp_path))
    real_select = kp.select

    def spy(inputs: MPInputs):
        seen.append(inputs)
        return real_select(inputs)

    kp.select = spy
    cfg = tiny_mp_eval_config(tmp_path, 4, grasp=GraspModels(mp_regressor=tiny_regressor(tmp_path)))
    res = run_mp_evaluation(cfg, selectors={"keypoint": kp})
    data = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert set(data["methods"]) == {"oracle", "keypoint", "regression", "predictor", "random"}
    for m, v in data["methods"].items():
        for key in ("success_rate", "median_final_chamfer_mm", "median_mp_error_mm"):
            assert v[key] is not None and np.isfinite(v[key]), (m, key)
        assert v["episodes"] == 1
    assert data["methods"]["oracle"]["median_mp_error_mm"] == 0.0
    oracle = next(e for e in res["episodes"] if e["method"] == "oracle")
    assert oracle["final_chamfer_mm"] < oracle["initial_chamfer_mm"]
    # The keypoint method saw clouds and organized images only (and the candidates).
    assert len(seen) == 1 and seen[0].initial_organized.shape[-1] == 3
    assert seen[0].goal_organized is not None
    for f in ("results.csv", "final_chamfer_by_method.png", "mp_error_by_method.png"):
        assert (tmp_path / "ev" / f).stat().st_size > 0


def test_the_shipped_regressor_grasps_near_the_point_that_made_the_goal() -> None:
    """On goals it has never seen (not the training or evaluation seeds), the shipped box
    regressor picks points far closer to the oracle's than a random graspable point does."""
    from deformernet.evaluation.episodes import goal_episodes
    from deformernet.sim.world import SimWorld

    path = shipped_regressor_checkpoint("box", 5)
    assert path is not None, "the box 5 kPa manipulation-point regressor should ship"
    reg, rnd = load_regression_selector(path), RandomSelector(seed=0)  # checks the role
    world = SimWorld()
    errors: dict[str, list[float]] = {"regression": [], "random": []}
    try:
        for ep in goal_episodes(world, "box", 5, True, 2, 4, seed=8080):
            for name, sel in (("regression", reg), ("random", rnd)):
                point = sel.select(ep.mp_inputs()).point
                assert np.linalg.norm(ep.candidates - point, axis=1).min() < 1e-12
                errors[name].append(1000 * np.linalg.norm(point - ep.manipulation_point))
    finally:
        world.close()
    med = {k: float(np.median(v)) for k, v in errors.items()}
    assert med["regression"] < 25.0, med
    assert med["regression"] < 0.5 * med["random"], med


def test_evaluate_mp_defaults_leave_out_methods_without_a_model(tmp_path: Path) -> None:
    """No --methods and no keypoint model anywhere: the keypoint method is left out and named."""
    from deformernet.evaluation.manipulation_point import run_mp_evaluation

    cfg = tiny_mp_eval_config(tmp_path, 1)
    res = run_mp_evaluation(cfg)
    # a box regressor and the generalist predictor ship
    assert list(res["methods"]) == ["oracle", "regression", "predictor", "random"]
    assert "train-keypoints" in res["methods_left_out"]["keypoint"]
    assert "--keypoint-checkpoint" in res["methods_left_out"]["keypoint"]
