"""Gymnasium environments; importing this package registers them."""

from gymnasium.envs.registration import register, registry

if "deformernet/ShapeServo-v0" not in registry:
    register(
        id="deformernet/ShapeServo-v0",
        entry_point="deformernet.envs.shape_servo:ShapeServoEnv",
    )

if "deformernet/Retraction-v0" not in registry:
    register(
        id="deformernet/Retraction-v0",
        entry_point="deformernet.envs.retraction:RetractionEnv",
    )
