"""`deformernet predict` / `servo` / `evaluate robustness`, the driver template, file replay."""

import json
import re
import textwrap

import numpy as np
import pytest

from deformernet.commands.realworld import (
    PredictConfig,
    ServoCommandConfig,
    load_class,
    main_predict,
    main_servo,
    predict_action,
    run_servo,
)
from deformernet.control.servo import ServoConfig
from deformernet.geometry.io import write_cloud
from deformernet.robots.files import FileCamera, RecordingRobot
from deformernet.sim.objects import ObjectChoice
from tests.commands._helpers import two_arm_episode_options

RNG = np.random.default_rng(3)
BLOB = RNG.normal(0, 0.02, (300, 3)) + [0.0, 0.0, 0.05]


def centroid_policy(current, goal):
    """Scripted policy: move by the centroid difference (exact for a rigidly carried object)."""
    return np.clip(goal.mean(axis=0) - current.mean(axis=0), -0.03, 0.03)


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    """A real (untrained, tiny) DeformerNet checkpoint written by the training code."""
    from deformernet.models.config import DeformerNetConfig, EncoderConfig
    from deformernet.models.deformernet import DeformerNet

    enc = EncoderConfig(num_points=128, npoints=(32, 8), nsamples=(8, 8), mlps=((8,), (16,), (16,)))
    model = DeformerNet(DeformerNetConfig(encoder=enc, head=(16,)))
    return model.save_pretrained(tmp_path_factory.mktemp("ckpt") / "run")


def test_predict_prints_json_with_a_real_checkpoint(tmp_path, tiny_checkpoint, capsys):
    write_cloud(tmp_path / "c.ply", BLOB)
    write_cloud(tmp_path / "g.npz", BLOB + [0.01, 0.02, 0.0])
    argv = ["--current", str(tmp_path / "c.ply"), "--goal", str(tmp_path / "g.npz")]
    main_predict([*argv, "--checkpoint", str(tiny_checkpoint)])
    out = json.loads(capsys.readouterr().out)
    assert len(out["dx_m"]) == 3 and all(np.isfinite(out["dx_m"]))
    np.testing.assert_allclose(np.array(out["dx_mm"]), 1000 * np.array(out["dx_m"]))
    assert out["points"] == {"current": 300, "goal": 300}
    # The same clouds through the policy directly give the same action.
    from deformernet.models.policy import load_policy

    dx = load_policy(tiny_checkpoint)(BLOB, BLOB + [0.01, 0.02, 0.0])
    np.testing.assert_allclose(out["dx_m"], dx, rtol=1e-5, atol=1e-9)


def test_predict_segments_raw_scenes_first(tmp_path):
    from tests.perception.test_perception import OBJECT, synthetic_scene

    pts, col, lab, _ = synthetic_scene(0)
    write_cloud(tmp_path / "scene.ply", pts, col)
    shift = np.array([0.0, 0.0, -0.01])  # the object moved 1 cm in the camera frame
    write_cloud(tmp_path / "goal.ply", pts[lab == OBJECT] + shift)
    cfg = PredictConfig(
        current=tmp_path / "scene.ply",
        goal=tmp_path / "goal.ply",
        segment=True,
    )
    cfg.segmentation.min_intensity = 0.25
    # An object-only cloud has no table (its top face becomes the plane, nothing is above it):
    # the error names the goal file and the segmentation step.
    with pytest.raises(ValueError, match=r"goal \(.*goal.ply\): segmentation"):
        predict_action(cfg, policy=centroid_policy)
    scene = np.concatenate([pts[lab != OBJECT], pts[lab == OBJECT] + shift])
    write_cloud(
        tmp_path / "goal_scene.ply", scene, np.concatenate([col[lab != OBJECT], col[lab == OBJECT]])
    )
    cfg.goal = tmp_path / "goal_scene.ply"
    res = predict_action(cfg, policy=centroid_policy)
    np.testing.assert_allclose(res["dx_m"], shift, atol=1.5e-3)
    assert res["segmentation"]["current"]["removed"]["dark"] > 500


def test_predict_errors_name_the_input(tmp_path):
    write_cloud(tmp_path / "c.ply", BLOB)
    cfg = PredictConfig(current=tmp_path / "c.ply", goal=tmp_path / "missing.ply")
    with pytest.raises(FileNotFoundError, match="goal: .*missing.ply: no such file"):
        predict_action(cfg, policy=centroid_policy)
    cfg = PredictConfig(
        current=tmp_path / "c.ply", goal=tmp_path / "c.ply", checkpoint=tmp_path / "nope"
    )
    with pytest.raises(FileNotFoundError, match="nope: no such checkpoint"):
        predict_action(cfg)


