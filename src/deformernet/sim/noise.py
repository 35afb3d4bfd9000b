"""A depth-sensor noise model for the simulated camera, so robustness to real sensors can be
measured before a real sensor is at hand.

Applied to the rendered depth image and object mask before unprojection (`DepthCamera.capture`),
off by default (`CameraConfig.noise = None`). Four effects, each with its own knob:

* axial noise: Gaussian with sigma(z) = sigma0 * (z / z0)^2, the quadratic growth of
  structured-light / stereo sensors (Kinect-class sensors: ~1-2 mm at 0.5 m, ~4 mm at 1 m);
* dropout: a random fraction of object pixels returns nothing;
* flying pixels: at depth discontinuities (object silhouette against the table) a pixel's depth
  is mixed with its far neighbour's, so points float between the two surfaces;
* extrinsic error: the camera pose used for unprojection is off by a fixed random rotation and
  translation, drawn once per episode (calibration error); every capture of the episode shares it.

Quantisation to the sensor's depth resolution is a fifth, optional knob. Only numpy; the
randomness comes from one `numpy.random.Generator` held by `DepthNoise` and reset from the
world's seed, so the same seed gives the same noisy clouds.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np

from deformernet.config import FRACTION, POSITIVE, Range


@dataclass
class DepthNoiseConfig:
    """Sensor noise; every default is 0 (no effect), so enabling it is explicit per knob."""

    sigma0_mm: Annotated[float, Range(ge=0, le=1000)] = 0.0
    """Axial depth noise (1 sigma, mm) at depth `z0_m`."""
    z0_m: Annotated[float, Range(gt=0, le=100)] = 0.5
    """Reference depth of `sigma0_mm`; sigma(z) = sigma0 * (z / z0)^2."""
    dropout: Annotated[float, FRACTION] = 0.0
    """Fraction of object pixels (0-1) that return no depth."""
    edge_threshold_m: Annotated[float, POSITIVE] = 0.01
    """A jump larger than this between 4-neighbours is a depth discontinuity."""
    flying_pixel_prob: Annotated[float, FRACTION] = 0.0
    """Probability (0-1) that a pixel on the near side of a discontinuity becomes a flying pixel
    (depth mixed uniformly between its own and the far neighbour's)."""
    extrinsic_rotation_deg: Annotated[float, Range(ge=0, le=180)] = 0.0
    """Calibration error: rotation angle (degrees, 1 sigma) about a random axis, per episode."""
    extrinsic_translation_mm: Annotated[float, Range(ge=0, le=1000)] = 0.0
    """Calibration error: translation (mm, 1 sigma per axis), per episode."""
    quantization_mm: Annotated[float, Range(ge=0, le=1000)] = 0.0
    """Round depth to this step (mm) after the noise, like a 16-bit millimetre depth image."""

    def validate(self) -> DepthNoiseConfig:
        for name in (
            "sigma0_mm",
            "extrinsic_rotation_deg",
            "extrinsic_translation_mm",
            "quantization_mm",
            "edge_threshold_m",
        ):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"noise.{name}: must be a non-negative number, got {v}")
        if not self.z0_m > 0:
            raise ValueError(f"noise.z0_m: must be positive, got {self.z0_m}")
        for name in ("dropout", "flying_pixel_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"noise.{name}: must be in [0, 1], got {v}")
        return self

    @property
    def is_clean(self) -> bool:
        """True when every effect is off (the camera output is exactly the clean render)."""
        return (
            self.sigma0_mm == 0
            and self.dropout == 0
            and self.flying_pixel_prob == 0
            and self.extrinsic_rotation_deg == 0
            and self.extrinsic_translation_mm == 0
            and self.quantization_mm == 0
        )


def depth_sigma(depth_m: np.ndarray, config: DepthNoiseConfig) -> np.ndarray:
    """Axial noise sigma (m) at each depth: sigma0 * (z / z0)^2."""
    return (config.sigma0_mm * 1e-3) * (np.asarray(depth_m) / config.z0_m) ** 2


def _discontinuity_partner(depth: np.ndarray, threshold: float) -> np.ndarray:
    """For each pixel, the depth of a 4-neighbour more than `threshold` farther away (else 0).

    Only the near side of an edge is marked: those are the object's silhouette pixels whose
    returns a real sensor smears towards the background.
    """
    far = np.zeros_like(depth)
    valid = depth > 0
    for axis, shift in ((0, 1), (0, -1), (1, 1), (1, -1)):
        nb = np.roll(depth, shift, axis=axis)
        nb_valid = np.roll(valid, shift, axis=axis)
        # np.roll wraps around; the wrapped border row/column is not a neighbour.
        if axis == 0:
            border = (slice(0, 1) if shift == 1 else slice(-1, None), slice(None))
        else:
            border = (slice(None), slice(0, 1) if shift == 1 else slice(-1, None))
        nb_valid = nb_valid.copy()
        nb_valid[border] = False
        # Farther neighbour, or no return at all (sky / out of range) behind the silhouette.
        jump = valid & nb_valid & (nb - depth > threshold) & (far == 0)
        far[jump] = nb[jump]
    return far


def apply_depth_noise(
    depth: np.ndarray,
    mask: np.ndarray,
    config: DepthNoiseConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Noisy copies of a depth image (m, 0 = no return) and its object mask.

    With every knob at 0 the inputs are returned unchanged (bit for bit).
    """
    if np.shape(depth) != np.shape(mask):
        raise ValueError(
            f"noise: depth {np.shape(depth)} and mask {np.shape(mask)} differ in shape"
        )
    if config.is_clean:
        return depth, mask
    d = np.array(depth, dtype=np.float64)
    m = np.array(mask, dtype=bool)
    valid = d > 0
    if config.flying_pixel_prob > 0:
        far = _discontinuity_partner(d, config.edge_threshold_m)
        fly = (far > 0) & (rng.random(d.shape) < config.flying_pixel_prob)
        t = rng.random(int(fly.sum()))
        d[fly] = d[fly] + t * (far[fly] - d[fly])
    if config.sigma0_mm > 0:
        d[valid] += rng.standard_normal(int(valid.sum())) * depth_sigma(d[valid], config)
        d[valid] = np.maximum(d[valid], 1e-4)
    if config.quantization_mm > 0:
        q = config.quantization_mm * 1e-3
        d[valid] = np.maximum(np.round(d[valid] / q), 1.0) * q
    if config.dropout > 0:
        drop = m & (rng.random(d.shape) < config.dropout)
        m[drop] = False
        d[drop] = 0.0
    return d, m


def random_extrinsic_error(
    config: DepthNoiseConfig, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A (rotation 3x3, translation 3) calibration error; identity / zero when both knobs are 0."""
    rot = np.eye(3)
    trans = np.zeros(3)
    if config.extrinsic_rotation_deg > 0:
        axis = rng.standard_normal(3)
        axis /= np.linalg.norm(axis)
        angle = np.deg2rad(config.extrinsic_rotation_deg) * rng.standard_normal()
        k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        rot = np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)
    if config.extrinsic_translation_mm > 0:
        trans = rng.standard_normal(3) * config.extrinsic_translation_mm * 1e-3
    return rot, trans


class DepthNoise:
    """The noise state of one camera: a Generator and the episode's extrinsic error.

    `reset(seed)` draws a new extrinsic error and restarts the random stream; `SimWorld.reset`
    calls it through `DepthCamera` with the world's seed, so episodes are reproducible.
    """

    def __init__(self, config: DepthNoiseConfig, seed: int = 0) -> None:
        self.config = config.validate()
        self.reset(seed)

    def reset(self, seed: int) -> None:
        self.seed = int(seed)
        self.rng = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=(0x5E05,)))
        self.extrinsic_rotation, self.extrinsic_translation = random_extrinsic_error(
            self.config, self.rng
        )

    def __call__(
        self, depth: np.ndarray, mask: np.ndarray, rot: np.ndarray, pos: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Noisy depth and mask, and the (mis)calibrated camera rotation and position to
        unproject them with."""
        depth, mask = apply_depth_noise(depth, mask, self.config, self.rng)
        if self.config.extrinsic_rotation_deg > 0:
            rot = self.extrinsic_rotation @ rot
        if self.config.extrinsic_translation_mm > 0:
            pos = pos + self.extrinsic_translation
        return depth, mask, rot, pos


__all__ = [
    "DepthNoise",
    "DepthNoiseConfig",
    "apply_depth_noise",
    "depth_sigma",
    "random_extrinsic_error",
]
