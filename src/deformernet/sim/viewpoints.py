"""The camera envelope: where a depth camera may stand, and seeded draws of poses inside it.

A user's camera is wherever it fits on their bench, so the training data and the evaluations
draw camera poses from a documented envelope instead of using one pose:

* position on a spherical band around the object's centre: every azimuth, an elevation and a
  distance from the ranges below;
* a look-at target near the object's centre (a few centimetres off, so the object is not always
  in the middle of the image), a random roll about the viewing axis;
* intrinsics from a depth-camera preset's vertical field of view and aspect ratio (square
  pixels) at a random resolution scale, or a plain field of view and a resolution.

`sample_viewpoint` is pure numpy: the world applies the draw (`SimWorld.reset` with
`WorldConfig.camera_envelope`), checks what the camera sees and draws again when the view is
degenerate (too few object pixels, or a sliver of the object), counting every redraw.
`beyond=True` draws from outside the envelope (lower, higher, nearer or farther, wider or
narrower) for the evaluation's `--beyond-envelope`.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Annotated

import numpy as np

from deformernet.config import COUNT, FRACTION, Range
from deformernet.sim.scene import CAMERA_PRESETS

MAX_RENDER = (640, 480)
"""Largest image the envelope draws (the offscreen buffer the scene allocates)."""


@dataclass
class CameraEnvelope:
    """Where a camera may stand (angles in degrees, distances in metres, seeded per episode)."""

    azimuth_deg: Annotated[tuple[float, float], Range(ge=-360, le=360)] = (-180.0, 180.0)
    """Around the object's centre, from +x towards +y (the free end lies along +y)."""
    elevation_deg: Annotated[tuple[float, float], Range(ge=-90, le=90)] = (25.0, 70.0)
    """Above the table plane; lower sees the side walls only, higher looks down the shaft."""
    distance: Annotated[tuple[float, float], Range(gt=0, le=20)] = (0.30, 0.55)
    """Camera to look-at target (m)."""
    target_offset_mm: Annotated[float, Range(ge=0, le=1000)] = 25.0
    """The look-at target is the object's centre plus U(-t, t) mm in x and y."""
    roll_deg: Annotated[tuple[float, float], Range(ge=-360, le=360)] = (-180.0, 180.0)
    """Roll about the viewing axis."""
    presets: tuple[str, ...] = tuple(CAMERA_PRESETS)
    """Depth cameras whose vertical field of view and aspect ratio may be drawn."""
    preset_scale: Annotated[tuple[float, float], Range(gt=0, le=16)] = (0.2, 0.5)
    """Resolution scale of a drawn preset (0.25 renders a D435 at 320 x 180)."""
    fovy_deg: Annotated[tuple[float, float], Range(gt=0, lt=180)] = (45.0, 70.0)
    """Field of view when no preset is drawn (square images)."""
    plain_size: Annotated[tuple[int, int], Range(ge=8, le=4096)] = (160, 320)
    """Side of the square image when no preset is drawn (pixels)."""
    preset_fraction: Annotated[float, FRACTION] = 0.5
    """Share of draws that use a preset (the rest use a plain field of view)."""
    min_object_pixels: Annotated[int, Range(ge=0, le=100_000_000)] = 400
    """A view with fewer object pixels is degenerate and drawn again."""
    min_visible_length: Annotated[float, FRACTION] = 0.5
    """A view whose object cloud spans less than this share of the object's extent along its
    long axis (y) is degenerate (a sliver) and drawn again."""
    max_draws: Annotated[int, COUNT] = 30

    def validate(self) -> None:
        """One-line errors naming the option."""
        pairs = {
            "azimuth_deg": (-360.0, 360.0),
            "elevation_deg": (1.0, 89.0),
            "distance": (0.05, 3.0),
            "roll_deg": (-180.0, 180.0),
            "preset_scale": (0.05, 1.0),
            "fovy_deg": (10.0, 120.0),
        }
        for name, (lo, hi) in pairs.items():
            a, b = getattr(self, name)
            if not (math.isfinite(a) and math.isfinite(b) and lo <= a <= b <= hi):
                raise ValueError(
                    f"camera_envelope.{name}: need {lo:g} <= low <= high <= {hi:g}, got ({a}, {b})"
                )
        if not (math.isfinite(self.target_offset_mm) and 0 <= self.target_offset_mm <= 200):
            raise ValueError(
                "camera_envelope.target_offset_mm: must be in [0, 200], got "
                f"{self.target_offset_mm}"
            )
        unknown = [p for p in self.presets if p not in CAMERA_PRESETS]
        if unknown:
            raise ValueError(
                f"camera_envelope.presets: unknown {unknown}; choose from {list(CAMERA_PRESETS)}"
            )
        lo, hi = self.plain_size
        if not (16 <= lo <= hi <= min(MAX_RENDER)):
            raise ValueError(
                f"camera_envelope.plain_size: need 16 <= low <= high <= {min(MAX_RENDER)}, "
                f"got {self.plain_size}"
            )
        if not (0.0 <= self.preset_fraction <= 1.0) or (
            self.preset_fraction > 0 and not self.presets
        ):
            raise ValueError(
                "camera_envelope.preset_fraction: must be in [0, 1] (and 0 without presets), "
                f"got {self.preset_fraction}"
            )
        if not (isinstance(self.min_object_pixels, int) and self.min_object_pixels >= 1):
            raise ValueError(
                f"camera_envelope.min_object_pixels: must be >= 1, got {self.min_object_pixels}"
            )
        if not (0.0 <= self.min_visible_length <= 1.0):
            raise ValueError(
                "camera_envelope.min_visible_length: must be in [0, 1], got "
                f"{self.min_visible_length}"
            )
        if not (isinstance(self.max_draws, int) and self.max_draws >= 1):
            raise ValueError(f"camera_envelope.max_draws: must be >= 1, got {self.max_draws}")


