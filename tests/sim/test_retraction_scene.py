"""The retraction scene: kidney asset, tissue resting on it, env, loop, commands, data option."""

import json

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import deformernet.envs  # noqa: F401  (registers the envs)
from deformernet.control.retraction import GoalPointOracle, Plane, Retraction
from deformernet.robots.sim import SimCamera, SimRobot
from deformernet.sim import retraction_scene as rs
from deformernet.sim.objects import TISSUE_DIMS, ObjectParams
from deformernet.sim.world import SimWorld

TV = 200  # coarse tissue mesh for speed (~210 vertices)


@pytest.fixture(scope="module")
def world():
    w = SimWorld(rs.retraction_world_config())
    w.reset(rs.tissue_params(target_vertices=TV), seed=0)
    yield w
    w.close()


def test_shipped_kidney_is_our_generated_mesh():
    v, f = rs.load_kidney()
    v2, f2 = rs.kidney_mesh()
    np.testing.assert_allclose(v, v2, atol=1e-6)  # OBJ keeps 6 decimals
    np.testing.assert_array_equal(f, f2)
    assert rs.KIDNEY_FILE.stat().st_size < 200_000
    import trimesh

    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight and mesh.volume > 0
    size = v.max(0) - v.min(0)
    np.testing.assert_allclose(size, [0.11, 0.058, 0.056], atol=0.004)  # an adult kidney


def test_tissue_sampler():
    rng = np.random.default_rng(0)
    ps = [rs.sample_tissue(rng, stiffness_kpa=5) for _ in range(20)]
    youngs = np.array([p.young for p in ps])
    assert ((youngs > 3000) & (youngs < 7000)).all() and youngs.std() > 300
    assert all(p.dims == TISSUE_DIMS and p.density == 1000.0 for p in ps)
    with pytest.raises(ValueError, match="unknown class"):
        rs.sample_tissue(rng, stiffness_kpa=7)
    with pytest.raises(ValueError, match="box flex"):
        rs.tissue_mesh(ObjectParams(shape="hemisphere", dims={"radius": 0.1}), rs.load_kidney())


def test_tissue_rests_on_the_kidney(world):
    verts = world.vertex_positions()
    assert rs.kidney_contacts(world) > 10
    assert rs.kidney_penetration(verts).max() < 0.002
    # Resting, not floating: some of the layer's vertices touch the kidney (within 2.5 mm), and
    # the layer over the kidney's centre lies above its top.
    assert rs.kidney_distance(verts).min() < 0.0025
    kv, _ = rs.kidney_world_mesh()
    above = np.abs(verts[:, :2] - rs.KIDNEY_POSITION[:2]).max(axis=1) < 0.015
    assert above.sum() >= 2 and verts[above, 2].min() > kv[:, 2].max() - 0.002
    assert verts[:, 2].min() > -0.001  # and on the table elsewhere, not through it
    # The hinge is the +y end face and stays where the mesh put it.
    fixed = world.scene.mesh.fixed
    np.testing.assert_allclose(verts[fixed], world.scene.mesh.vertices[fixed], atol=1e-9)
    np.testing.assert_allclose(verts[fixed, 1], verts[:, 1].max(), atol=1e-9)
    # The camera sees the whole layer.
    obs = world.observe()
    span = obs.raw_cloud.max(0) - obs.raw_cloud.min(0)
    assert obs.cloud.shape == (1024, 3) and span[0] > 0.13 and span[1] > 0.17
    assert rs.kidney_exposure(world) < 0.05  # covered


def test_grasp_candidates_avoid_the_hinge(world):
    verts = world.vertex_positions()
    cand = world.graspable_vertices(0.5, 0.25)
    y0, y1 = verts[:, 1].min(), verts[:, 1].max()
    assert len(cand) > 10
    assert verts[cand, 1].max() < y1 - 0.25 * (y1 - y0)


def test_oracle_retracts_past_an_easy_plane(world):
    rest = world.get_state()
    try:
        plane = Plane.from_coefficients([0, 1, 0, 0.04])  # only the free 4 cm strip behind it
        point = rs.retraction_grasp_point(world, plane.n, plane.d)
        assert point[1] < -0.07  # at the free edge
        world.grasp(point)
        robot = SimRobot(world)
        res = Retraction(GoalPointOracle(robot, point), robot, SimCamera(world)).run(
            plane, fixed_points=rs.pinned_positions(world)
        )
        assert res.initial_fraction_beyond < 0.9
        assert res.success and res.fraction_beyond == 1.0 and 1 <= res.rounds <= 3
        cloud = world.observe().cloud
        assert (plane.signed_distance(cloud) > 0).all()
        assert rs.kidney_exposure(world) > 0.2
        verts = world.vertex_positions()
        assert rs.kidney_penetration(verts).max() < 0.002
        fixed = world.scene.mesh.fixed
        np.testing.assert_allclose(verts[fixed], world.scene.mesh.vertices[fixed], atol=1e-9)
    finally:
        world.set_state(rest)


