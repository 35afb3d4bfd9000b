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
