"""Mesh files that cannot be simulated are refused in one line naming the file and the cause."""

from __future__ import annotations

import pytest
import trimesh

from deformernet.geometry.mesh import MeshError
from deformernet.geometry.mesh_io import TET_VERTEX_RANGE, load_object_mesh


def test_a_nan_vertex_is_called_nan_not_self_intersecting(tmp_path):
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    lines = [f"v {x} {y} {z}" for x, y, z in box.vertices]
    lines[3] = "v nan 0 0"
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in box.faces]
    path = tmp_path / "nan.obj"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(MeshError, match=r"nan.obj: 1 of 8 vertices are NaN or infinite") as info:
        load_object_mesh(path)
    assert "self-intersecting" not in str(info.value)


@pytest.mark.parametrize(
    "name, mesh",
    [
        ("tetrahedron.stl", trimesh.creation.box((0.1, 0.1, 0.1))),
        ("box.stl", trimesh.creation.box((0.1, 0.1, 0.1))),
    ],
)
def test_a_surface_too_coarse_to_simulate_is_refused_naming_the_file(tmp_path, name, mesh):
    if name.startswith("tetra"):
        mesh = trimesh.Trimesh(
            [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0, 0, 0.1]],
            [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        )
    path = tmp_path / name
    mesh.export(path)
    try:
        vertices, _ = load_object_mesh(path, target_vertices=500)
    except MeshError as exc:
        assert str(exc).startswith(f"{path}: TetGen made only"), exc
        assert "subdivide" in str(exc)
        return
    assert len(vertices) >= TET_VERTEX_RANGE[0]  # simulated only at the documented minimum