TOY_ARM = '''
import numpy as np

BLOB = np.random.default_rng(3).normal(0, 0.02, (300, 3)) + [0.0, 0.0, 0.05]


class ToyArm:
    """A rigid object carried by the tool: the minimal user class for both protocols."""

    def __init__(self):
        self.tool = np.zeros(3)
        self.closed = False

    def tool_position(self):
        return self.tool.copy()

    def joint_positions(self):
        return self.tool.copy()

    def move_tool(self, delta, time_limit):
        self.tool = self.tool + np.asarray(delta)
        return True

    def object_cloud(self):
        return BLOB + self.tool

    def close(self):
        self.closed = True


class NoCamera(ToyArm):
    object_cloud = None
'''


def test_servo_against_a_user_robot_class(tmp_path, tiny_checkpoint, capsys):
    arm = tmp_path / "toy_arm.py"
    arm.write_text(TOY_ARM)
    write_cloud(tmp_path / "goal.ply", BLOB + [0.02, -0.01, 0.03])
    out = tmp_path / "run"
    cfg = ServoCommandConfig(robot=f"{arm}:ToyArm", goal=tmp_path / "goal.ply", out=out)
    res = run_servo(cfg, policy=centroid_policy)
    assert res["summary"]["success"], res["summary"]
    assert res["summary"]["final_chamfer_mm"] < 1.0 < res["summary"]["initial_chamfer_mm"]
    moves = json.loads((out / "moves.json").read_text())["moves"]
    assert len(moves) == res["summary"]["steps"] >= 1
    np.testing.assert_allclose(
        np.sum([m["delta_m"] for m in moves], axis=0), [0.02, -0.01, 0.03], atol=2e-3
    )
    clouds = np.load(out / "clouds.npz")
    assert clouds["observations"].shape == (len(moves) + 1, 1024, 3)
    for f in ("episode.json", "goal.ply", "resolved_config.json"):
        assert (out / f).stat().st_size > 0
    # The command line with a real (untrained) checkpoint runs end to end.
    main_servo(
        [
            "--robot",
            f"{arm}:ToyArm",
            "--goal",
            str(tmp_path / "goal.ply"),
            "--checkpoint",
            str(tiny_checkpoint),
            "--out",
            str(tmp_path / "run2"),
            "--servo.max-steps",
            "2",
        ]
    )
    assert "wrote" in capsys.readouterr().out
    ep = json.loads((tmp_path / "run2" / "episode.json").read_text())
    assert ep["checkpoint"] == str(tiny_checkpoint) and ep["summary"]["steps"] <= 2
    # A robot without a camera needs --camera or --replay.
    with pytest.raises(ValueError, match="has no object_cloud"):
        run_servo(
            ServoCommandConfig(
                robot=f"{arm}:NoCamera", goal=tmp_path / "goal.ply", out=tmp_path / "r3"
            ),
            policy=centroid_policy,
        )
    with pytest.raises(ValueError, match="--goal FILE is required"):
        run_servo(
            ServoCommandConfig(robot=f"{arm}:ToyArm", out=tmp_path / "r4"), policy=centroid_policy
        )


def test_servo_in_simulation_with_segmentation(tmp_path):
    cfg = ServoCommandConfig(
        out=tmp_path / "sim",
        segment=True,
        object=ObjectChoice(target_vertices=150),
        servo=ServoConfig(max_steps=3),
    )
    cfg.world.settle_time = 0.3
    res = run_servo(cfg, policy=centroid_policy)
    s = res["summary"]
    assert s["final_chamfer_mm"] < s["initial_chamfer_mm"]
    seg = res["segmentation"]["last_observation"]
    assert seg["removed"]["table"] > 10 * seg["object_points"]  # the raw scene was segmented
    assert res["goal"].startswith("generated")
    # The grasp is chosen from the clouds (the dense predictor), not the goal's own point.
    mp = res["manipulation_point"]
    assert mp["mp_method"] == "predictor" and np.isfinite(mp["mp_error_mm"])


def test_servo_a_two_arm_model_in_simulation_grasps_a_chosen_pair(tmp_path):
    """A two-arm checkpoint turns the simulated episode into a two-arm one: a two-arm goal,
    both grasps chosen from the clouds as a pair (never the goal's own), both tools moved."""
    cfg = two_arm_episode_options(ServoCommandConfig, tmp_path / "two")
    res = run_servo(cfg)
    mp = res["manipulation_point"]
    assert mp["mp_method"] == "pair-alternate"
    pair = np.array(mp["grasp_pair"])
    assert pair.shape == (2, 3) and np.linalg.norm(pair[0] - pair[1]) >= 0.05
    assert np.shape(res["goal_tool_position"]) == (2, 3)
    assert res["summary"]["steps"] >= 1
    assert np.shape(res["actions_m"][0]) == (2, 3)
    moves = json.loads((tmp_path / "two" / "moves.json").read_text())
    assert moves["moves"] and np.shape(moves["moves"][0]["deltas_m"]) == (2, 3)
    with pytest.raises(ValueError, match="--mp-method keypoint: chooses one point"):
        cfg.grasp.mp_method = "keypoint"
        run_servo(cfg)


