"""DeformerNet: learning visual shape control of 3D deformable objects from partial-view clouds."""

import sys
from importlib.machinery import PathFinder

__version__ = "0.1.0"

_GYM_REGISTRY = "gymnasium.envs.registration"


def _register_envs() -> None:
    """Register deformernet/ShapeServo-v0 and deformernet/Retraction-v0 with Gymnasium (entry-point
    strings: mujoco and torch load only when an environment is made)."""
    import deformernet.envs  # noqa: F401  (registers on import)


class _RegisterAfterLoad:
    """Loader wrapper: runs gymnasium's registry module, then registers the envs."""

    def __init__(self, loader) -> None:
        self.loader = loader

    def create_module(self, spec):
        return self.loader.create_module(spec)

    def exec_module(self, module) -> None:
        self.loader.exec_module(module)
        _register_envs()

    def __getattr__(self, name: str):
        return getattr(self.loader, name)


class _RegisterEnvsOnGymnasiumImport:
    """Meta-path finder, used once: `import deformernet` stays free of gymnasium and numpy (the
    CLI's `--help` is instant), yet `gym.make("deformernet/ShapeServo-v0")` works whichever of
    the two is imported first."""

    def find_spec(self, name: str, path=None, target=None):
        if name != _GYM_REGISTRY:
            return None
        sys.meta_path.remove(self)
        spec = PathFinder.find_spec(name, path, target)
        if spec is not None and spec.loader is not None:
            spec.loader = _RegisterAfterLoad(spec.loader)
        return spec


if _GYM_REGISTRY in sys.modules:
    _register_envs()
elif not any(isinstance(f, _RegisterEnvsOnGymnasiumImport) for f in sys.meta_path):
    sys.meta_path.insert(0, _RegisterEnvsOnGymnasiumImport())


def __getattr__(name: str):
    """`deformernet.load_policy` without importing torch on `import deformernet`."""
    if name == "load_policy":
        from deformernet.models.policy import load_policy

        return load_policy
    raise AttributeError(f"module 'deformernet' has no attribute {name!r}")
