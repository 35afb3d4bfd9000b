"""Shared pieces of the command tests."""

from deformernet.control.servo import ServoConfig
from deformernet.sim.objects import ObjectChoice

TWO_ARM_MODEL = "shipped:generalist_two_arm"


def two_arm_episode_options(config_class, out, **extra):
    """`config_class` set up for a short episode of the shipped two-arm model on a small box:
    two servo steps at most, a short settle."""
    cfg = config_class(
        out=out,
        checkpoint=TWO_ARM_MODEL,
        object=ObjectChoice(target_vertices=150),
        servo=ServoConfig(max_steps=2, success_chamfer_paper=0.01),
        **extra,
    )
    cfg.world.settle_time = 0.3
    return cfg
