"""The models' architecture configs, apart from the networks: no torch import.

`EncoderConfig` (the shared PointConv encoder), `DeformerNetConfig`, `KeypointConfig` and
`MPPredictorConfig` are saved in every checkpoint's config.json and rebuilt from it (by field),
and they are the CLI flags of the training commands, so `--help` and reading a checkpoint's
architecture need no torch. The networks built from them live in `models.pointconv`,
`models.deformernet`, `models.keypoints` and `models.mp_predictor`, which re-export these names.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Annotated

from deformernet.config import COORDINATE, COUNT, POSITIVE, Range


@dataclass(frozen=True)
class EncoderConfig:
    """Architecture of the shared PointConv encoder; defaults are the original ICRA code's.

    The paper's text gives the shapes as (64, 512), (128, 256), 256, i.e. `npoints=(512, 256)`;
    we default to the released code (`npoints=(512, 128)`), the one whose results were reported
    and whose parameter count (1,466,836) we reproduce exactly.
    """

    num_points: Annotated[int, Range(ge=8, le=1_000_000)] = 1024
    """points per input cloud (clouds are FPS-resampled to this size)"""
    npoints: Annotated[tuple[int, ...], COUNT] = (512, 128)
    """FPS centres of each sampled layer; one group-all layer follows them"""
    nsamples: Annotated[tuple[int, ...], COUNT] = (32, 64)
    """kNN neighbourhood size of each sampled layer"""
    mlps: Annotated[tuple[tuple[int, ...], ...], COUNT] = ((64,), (128,), (256,))
    """per-point MLP widths of every layer (sampled layers, then the group-all layer)"""
    bandwidths: Annotated[tuple[float, ...], POSITIVE] = (0.1, 0.2, 0.4)
    """Gaussian KDE bandwidth (metres) of every layer"""
    weightnet_hidden: Annotated[tuple[int, ...], COUNT] = (8, 8)
    weightnet_out: Annotated[int, COUNT] = 16
    densitynet_hidden: Annotated[tuple[int, ...], COUNT] = (16, 8)
    xyz_as_features: bool = True
    """first layer sees absolute xyz as point features (the original: in_channel 6)"""

    def __post_init__(self) -> None:
        n_sampled = len(self.npoints)
        if len(self.nsamples) != n_sampled:
            raise ValueError("EncoderConfig: npoints and nsamples must have the same length")
        if len(self.mlps) != n_sampled + 1 or len(self.bandwidths) != n_sampled + 1:
            raise ValueError(
                "EncoderConfig: mlps and bandwidths need one entry per sampled layer plus one "
                f"for the group-all layer ({n_sampled + 1}), got {len(self.mlps)} and "
                f"{len(self.bandwidths)}"
            )
        prev = self.num_points
        for s, k in zip(self.npoints, self.nsamples, strict=True):
            if not 0 < s <= prev:
                raise ValueError(f"EncoderConfig: npoint {s} must be in 1..{prev}")
            if not 0 < k <= prev:
                raise ValueError(f"EncoderConfig: nsample {k} must be in 1..{prev} (layer input)")
            prev = s
        if any(len(m) == 0 or min(m) <= 0 for m in self.mlps):
            raise ValueError("EncoderConfig: every mlp needs at least one positive width")
        if any(not b > 0 for b in self.bandwidths):
            raise ValueError("EncoderConfig: bandwidths must be positive")

    @property
    def out_dim(self) -> int:
        """Width of the global feature the encoder returns."""
        return self.mlps[-1][-1]


TRANSLATION_DIM = 3
"""Outputs of an arm's translation (label units, millimetres by default)."""
ROTATION_DIM = 6
"""Outputs of an arm's rotation: the first two columns of its matrix (`models.rotation`)."""
MAX_ARMS = 2


@dataclass(frozen=True)
class DeformerNetConfig:
    """Architecture; saved in every checkpoint's config.json and rebuilt from it.

    The default head outputs one arm's tool displacement (3 numbers). With `rotation` or two
    `arms` it outputs one block per arm, translation (3) then 6-D rotation (6) when `rotation`
    is on: 9 outputs for one arm, 6 or 18 for two (`DeformerNet.split_output` reads them).
    """

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    head: Annotated[tuple[int, ...], COUNT] = (128, 64, 32)
    """hidden widths of the MLP on (goal - current); each Linear + GroupNorm(1, C) + ReLU"""
    out_dim: Annotated[int, COUNT] = 3
    """output width: the tool displacement (in the label units, millimetres by default); with
    `rotation` or two `arms` it follows from them (left at 3, it is set to that count)"""
    arms: Annotated[int, Range(ge=1, le=MAX_ARMS)] = 1
    """arms whose tool motion the head predicts (1 or 2), one block of outputs each"""
    rotation: bool = False
    """each arm's block adds a rotation (6-D: two columns of the matrix) to its translation"""

    def __post_init__(self) -> None:
        if isinstance(self.arms, bool) or self.arms not in range(1, MAX_ARMS + 1):
            raise ValueError(f"arms: must be in [1, {MAX_ARMS}], got {self.arms!r}")
        if not self.pose_head:
            return
        if self.out_dim == TRANSLATION_DIM:  # the default: the layout sets it
            object.__setattr__(self, "out_dim", self.pose_dim)
        elif self.out_dim != self.pose_dim:
            rot = f" + {ROTATION_DIM} rotation" if self.rotation else ""
            raise ValueError(
                f"out_dim: {self.arms} arm(s) x ({TRANSLATION_DIM} translation{rot}) need "
                f"{self.pose_dim} outputs, got {self.out_dim}"
            )

    @property
    def pose_head(self) -> bool:
        """Whether the outputs have the per-arm layout of `arms` and `rotation` (else one arm's
        translation, or `out_dim` free outputs of a model trained for another label)."""
        return self.rotation or self.arms > 1

    @property
    def arm_dim(self) -> int:
        """Outputs per arm: 3 (translation) or 9 (translation + 6-D rotation)."""
        return TRANSLATION_DIM + (ROTATION_DIM if self.rotation else 0)

    @property
    def pose_dim(self) -> int:
        """Outputs of the per-arm layout: `arms` x `arm_dim` (3, 6, 9 or 18)."""
        return self.arms * self.arm_dim


