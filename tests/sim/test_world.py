import numpy as np
import pytest

from deformernet.geometry.surface import distance_to_surface
from deformernet.sim.objects import SHAPES, ObjectParams, sample_object
from deformernet.sim.world import SimulationDiverged, SimWorld

BOX = {"width": 0.08, "length": 0.18, "thickness": 0.03}


@pytest.fixture(scope="module")
def world():
    w = SimWorld()
    yield w
    w.close()


def grasp_free_end(world):
    surf = world.surface_positions()
    target = np.array([0.0, surf[:, 1].max() - 0.01, surf[:, 2].max()])
    p = surf[np.argmin(np.linalg.norm(surf - target, axis=1))]
    world.grasp(p)
    return p


def test_fixed_side_stays_and_grasped_patch_follows_tool(world):
    world.reset(ObjectParams(dims=BOX, young=5000.0, target_vertices=250))
    v0 = world.vertex_positions()
    fixed = world.scene.mesh.fixed
    grasp_free_end(world)
    assert len(world.grasped) >= 3
    start = world.tool_position()
    res = world.move_tool(np.array([0.02, 0.03, 0.05]))
    world.settle(0.5)
    assert res.reached
    v = world.vertex_positions()
    assert np.abs(v[fixed] - v0[fixed]).max() < 0.5e-3
    assert world.grasp_error() < 1e-3
    # The patch moved with the tool (not left behind).
    moved = world.tool_position() - start
    assert np.linalg.norm(moved - [0.02, 0.03, 0.05]) < 0.006


def test_softer_object_sags_more(world):
    rise = {}
    for e in (1000.0, 10000.0):
        world.reset(ObjectParams(dims=BOX, young=e, target_vertices=250))
        v0 = world.vertex_positions()
        grasp_free_end(world)
        world.move_tool(np.array([0.0, 0.0, 0.06]))
        world.settle(0.5)
        mid = np.abs(v0[:, 1]) < 0.015
        rise[e] = float((world.vertex_positions()[mid, 2] - v0[mid, 2]).mean())
    # Lifting the free end: the stiff object's middle follows; the soft one sags toward the table.
    assert rise[10000.0] - rise[1000.0] > 0.005, rise


@pytest.mark.parametrize("shape", SHAPES)
def test_cloud_lies_on_the_object_surface_only(world, shape):
    params = sample_object(shape, 5, True, np.random.default_rng(2), target_vertices=250)
    world.reset(params)
    world.grasp(world.sample_manipulation_point(np.random.default_rng(0)))
    world.move_tool(np.array([0.0, 0.02, 0.05]))  # shaft now in the camera view
    obs = world.observe()
    faces = world.scene.mesh.boundary_faces()
    for cloud in (obs.raw_cloud, obs.cloud):
        d = distance_to_surface(cloud, world.vertex_positions(), faces)
        assert d.max() < 1.5e-3, d.max()
        assert cloud[:, 2].min() > world.config.scene.camera.table_margin
    assert obs.cloud.shape == (1024, 3) and np.isfinite(obs.cloud).all()
    # The organized cloud is the same points, laid out on the image grid.
    h, w = world.config.scene.camera.height, world.config.scene.camera.width
    assert obs.organized.shape == (h, w, 3)
    np.testing.assert_allclose(obs.organized[obs.mask], obs.raw_cloud)


def test_same_seed_gives_identical_clouds():
    clouds = []
    for _ in range(2):
        w = SimWorld()
        params = sample_object("box", 5, True, np.random.default_rng(7), target_vertices=200)
        w.reset(params, seed=7)
        w.grasp(w.sample_manipulation_point(np.random.default_rng(7)))
        w.move_tool(np.array([0.01, 0.02, 0.03]))
        clouds.append(w.observe().cloud)
        w.close()
    np.testing.assert_array_equal(clouds[0], clouds[1])


def test_get_set_state_restores_exactly(world):
    world.reset(ObjectParams(dims=BOX, target_vertices=200))
    grasp_free_end(world)
    state = world.get_state()
    world.move_tool(np.array([0.0, 0.02, 0.04]))
    after = world.vertex_positions()
    world.set_state(state)
    world.move_tool(np.array([0.0, 0.02, 0.04]))
    np.testing.assert_array_equal(world.vertex_positions(), after)


def test_bad_inputs_fail_clearly(world):
    world.reset(ObjectParams(dims=BOX, target_vertices=200))
    surf = world.surface_positions()
    far = surf[np.argmax(surf[:, 2])] + np.array([0.0, 0.0, 0.05])
    with pytest.raises(ValueError, match=r"50\.0 mm from the object surface"):
        world.grasp(far)
    with pytest.raises(ValueError, match="NaN"):
        world.grasp([0.0, np.nan, 0.0])
    grasp_free_end(world)
    with pytest.raises(ValueError, match="tool displacement: contains NaN"):
        world.move_tool([np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="expected 3 numbers"):
        world.move_tool([0.0, 0.0])
    with pytest.raises(TypeError, match="params: expected ObjectSpec, got dict"):
        world.reset({"shape": "box"})


def test_divergence_is_reported(world):
    world.reset(ObjectParams(dims=BOX, target_vertices=200))
    world.data.qvel[5] = 1e4
    with pytest.raises(SimulationDiverged, match="exploding velocity"):
        world.step()
    world.reset(ObjectParams(dims=BOX, target_vertices=200))
    world.data.qpos[3] = np.nan
    with pytest.raises(SimulationDiverged, match="NaN"):
        world.step()


def test_instrument_shaft_runs_from_the_tip_to_the_rcm(world):
    import mujoco

    world.reset(ObjectParams(dims=BOX, target_vertices=150))
    grasp_free_end(world)
    world.update_positions()
    m, d = world.scene.model, world.data
    gid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "tool_shaft")
    centre = d.geom_xpos[gid]
    tip, rcm = world.tool_position(), world.psm.rcm_position()
    axis = (rcm - tip) / np.linalg.norm(rcm - tip)
    along = (centre - tip) @ axis
    assert along > 0.1  # above the tip, toward the remote centre of motion
    assert np.linalg.norm((centre - tip) - along * axis) < 1e-6
    assert centre[2] > tip[2]


def test_reset_takes_an_object_spec_of_a_new_family_with_its_fixed_region():
    from deformernet.sim.objects import ObjectSpec

    spec = ObjectSpec(
        family="ellipsoid",
        dims={"length": 0.12, "width": 0.07, "height": 0.04},
        fixed="y<10%",
        target_vertices=300,
    )
    world = SimWorld()
    try:
        world.reset(spec, seed=0)
        pinned = world.scene.mesh.fixed
        y = world.scene.mesh.vertices[:, 1]
        assert (y[pinned] <= y.min() + 0.1 * np.ptp(y) + 1e-12).all()
        world.grasp(world.sample_manipulation_point(np.random.default_rng(0)))
        world.move_tool(np.array([0.0, 0.01, 0.02]))
        # Pinned vertices never move; the grasped free end does.
        rest = world.scene.mesh.vertices[pinned]
        assert np.allclose(world.vertex_positions()[pinned], rest, atol=1e-6)
        assert world.tool_position()[2] > world.scene.mesh.vertices[:, 2].max() - 0.02
    finally:
        world.close()
