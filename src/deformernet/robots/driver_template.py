"""TEMPLATE: where a real arm's and sensor's calls go. Copy this file, fill in the bodies.

A dVRK PSM and an Azure Kinect or RealSense need no code at all: `--robot dvrk` (rosbridge,
`robots/dvrk_ros.py`), `--camera kinect|realsense|recorded` (`robots/cameras.py`) and
`--calibration` (`deformernet calibrate`); see docs/real_robot.md. This template is for
everything else.

This is the one module of the package that raises `NotImplementedError` on purpose: it is a
template, not a driver. Every method below says what the servo loop expects from it; replace
each `raise NotImplementedError("connect your arm here: ...")` with your system's calls (dVRK
through ROS, a vendor SDK, anything), keep the signatures, and run

    deformernet servo --robot my_arm:MyArm --goal goal.ply --checkpoint RUN

where `my_arm.py` is your copy (a module on `sys.path`, or a file path: `path/to/my_arm.py:MyArm`).
The class is constructed with no arguments, so read ports, topics and calibration from a config
file or environment variables inside `__init__`.

The contract (`deformernet.robots.interface`):

* Frames: the tool position and the camera cloud must be in ONE frame (call it world), in
  metres. DeformerNet predicts a tool displacement in the frame of the clouds it sees, so if
  your camera cloud is in the camera frame, either transform the cloud into the robot's base
  frame (hand-eye calibration) or transform the displacement back before commanding it.
* `move_tool(delta, time_limit)` is a relative Cartesian move of the tool tip while it holds the
  grasped point; return once every axis is within your tolerance of the target (True) or when
  `time_limit` seconds have passed (False). The loop re-senses after every call. The loop clips
  each delta per axis (`ServoConfig.max_action`, 0.1 m); clip harder here if your workspace
  needs it.
* `object_cloud()` returns the object's partial-view cloud (N x 3, N >= 16; the loop resamples
  it to 1024 points). A raw depth cloud (table, clamp, instrument) should be segmented first:
  `deformernet.perception.segment_object`, or `--segment` on the command line.

The dVRK notes below refer to the dVRK ROS 1 API (`dvrk_robot`, topics under `/PSM1/`); for
ROS 2 (`dvrk_python` on `crtk`) the calls have the same names.
"""

from __future__ import annotations

import numpy as np


class ArmDriverTemplate:
    """A `Robot` (and `Camera`) for a real arm; every body is a marked placeholder."""

    def __init__(self) -> None:
        """Connect to the arm and the sensor; must take no arguments.

        dVRK (ROS 1, `dvrk` Python package):
            import dvrk, rospy
            rospy.init_node("deformernet_servo", anonymous=True)
            self.arm = dvrk.psm("PSM1")
            self.arm.enable(); self.arm.home()
        Sensor: subscribe to the depth camera's `sensor_msgs/PointCloud2` topic and keep the
        latest message; `deformernet.geometry.io.decode_pointcloud2(msg)` turns it into points.
        Also load the camera-to-robot transform (4x4) from your hand-eye calibration.
        """
        raise NotImplementedError("connect your arm here: open the connection in __init__")

    def tool_position(self) -> np.ndarray:
        """Tool-tip position (3,) in metres, in the same frame as the clouds.

        dVRK: `p = self.arm.measured_cp().p` (PyKDL frame; older API `get_current_position()`),
        then `np.array([p[0], p[1], p[2]])`, transformed into the cloud frame if they differ.
        """
        raise NotImplementedError("connect your arm here: read the tool-tip position")

    def joint_positions(self) -> np.ndarray:
        """The joint vector, only for the episode log.

        dVRK: `np.asarray(self.arm.measured_js()[0])` (older API `get_current_joint_position()`).
        """
        raise NotImplementedError("connect your arm here: read the joint positions")

    def move_tool(self, delta: np.ndarray, time_limit: float) -> bool:
        """Move the tool tip by `delta` (3,) metres; True once within tolerance, False at the limit.

        dVRK: a relative Cartesian move, blocking until done or timed out:
            goal = self.arm.setpoint_cp(); goal.p += PyKDL.Vector(*delta_in_robot_frame)
            handle = self.arm.move_cp(goal); ok = handle.wait(timeout=time_limit)
        (older API: `self.arm.dmove(PyKDL.Vector(*delta), blocking=True)`). Then compare
        `tool_position()` with the target per axis against your tolerance (3 mm in the paper).
        Keep the jaw closed on the object while moving.
        """
        raise NotImplementedError("connect your arm here: send a relative Cartesian move")

    def object_cloud(self) -> np.ndarray:
        """The object's segmented cloud (N, 3) in metres, in the tool's frame (see above).

        Typical body, with the latest PointCloud2 message kept by a subscriber:
            from deformernet.geometry.io import decode_pointcloud2
            from deformernet.perception import segment_object
            data = decode_pointcloud2(self.latest_msg)
            seg = segment_object(data.points, data.colors, self.segmentation_config)
            return seg.points @ self.cam_to_robot[:3, :3].T + self.cam_to_robot[:3, 3]
        Leave this method out if a separate camera class is given with `--camera`.
        """
        raise NotImplementedError("connect your sensor here: return the object's point cloud")

    def close(self) -> None:
        """Optional: release the arm (the command calls `close()` at the end when it exists).

        dVRK: nothing is required; you may `self.arm.disable()` if your setup wants it.
        """