def test_user_class_errors_and_the_driver_template(tmp_path):
    with pytest.raises(ValueError, match="is not 'module:Class'"):
        load_class("just_a_name", "robot")
    with pytest.raises(ValueError, match="importing 'no_such_module_xyz' failed"):
        load_class("no_such_module_xyz:Arm", "robot")
    with pytest.raises(ValueError, match="has no 'Nope'"):
        load_class("deformernet.robots.driver_template:Nope", "robot")
    with pytest.raises(FileNotFoundError, match="missing.py: no such file"):
        load_class(f"{tmp_path}/missing.py:Arm", "robot")
    from deformernet.robots.driver_template import ArmDriverTemplate

    with pytest.raises(NotImplementedError, match="connect your arm here"):
        ArmDriverTemplate()
    write_cloud(tmp_path / "goal.ply", BLOB)
    cfg = ServoCommandConfig(
        robot="deformernet.robots.driver_template:ArmDriverTemplate",
        goal=tmp_path / "goal.ply",
        out=tmp_path / "t",
    )
    with pytest.raises(ValueError, match="not filled in yet.*connect your arm here"):
        run_servo(cfg, policy=centroid_policy)
    (tmp_path / "half.py").write_text(
        "class Half:\n    def tool_position(self):\n        return 0\n"
    )
    cfg.robot = f"{tmp_path}/half.py:Half"
    with pytest.raises(ValueError, match="lacks joint_positions, move_tool"):
        run_servo(cfg, policy=centroid_policy)


def test_file_camera_replays_folders_and_bags(tmp_path):
    from tests.geometry.test_io import _write_bag

    for k in range(3):
        write_cloud(tmp_path / "rec" / f"cloud_{k:04d}.npz", BLOB + k)
    cam = FileCamera.from_directory(tmp_path / "rec")
    for k in range(3):
        np.testing.assert_allclose(cam.object_cloud(), BLOB + k)
    with pytest.raises(RuntimeError, match="all 3 recorded clouds have been replayed"):
        cam.object_cloud()
    looped = FileCamera.from_directory(tmp_path / "rec", loop=True)
    for _ in range(4):
        looped.object_cloud()
    np.testing.assert_allclose(looped.object_cloud(), BLOB + 1)
    colors = np.zeros((40, 3), np.uint8)
    _write_bag(tmp_path / "r.bag", True, [(BLOB[:40], colors), (BLOB[:40] + 1, colors)])
    bag = FileCamera.from_rosbag(tmp_path / "r.bag")
    assert len(bag) == 2
    np.testing.assert_allclose(bag.object_cloud(), BLOB[:40], atol=1e-7)
    with pytest.raises(FileNotFoundError, match="nothing.ply"):
        FileCamera([tmp_path / "nothing.ply"])
    with pytest.raises(ValueError, match="no cloud files"):
        FileCamera.from_directory(
            tmp_path / "r.bag" if False else tmp_path / "rec" / "..", patterns=("*.xyz",)
        )


def test_recording_robot_logs_moves(tmp_path):
    ns: dict = {}
    exec(compile(textwrap.dedent(TOY_ARM), "toy", "exec"), ns)
    rec = RecordingRobot(ns["ToyArm"](), tmp_path / "moves.json")
    assert rec.move_tool(np.array([0.01, 0.0, 0.0]), 1.0)
    rec.close()
    assert rec.robot.closed
    log = json.loads((tmp_path / "moves.json").read_text())["moves"]
    assert log[0]["tool_after_m"] == [0.01, 0.0, 0.0] and log[0]["tracking_error_m"] == 0.0
    with pytest.raises(ValueError, match="tool displacement: expected 3 numbers"):
        rec.move_tool(np.zeros(2), 1.0)