@dataclass(frozen=True)
class Viewpoint:
    """One drawn camera: a look-at pose and square-pixel intrinsics."""

    position: tuple[float, float, float]
    target: tuple[float, float, float]
    roll_deg: float
    fovy: float
    width: int
    height: int
    azimuth_deg: float
    elevation_deg: float
    distance: float
    intrinsics: str
    """The preset whose field of view and aspect were drawn, or 'fovy'."""

    def to_dict(self) -> dict:
        """JSON-ready (tuples as lists), as datasets and results files store it."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}


def _outside(rng: np.random.Generator, lo: float, hi: float, below: float, above: float) -> float:
    """A value below `lo` (down to `below`) or above `hi` (up to `above`), by each side's width."""
    width_lo, width_hi = max(lo - below, 0.0), max(above - hi, 0.0)
    if width_lo + width_hi <= 0:
        return float(rng.uniform(lo, hi))
    if rng.uniform(0.0, width_lo + width_hi) < width_lo:
        return float(rng.uniform(below, lo))
    return float(rng.uniform(hi, above))


def sample_viewpoint(
    envelope: CameraEnvelope,
    centre: np.ndarray,
    rng: np.random.Generator,
    beyond: bool = False,
) -> Viewpoint:
    """Draw one camera pose looking at `centre` (3,), from inside the envelope or, with
    `beyond`, with its elevation or distance (and field of view) outside it."""
    e = envelope
    az = float(rng.uniform(*e.azimuth_deg))
    el = float(rng.uniform(*e.elevation_deg))
    dist = float(rng.uniform(*e.distance))
    if beyond:  # one of elevation / distance outside, within what still frames the object
        if rng.uniform() < 0.5:
            el = _outside(rng, *e.elevation_deg, below=12.0, above=85.0)
        else:
            dist = _outside(rng, *e.distance, below=0.22, above=0.80)
    off = rng.uniform(-1.0, 1.0, 2) * e.target_offset_mm / 1000.0
    target = np.asarray(centre, dtype=np.float64) + np.array([off[0], off[1], 0.0])
    a, b = math.radians(az), math.radians(el)
    position = target + dist * np.array(
        [math.cos(b) * math.cos(a), math.cos(b) * math.sin(a), math.sin(b)]
    )
    roll = float(rng.uniform(*e.roll_deg))
    if e.presets and rng.uniform() < e.preset_fraction:
        name = str(e.presets[int(rng.integers(len(e.presets)))])
        p = CAMERA_PRESETS[name]
        s = float(rng.uniform(*e.preset_scale))
        width = int(min(round(p["width"] * s), MAX_RENDER[0]))
        height = int(min(round(p["height"] * s), MAX_RENDER[1]))
        fovy = float(p["vfov"])
    else:
        name = "fovy"
        fovy = float(rng.uniform(*e.fovy_deg))
        width = height = int(rng.integers(e.plain_size[0], e.plain_size[1] + 1))
    if beyond and name == "fovy" and rng.uniform() < 0.5:
        fovy = _outside(rng, *e.fovy_deg, below=30.0, above=90.0)
    return Viewpoint(
        tuple(float(v) for v in position),
        tuple(float(v) for v in target),
        roll,
        fovy,
        width,
        height,
        az,
        el,
        dist,
        name,
    )


def degenerate_reason(
    envelope: CameraEnvelope, mask_pixels: int, cloud: np.ndarray, object_length: float
) -> str | None:
    """Why a view is degenerate (None when it is not): too few object pixels, or the visible
    cloud spans too little of the object's long axis."""
    if mask_pixels < envelope.min_object_pixels:
        return f"{mask_pixels} object pixels < {envelope.min_object_pixels}"
    span = float(np.ptp(cloud[:, 1])) if len(cloud) else 0.0
    if object_length > 0 and span < envelope.min_visible_length * object_length:
        return f"sees {span * 1e3:.0f} of {object_length * 1e3:.0f} mm along y"
    return None