def test_retraction_env_passes_check_env():
    env = gym.make("deformernet/Retraction-v0", target_vertices=TV, max_steps=2)
    try:
        check_env(env.unwrapped, skip_render_check=True)
        obs, info = env.reset(seed=4)
        assert obs["plane"].shape == (4,) and 0 < info["fraction_beyond"] < 1
        plane = Plane.from_coefficients(obs["plane"])
        obs2, reward, terminated, truncated, info2 = env.step(0.04 * (plane.n + [0, 0, 1]))
        beyond = np.mean(plane.signed_distance(obs2["cloud"]) > 0)
        assert reward == pytest.approx(-(1 - beyond), abs=2e-3)  # float32 plane in obs
        assert info2["fraction_beyond"] > info["fraction_beyond"]  # folding along n helps
        assert not terminated and not truncated
    finally:
        env.close()
    with pytest.raises(ValueError, match="unknown plane family"):
        gym.make("deformernet/Retraction-v0", family="z")


def test_evaluate_and_retract_commands_with_the_oracle(tmp_path):
    from deformernet.commands.evaluate_retraction import main as main_evaluate
    from deformernet.commands.retract import main as main_retract

    out = tmp_path / "eval"
    main_evaluate(
        ["--planes", "1", "--policy", "oracle", "--target-vertices", str(TV), "--out", str(out)]
    )
    r = json.loads((out / "results.json").read_text())
    assert r["planes"] == 1 and r["success_rate"] == 1.0 and len(r["episodes"]) == 1
    ep = r["episodes"][0]
    assert {"plane", "success", "fraction_beyond", "rounds", "seconds"} <= set(ep)
    assert ep["family"] == "y" and ep["fraction_beyond"] == 1.0 and ep["kidney_exposure"] > 0.2

    gif = tmp_path / "r.gif"
    main_retract(
        [
            "--plane",
            "0 1 0 0.04",
            "--policy",
            "oracle",
            "--target-vertices",
            str(TV),
            "--out",
            str(gif),
        ]
    )
    import imageio.v3 as iio

    frames = iio.imread(gif)
    assert frames.shape[0] >= 3 and frames.shape[1:3] == (512, 512)
    s = json.loads(gif.with_suffix(".json").read_text())
    assert s["success"] and s["plane"] == [0.0, 1.0, 0.0, 0.04]


def test_model_policy_without_a_model_says_how_to_make_one(tmp_path, monkeypatch):
    from deformernet.commands.evaluate_retraction import main as main_evaluate
    from deformernet.commands.retract import main as main_retract
    from deformernet.evaluation import retraction as ev

    monkeypatch.setattr(ev, "TISSUE_MODEL_DIR", tmp_path / "tissue")
    with pytest.raises(FileNotFoundError, match="deformernet generate .*--dims width 0.15"):
        main_evaluate(["--planes", "1", "--out", str(tmp_path / "e")])
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
        main_retract(["--checkpoint", str(tmp_path / "nope"), "--out", str(tmp_path / "r.gif")])
    with pytest.raises(ValueError, match="normal .* is zero"):
        main_retract(["--plane", "0 0 0 1", "--policy", "oracle"])


def test_the_shipped_tissue_model_retracts_past_random_planes(tmp_path):
    """The shipped tissue model (the default of `evaluate retraction`), on 3 planes, one per
    family, drawn with a seed no card evaluation used: every plane is passed (random weights:
    none is, 0.44-0.71 of the tissue beyond after 10 rounds)."""
    from deformernet.evaluation import retraction as ev

    assert ev.resolve_tissue_checkpoint(None) == ev.TISSUE_MODEL_DIR
    cfg = ev.EvaluateRetractionConfig(planes=3, seed=777, target_vertices=TV, out=tmp_path / "eval")
    r = ev.evaluate_retraction(cfg)  # policy "model", checkpoint None: the shipped one
    assert r["checkpoint"] == str(ev.TISSUE_MODEL_DIR)
    assert [e["family"] for e in r["episodes"]] == ["y", "x+y", "-x+y"]
    assert all(e["initial_fraction_beyond"] < 0.9 for e in r["episodes"]), r["episodes"]
    assert r["success_rate"] == 1.0, [(e["success"], e["fraction_beyond"]) for e in r["episodes"]]
    assert all(e["fraction_beyond"] == 1.0 for e in r["episodes"])


def test_tissue_data_generation_in_the_retraction_scene():
    from deformernet.data.config import GenerateConfig
    from deformernet.data.trajectories import generate_pair
    from deformernet.sim.objects import ObjectChoice

    cfg = GenerateConfig(
        out="unused",
        density=1000.0,
        dims={"width": 0.15, "length": 0.20, "thickness": 0.015},
        max_displacement=(0.12, 0.12, 0.10),
        displacement_scale=0.3,
        pairs=1,
        targets=1,
        object=ObjectChoice(target_vertices=150),
        organized_size=0,
        world=rs.retraction_world_config(),
    )
    pair = generate_pair(cfg, 0)
    assert pair["object"]["dims"] == {"width": 0.15, "length": 0.20, "thickness": 0.015}
    assert pair["object"]["density"] == 1000.0 and pair["object"]["inside"] is None
    assert pair["grasp"]["manipulation_point"][1] < 0.07  # on the free side, not at the hinge
    assert pair["checkpoints"]["cloud"].shape[1:] == (1024, 3)
    with pytest.raises(ValueError, match="dims"):
        GenerateConfig(out="x", dims={"radius": 0.1}).resolved()
