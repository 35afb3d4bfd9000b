"""The hardware boundary: the Robot/Camera protocols and their simulator implementation."""

from deformernet.robots.interface import Camera, Robot

__all__ = ["Camera", "Robot"]
