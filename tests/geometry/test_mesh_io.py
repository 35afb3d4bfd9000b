"""Mesh files: a user OBJ end to end (load, tet-mesh, pin, show, generate, servo), and every bad
mesh failing with its one-line message."""

from __future__ import annotations

import math
from pathlib import Path

import meshio
import numpy as np
import pytest

from deformernet.geometry import mesh_io
from deformernet.geometry.mesh import MeshError, tet_quality
from deformernet.geometry.mesh_io import load_object_mesh, load_surface, load_tet_mesh
from deformernet.sim.objects import (
    ObjectChoice,
    ObjectOptions,
    ObjectSpec,
    build_mesh,
    sample_object,
)


def _ellipsoid_surface(a: float, b: float, c: float, n_lat: int = 8, n_lon: int = 14):
    """A closed UV ellipsoid (poles + rings), outward wound."""
    verts = [[0.0, 0.0, -c]]
    for i in range(1, n_lat):
        th = math.pi * i / n_lat
        for j in range(n_lon):
            ph = 2 * math.pi * j / n_lon
            verts.append([a * math.sin(th) * math.cos(ph), b * math.sin(th) * math.sin(ph),
                          -c * math.cos(th)])  # fmt: skip
    verts.append([0.0, 0.0, c])
    faces = []
    ring = lambda i, j: 1 + (i - 1) * n_lon + (j % n_lon)  # noqa: E731
    for j in range(n_lon):
        faces.append([0, ring(1, j + 1), ring(1, j)])
    for i in range(1, n_lat - 1):
        for j in range(n_lon):
            faces.append([ring(i, j), ring(i, j + 1), ring(i + 1, j + 1)])
            faces.append([ring(i, j), ring(i + 1, j + 1), ring(i + 1, j)])
    top = len(verts) - 1
    for j in range(n_lon):
        faces.append([top, ring(n_lat - 1, j), ring(n_lat - 1, j + 1)])
    return np.array(verts), np.array(faces)


def write_obj(path: Path, verts: np.ndarray, faces: np.ndarray) -> Path:
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in verts]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture()
def user_obj(tmp_path: Path) -> Path:
    """A 10 x 6 x 4 cm ellipsoid as a small OBJ written by the test, long axis along x."""
    v, f = _ellipsoid_surface(0.05, 0.03, 0.02)
    return write_obj(tmp_path / "organ.obj", v, f)


def test_user_obj_loads_tet_meshes_and_is_pinned_by_a_half_space(user_obj: Path) -> None:
    v, f = load_surface(user_obj)
    assert v.shape[1] == 3 and f.shape[1] == 3
    spec = ObjectSpec(
        family="mesh", dims={}, mesh=str(user_obj), fixed="y<15%", target_vertices=300
    )
    mesh = build_mesh(spec)
    ext = np.ptp(mesh.vertices, axis=0)
    # Placed on the table with the long axis along +y, the shortest along z.
    assert mesh.vertices[:, 2].min() == pytest.approx(0.0, abs=1e-9)
    assert ext[1] == pytest.approx(0.10, rel=0.02) and ext[2] == pytest.approx(0.04, rel=0.05)
    q = tet_quality(mesh.vertices, mesh.tets)
    assert q.n_inverted == 0 and q.n_degenerate == 0 and q.min_dihedral_deg > 0.1
    assert 150 < len(mesh.vertices) < 600
    y = mesh.vertices[:, 1]
    pinned = y[mesh.fixed]
    assert len(mesh.fixed) >= 3 and pinned.max() <= y.min() + 0.15 * np.ptp(y) + 1e-12
    assert np.array_equal(mesh.fixed, np.flatnonzero(y <= y.min() + 0.15 * np.ptp(y)))
    # An absolute half-space picks the same kind of region.
    absolute = build_mesh(ObjectSpec(family="mesh", dims={}, mesh=str(user_obj), fixed="y<-0.04"))
    assert (absolute.vertices[absolute.fixed, 1] <= -0.04).all()
    # JSON round trip keeps everything.
    assert ObjectSpec.from_dict(spec.to_dict()) == spec


