"""The hardware boundary: the Robot/Camera protocols (`interface`) and their implementations.

`sim` (the simulator), `files` (replayed clouds), `cameras` (Azure Kinect, RealSense, recorded
depth frames), `dvrk_ros` (a dVRK PSM over rosbridge), `calibration` (camera-to-robot); the
hardware modules import their vendor libraries only when a device is opened.
"""
