from deformernet.data.config import config_differences


def test_new_options_that_are_off_do_not_block_resume():
    old = {"seed": 0, "world": {"camera": {"fovy": 55.0}}}
    new = {"seed": 0, "world": {"camera": {"fovy": 55.0, "noise": None}}, "dims": None}
    assert config_differences(old, new) == []
    # A new switch left off (e.g. `material`) is the old behaviour too; turned on, it is not.
    assert config_differences(old, {**old, "material": False}) == []
    assert config_differences(old, {**old, "material": True}) == ["material: '<absent>' -> True"]
    assert config_differences({**old, "material": True}, {**old, "material": False}) == [
        "material: True -> False"
    ]


def test_real_differences_are_listed():
    old = {"seed": 0, "world": {"camera": {"fovy": 55.0}}}
    new = {"seed": 3, "world": {"camera": {"fovy": 60.0, "noise": {"sigma": 1.0}}}}
    diff = config_differences(old, new)
    assert "seed: 0 -> 3" in diff
    assert "world.camera.fovy: 55.0 -> 60.0" in diff
    assert any(d.startswith("world.camera.noise: '<absent>'") for d in diff)


def test_object_options_validate_and_a_new_off_group_does_not_block_resume(tmp_path):
    import pytest

    from deformernet.data.config import GenerateConfig, data_fields
    from deformernet.sim.objects import ObjectChoice, ObjectOptions

    def resolved(dims: dict | None = None, **obj: str) -> GenerateConfig:
        block = ObjectChoice(obj=ObjectOptions(**obj))
        return GenerateConfig(out=tmp_path / "d", object=block, dims=dims).resolved()

    cfg = resolved(object="ellipsoid")
    assert cfg.object.family == "ellipsoid"
    with pytest.raises(ValueError, match="object: 'banana' is neither"):
        resolved(object="banana")
    with pytest.raises(ValueError, match="object: mesh file .*missing.obj does not exist"):
        resolved(object="missing.obj")
    with pytest.raises(ValueError, match="dims: kidney has a fixed size"):
        resolved({"radius": 0.1}, object="kidney")
    with pytest.raises(ValueError, match="fixed: cannot read"):
        resolved(fixed="y=3")
    new = data_fields(GenerateConfig(out=tmp_path / "d").resolved())
    old = {k: v for k, v in new.items() if k != "obj"}  # written before --object existed
    assert config_differences(old, new) == []
    blob = data_fields(resolved(object="blob"))
    assert config_differences(old, blob) == ["obj: '<absent>' -> " + repr(blob["obj"])]


def test_datasets_outlive_options_added_or_removed_while_off(tmp_path):
    """A dataset written before the camera envelope and the second camera existed, and with an
    option since removed (left off), resumes under today's defaults without a difference; a
    drawn camera is a difference."""
    import copy

    from deformernet.data.config import GenerateConfig, config_differences, data_fields
    from deformernet.sim.world import WorldConfig

    new = data_fields(GenerateConfig(out=tmp_path / "d"))
    assert "viewpoints" not in new["world"] and "camera2" not in new["world"]["scene"]
    old = copy.deepcopy(new)
    old["world"]["robot"]["legacy_kinematics"] = False  # removed since, was off
    assert config_differences(old, new) == []
    drawn = data_fields(
        GenerateConfig(
            out=tmp_path / "d", organized_size=0, world=WorldConfig(viewpoints="envelope")
        )
    )
    assert any("viewpoints" in d for d in config_differences(old, drawn))