def test_user_obj_shown_generated_and_servoed(user_obj: Path, tmp_path: Path) -> None:
    from deformernet.commands.show_object import ShowObjectConfig, show_object
    from deformernet.data.config import GenerateConfig
    from deformernet.data.dataset import TrajectoryStore
    from deformernet.data.generate import run_generate
    from deformernet.envs.shape_servo import ShapeServoConfig, ShapeServoEnv
    from deformernet.sim.world import WorldConfig

    opts = ObjectOptions(object=str(user_obj), fixed="y<15%")
    world = WorldConfig(settle_time=0.5, hold_time=0.2)
    png = show_object(
        ShowObjectConfig(
            object=ObjectChoice(obj=opts, target_vertices=200),
            out=tmp_path / "show",
            lift=0.03,
            world=world,
        )  # fmt: skip
    )
    assert png.stat().st_size > 10_000
    saved = ObjectSpec.from_dict(
        __import__("json").loads((tmp_path / "show" / "object_params.json").read_text())
    )
    assert saved.family == "mesh" and saved.label == "organ" and saved.fixed == "y<15%"

    cfg = GenerateConfig(
        out=tmp_path / "data",
        object=ObjectChoice(obj=opts, target_vertices=200),
        pairs=1,
        targets=1,
        displacement_scale=0.3,
        progress=False,
        world=world,
    )
    root = run_generate(cfg)
    store = TrajectoryStore(root)
    assert store.meta["status"] == "complete"
    assert store.meta["objects"][0]["family"] == "mesh"
    assert store.meta["objects"][0]["mesh"] == str(user_obj)

    env = ShapeServoEnv(ShapeServoConfig(obj=opts, target_vertices=200, world=world, max_steps=1))
    try:
        obs, info = env.reset(seed=3)
        assert env.world.scene.params.label == "organ"
        obs, reward, terminated, truncated, info = env.step(np.array([0.0, 0.01, 0.01]))
        assert obs["cloud"].shape == (1024, 3) and np.isfinite(reward)
        assert terminated or truncated
    finally:
        env.close()

    # One closed-loop step of the shipped box model on the user's object.
    from deformernet.control.servo import ServoConfig, ShapeServo
    from deformernet.evaluation.episodes import goal_episodes
    from deformernet.models.policy import load_policy
    from deformernet.models.zoo import resolve_checkpoint
    from deformernet.robots.sim import SimCamera, SimRobot
    from deformernet.sim.world import SimWorld

    sim = SimWorld(world)
    try:
        ep = next(goal_episodes(sim, "box", 5, True, 1, 1, 11, 200, objects=opts))
        policy = load_policy(resolve_checkpoint(None, "box", 5))
        servo = ShapeServo(policy, SimRobot(sim), SimCamera(sim), ServoConfig(max_steps=1))
        summary = servo.run(ep.goal_cloud).summary()
        assert summary["steps"] <= 1 and np.isfinite(summary["final_chamfer_mm"])
        assert ep.params.label == "organ"
    finally:
        sim.close()


# -- bad meshes ---------------------------------------------------------------------------------


def test_non_watertight_surface_is_refused(tmp_path: Path) -> None:
    v, f = _ellipsoid_surface(0.05, 0.03, 0.02)
    # Remove a band of faces: a hole too big for the repair to close.
    path = write_obj(tmp_path / "open.obj", v, f[40:])
    with pytest.raises(MeshError, match="holes too large to fill automatically") as exc:
        load_surface(path)
    assert "open.obj" in str(exc.value) and "\n" not in str(exc.value)


def test_self_intersecting_surface_is_refused(tmp_path: Path) -> None:
    v, f = _ellipsoid_surface(0.05, 0.03, 0.02)
    v2 = v + np.array([0.02, 0.0, 0.0])  # a second closed shell through the first
    path = write_obj(tmp_path / "twin.obj", np.vstack([v, v2]), np.vstack([f, f + len(v)]))
    with pytest.raises(MeshError, match="self-intersecting"):
        load_surface(path)


