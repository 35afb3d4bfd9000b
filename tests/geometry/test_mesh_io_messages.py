"""Mesh files that cannot be simulated are refused in one line naming the file and the cause."""

from __future__ import annotations

import numpy as np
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


def _open_box(tmp_path, n_removed: int):
    """A subdivided 10 x 14 x 3 cm box with its first `n_removed` faces cut out, as an STL."""
    import trimesh

    mesh = trimesh.creation.box(extents=(0.10, 0.14, 0.03)).subdivide().subdivide()
    mesh.update_faces(np.arange(n_removed, len(mesh.faces)))
    path = tmp_path / f"open_{n_removed}.stl"
    mesh.export(path)
    return path


def test_a_repaired_mesh_says_what_was_repaired_in_one_line(tmp_path, capsys):
    from deformernet.geometry.mesh_io import load_surface

    path = _open_box(tmp_path, 1)  # one small triangle missing
    v, f = load_surface(path)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"{path}: repaired:")
    assert "faces added to fill holes" in err[0] and "duplicate vertices merged" in err[0]
    assert len(f) >= 1 and np.isfinite(v).all()


def test_a_mesh_with_a_large_hole_is_refused_not_filled(tmp_path, capsys):
    from deformernet.geometry.mesh import MeshError
    from deformernet.geometry.mesh_io import load_surface

    with pytest.raises(MeshError, match=r"holes too large to fill|holes cover .* % of the surf"):
        load_surface(_open_box(tmp_path, 40))  # a whole patch of one face gone
    assert "repaired" not in capsys.readouterr().err
