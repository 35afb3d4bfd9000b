"""DeformerNet: learning visual shape control of 3D deformable objects from partial-view clouds."""

__version__ = "0.1.0"


def __getattr__(name: str):
    """`deformernet.load_policy` without importing torch on `import deformernet`."""
    if name == "load_policy":
        from deformernet.models.policy import load_policy

        return load_policy
    raise AttributeError(f"module 'deformernet' has no attribute {name!r}")