def _tet_block(n: int = 4, size: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    from deformernet.sim.objects import box_mesh

    m = box_mesh(size, size, size, n**3)
    return m.vertices, m.tets


def test_tet_mesh_file_loads_and_inverted_or_degenerate_tets_are_refused(tmp_path: Path) -> None:
    v, t = _tet_block()
    good = tmp_path / "block.vtu"
    meshio.write(good, meshio.Mesh(v, [("tetra", t)]))
    v2, t2 = load_tet_mesh(good)
    assert len(v2) == len(v) and tet_quality(v2, t2).n_inverted == 0
    assert load_object_mesh(good)[0].shape == v.shape  # the tets are kept, not remeshed
    inverted = t.copy()
    inverted[:5] = inverted[:5][:, [0, 2, 1, 3]]
    bad = tmp_path / "inverted.msh"
    meshio.write(bad, meshio.Mesh(v, [("tetra", inverted)]), file_format="gmsh22")
    with pytest.raises(MeshError, match="5 of .* tetrahedra are inverted"):
        load_tet_mesh(bad)
    flat_v = np.vstack([v, [[0.0, 0.0, 0.01], [0.01, 0.0, 0.01], [0.0, 0.01, 0.01],
                            [0.01, 0.01, 0.01]]])  # fmt: skip
    k = len(v)
    flat = np.vstack([t, [[k, k + 1, k + 2, k + 3]]])  # four coplanar points
    degenerate = tmp_path / "flat.vtk"
    meshio.write(degenerate, meshio.Mesh(flat_v, [("tetra", flat)]))
    with pytest.raises(MeshError, match="degenerate tetrahedra"):
        load_tet_mesh(degenerate)


def test_size_outside_1cm_to_1m_says_units(tmp_path: Path) -> None:
    v, f = _ellipsoid_surface(50.0, 30.0, 20.0)  # 10 cm written in millimetres
    path = write_obj(tmp_path / "mm.obj", v, f)
    with pytest.raises(
        MeshError, match=r"outside 0.01-1 m \(probably wrong units; if the file is in mm"
    ):
        load_surface(path)
    assert np.ptp(load_surface(path, scale=0.001)[0], axis=0).max() == pytest.approx(0.1)
    tiny = write_obj(tmp_path / "tiny.obj", *_ellipsoid_surface(0.002, 0.001, 0.001))
    with pytest.raises(MeshError, match="probably wrong units"):
        load_surface(tiny)


def test_too_few_or_too_many_vertices(tmp_path: Path, monkeypatch) -> None:
    v, t = _tet_block(2)  # 8 vertices
    few = tmp_path / "few.vtu"
    meshio.write(few, meshio.Mesh(v, [("tetra", t)]))
    with pytest.raises(MeshError, match="has only 8 vertices"):
        load_tet_mesh(few)
    path = write_obj(tmp_path / "fine.obj", *_ellipsoid_surface(0.05, 0.03, 0.02))
    monkeypatch.setattr(mesh_io, "SURFACE_VERTEX_RANGE", (4, 50))
    with pytest.raises(MeshError, match="more than 50; decimate it first"):
        load_surface(path)


def test_bad_options_name_themselves(tmp_path: Path, user_obj: Path) -> None:
    with pytest.raises(ValueError, match="object: mesh file .* does not exist"):
        ObjectOptions(object=str(tmp_path / "missing.stl")).validate()
    with pytest.raises(ValueError, match="neither a family"):
        ObjectOptions(object="banana").validate()
    with pytest.raises(ValueError, match="fixed: cannot read"):
        ObjectOptions(fixed="y<<3").validate()
    with pytest.raises(ValueError, match="mesh units"):
        ObjectOptions(object=str(user_obj), mesh_units="furlong").validate()
    with pytest.raises(ValueError, match="placement"):
        ObjectOptions(placement="upside").validate()
    with pytest.raises(ValueError, match="fixed: the region pins only 0"):
        build_mesh(ObjectSpec(family="mesh", dims={}, mesh=str(user_obj), fixed="y<-0.5"))
    # A pose placement that sinks the object into the table is refused.
    with pytest.raises(MeshError, match="below the table"):
        build_mesh(
            ObjectSpec(family="mesh", dims={}, mesh=str(user_obj), placement="0 0 0 1 0 0 0")
        )
    # The kidney asset loads through the same path.
    kidney = sample_object("kidney", 5, True, np.random.default_rng(0))
    assert kidney.label == "kidney" and len(build_mesh(kidney).vertices) > 300