@dataclass(frozen=True)
class KeypointConfig:
    """Architecture and input normalisation; saved in config.json and rebuilt from it.

    The paper uses K = 200 keypoints; the CPU default is 32 (4 x faster heatmap head, and on
    our 64 x 64 views the object covers only ~300 pixels, so 200 blobs mostly overlap).
    """

    num_keypoints: Annotated[int, COUNT] = 32
    image_size: Annotated[int, Range(ge=8, le=4096)] = 64
    """side of the (square) organized image the network sees; larger inputs are area-pooled"""
    widths: Annotated[tuple[int, ...], COUNT] = (32, 64)
    """encoder channels per stage; every stage after the first halves the resolution"""
    gaussian_std: Annotated[float, POSITIVE] = 0.05
    """std of each keypoint's Gaussian blob in normalised image coordinates ([-1, 1] across)"""
    center: Annotated[tuple[float, float, float], COORDINATE] = (0.0, 0.0, 0.0)
    """input normalisation: xyz -> (xyz - center) / scale (metres; set from the training data)"""
    scale: Annotated[float, POSITIVE] = 0.1

    def __post_init__(self) -> None:
        if self.num_keypoints < 1:
            raise ValueError(f"num_keypoints: must be >= 1, got {self.num_keypoints}")
        if not self.widths or min(self.widths) < 1:
            raise ValueError(f"widths: need at least one positive width, got {self.widths}")
        stride = 2 ** (len(self.widths) - 1)
        if self.image_size < 4 or self.image_size % stride:
            raise ValueError(
                f"image_size {self.image_size}: must be >= 4 and divisible by the feature stride "
                f"{stride} (2 ** (len(widths) - 1))"
            )
        if not self.gaussian_std > 0:
            raise ValueError(f"gaussian_std: must be positive, got {self.gaussian_std}")
        if not (self.scale > 0 and math.isfinite(self.scale)):
            raise ValueError(f"scale: must be a positive number, got {self.scale}")
        if len(self.center) != 3 or not all(math.isfinite(c) for c in self.center):
            raise ValueError(f"center: expected 3 finite numbers, got {self.center}")

    @property
    def stride(self) -> int:
        return 2 ** (len(self.widths) - 1)

    @property
    def feature_size(self) -> int:
        return self.image_size // self.stride


@dataclass(frozen=True)
class MPPredictorConfig:
    """Dense manipulation-point predictor (`models.mp_predictor`): one logit per initial point.

    The shared encoder on both clouds; PointNet++-style feature propagation brings the initial
    cloud's layer features back to its input points (inverse squared-distance weights over the
    `interpolation_k` nearest centres of the coarser layer), each point's feature is joined
    with the global goal-minus-initial feature, and a per-point MLP scores it.
    """

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    fp: Annotated[tuple[tuple[int, ...], ...], COUNT] = ((256,), (128,), (128,))
    """feature-propagation MLP widths, coarse to fine: one per sampled layer plus one for the
    input points (group-all -> last sampled centres, ..., first sampled centres -> input)"""
    head: Annotated[tuple[int, ...], COUNT] = (128, 64)
    """hidden widths of the per-point scoring MLP (each Linear + GroupNorm(1, C) + ReLU)"""
    interpolation_k: Annotated[int, Range(ge=1, le=64)] = 3
    """coarser-layer centres each point interpolates from"""
    arms: Annotated[int, Range(ge=1, le=2)] = 1
    """logits per point: 1 (the one-arm grasp point), or 2 (the two points of a two-arm grasp,
    one channel each, trained without an order between them)"""

    def __post_init__(self) -> None:
        if self.arms not in (1, 2):
            raise ValueError(f"arms: 1 or 2 logits per point, got {self.arms}")
        levels = len(self.encoder.npoints) + 1
        if len(self.fp) != levels:
            raise ValueError(
                f"fp: need one MLP per sampled layer plus one for the input points ({levels}), "
                f"got {len(self.fp)}"
            )
        if any(len(m) == 0 or min(m) <= 0 for m in self.fp):
            raise ValueError(f"fp: every MLP needs at least one positive width, got {self.fp}")
        if self.head and min(self.head) <= 0:
            raise ValueError(f"head: widths must be positive, got {self.head}")
        if self.interpolation_k < 1:
            raise ValueError(f"interpolation_k: must be >= 1, got {self.interpolation_k}")


__all__ = [
    "MAX_ARMS",
    "ROTATION_DIM",
    "TRANSLATION_DIM",
    "DeformerNetConfig",
    "EncoderConfig",
    "KeypointConfig",
    "MPPredictorConfig",
]