def test_robustness_evaluation_tiny_with_an_oracle(tmp_path):
    from deformernet.evaluation.robustness import RobustnessConfig, run_robustness

    cfg = RobustnessConfig(
        oracle=True,
        out=tmp_path / "rob",
        episodes=1,
        sigmas_mm=(0.0, 3.0),
        dropouts=(0.0, 0.3),
        flying_pixel_probs=(0.0, 0.5),
        extrinsic_rotation_deg=(0.0, 0.5),
        extrinsic_translation_mm=(0.0, 2.0),
        object=ObjectChoice(target_vertices=150),
        servo=ServoConfig(max_steps=4),
        seed=3,
        progress=False,
    )
    cfg.world.settle_time = 0.3
    res = run_robustness(cfg)
    data = json.loads((tmp_path / "rob" / "results.json").read_text())
    assert (tmp_path / "rob" / "robustness.png").stat().st_size > 0
    levels = data["levels"]
    assert len(levels) == 4 == len(res["levels"])
    for lv in levels:
        for k in (
            "depth_sigma_mm",
            "dropout",
            "success_rate",
            "median_final_chamfer_mm",
            "goal_mode",
        ):
            assert k in lv
        assert 0.0 <= lv["success_rate"] <= 1.0
    by = {(lv["level"], lv["goal_mode"]): lv for lv in levels}
    # Without noise both goal modes are the same episode; the oracle reaches the goal.
    assert by[0, "noisy"]["median_final_chamfer_mm"] == by[0, "clean"]["median_final_chamfer_mm"]
    assert by[0, "clean"]["success_rate"] == 1.0
    # The oracle ignores the clouds; the noisy camera only changes when the loop stops. The
    # true final shape is close to the goal, and the measured Chamfer exceeds the true one.
    ep = {(r["level"], r["goal_mode"]): r for r in data["episodes"]}
    assert ep[0, "clean"]["steps"] >= 2
    for key in ((1, "clean"), (1, "noisy")):
        assert ep[key]["final_chamfer_true_mm"] < 0.5 * ep[0, "clean"]["initial_chamfer_mm"]
        assert ep[key]["final_chamfer_mm"] > ep[key]["final_chamfer_true_mm"]
    assert by[1, "noisy"]["median_goal_noise_chamfer_mm"] > 0.5
    assert by[1, "clean"]["depth_sigma_mm"] == 3.0 and by[1, "clean"]["dropout"] == 0.3


# -- input sanity --------------------------------------------------------------------------------
def _predict_rc(tmp_path, capsys, current, goal=None, extra=()):
    """`deformernet predict` exit status, stdout and stderr lines (shipped model)."""
    from deformernet.cli import main as cli_main

    goal = current if goal is None else goal
    rc = cli_main(["predict", "--current", str(current), "--goal", str(goal), *extra])
    out = capsys.readouterr()
    return rc, out.out, out.err.strip().splitlines()


def test_predict_refuses_a_malformed_ply_instead_of_reading_garbage(tmp_path, capsys):
    rows = "".join(f"{x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in BLOB[:250])
    head = "ply\nformat ascii 1.0\nelement vertex 500\n"
    (tmp_path / "short.ply").write_text(
        head + "property float x\nproperty float y\nproperty float z\nend_header\n" + rows
    )
    rows_xy = "".join(f"{x:.5f} {y:.5f}\n" for x, y, _ in BLOB)
    (tmp_path / "xy.ply").write_text(
        head.replace("500", "300") + "property float x\nproperty float y\nend_header\n" + rows_xy
    )
    for name, why in (("short.ply", "early end-of-file"), ("xy.ply", "no z property")):
        rc, out, err = _predict_rc(tmp_path, capsys, tmp_path / name)
        assert rc == 1 and out == "" and len(err) == 1, (name, err)
        assert name in err[0] and why in err[0]


@pytest.mark.parametrize(
    "cloud, match",
    [
        (np.repeat(BLOB[:10], 30, axis=0), r"10 distinct points \(300 in all\), at least 64"),
        (BLOB * 1000.0, r"spans .* m, more than .* in metres \(a cloud in millimetres"),
        (BLOB * 1e-4, r"spans only .* mm.*in metres"),
        (BLOB * 1e20, r"beyond 1e\+06 m; points must be in metres"),
    ],
)
def test_predict_input_sanity_names_the_file(tmp_path, capsys, cloud, match):
    write_cloud(tmp_path / "c.npz", cloud)
    rc, out, err = _predict_rc(tmp_path, capsys, tmp_path / "c.npz")
    assert rc == 1 and out == "" and len(err) == 1
    assert "c.npz" in err[0]
    assert re.search(match, err[0]), err[0]


def test_predict_coordinates_of_1e40_name_the_file(tmp_path, capsys):
    p = tmp_path / "huge.ply"
    p.write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty double x\nproperty double y\n"
        "property double z\nend_header\n1e40 0 0\n0 1e40 0\n"
    )
    rc, _, err = _predict_rc(tmp_path, capsys, p)
    assert rc == 1 and len(err) == 1 and "huge.ply" in err[0] and "metres" in err[0]


def test_predict_unknown_object_type_is_named_as_such(tmp_path, capsys):
    write_cloud(tmp_path / "c.ply", BLOB)
    rc, _, err = _predict_rc(tmp_path, capsys, tmp_path / "c.ply", extra=["--shape", "sphere"])
    assert rc == 1 and len(err) == 1
    assert "unknown object type 'sphere'" in err[0] and "no model ships" not in err[0]
