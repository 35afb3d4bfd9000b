"""DeformerNet: learning visual shape control of 3D deformable objects from partial-view clouds."""

__version__ = "0.1.0"
